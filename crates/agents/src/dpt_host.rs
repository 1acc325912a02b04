//! The DPT actor on the DPT host engine (`actor.engine = "host"`, issue 14): acting runs
//! [`HostDpt::actor_forward`] on the history windows, and an update takes the action means from it as leaves of the
//! tensor engine's loss graph, so burn computes PPO's loss and its gradient with respect to the means, and
//! [`HostDpt::actor_backward`] carries that gradient through the DPT. The DPT's gradients are registered on the burn
//! module's parameter ids, so the optimiser step (global clip, the backbone's learning-rate scale, a frozen
//! backbone's dropped gradients) is the tensor engine's own.
use crate::burn_nets::DptActor;
use crate::error::AgentError;
use crate::history::WindowBatchHost;
use bsp_nn::host::dpt::{HostDpt, Windows, Workspace};
use bsp_nn::host::kernels::add_assign;
use bsp_nn::{DptConfig, Pooling};
use burn::module::ParamId;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};

pub struct HostDptActor {
    pub net: HostDpt,
    pooling: Pooling,
    /// The actor's parameters in module order: (id, index of its tensor in the host layout).
    params: Vec<(ParamId, usize)>,
    /// One workspace per batch of windows whose activations an update keeps (the minibatch, its successors).
    ws: [Workspace; 2],
    valid: Vec<usize>,
}

impl HostDptActor {
    /// The host copy of `actor` (`cfg` its architecture); `threads` host engine threads.
    pub fn of(actor: &DptActor, cfg: &DptConfig, threads: usize) -> Result<Self, AgentError> {
        let net = HostDpt::from_burn(actor, cfg, false)?;
        let ids = bsp_nn::optim::param_ids(actor);
        let tensors: Vec<usize> = (0..net.layout.tensors.len())
            .filter(|&i| !net.layout.tensors[i].0.starts_with("recon."))
            .collect();
        if ids.len() != tensors.len()
            || ids
                .iter()
                .zip(&tensors)
                .any(|(&(_, rank), &i)| rank != net.layout.tensors[i].1.len())
        {
            return Err(AgentError::Config(
                "the DPT actor's parameters do not match the host engine's layout".into(),
            ));
        }
        Ok(Self {
            params: ids.into_iter().map(|(id, _)| id).zip(tensors).collect(),
            net,
            pooling: actor.pooling(),
            ws: [Workspace::new(threads), Workspace::new(threads)],
            valid: Vec::new(),
        })
    }

    /// Takes `actor`'s current weights (after an optimiser step on the burn module).
    pub fn refresh(&mut self, actor: &DptActor) -> Result<(), AgentError> {
        Ok(self.net.load_burn(actor, false)?)
    }

    /// `[B, act_dim]` action means of the windows `w` (each masks its newest action), activations kept in
    /// workspace `slot` for [`HostDptActor::register`].
    pub fn means(&mut self, w: &WindowBatchHost, slot: usize) -> Vec<f32> {
        let h = w.horizon;
        self.valid.clear();
        self.valid.extend(
            w.pad
                .chunks_exact(h)
                .map(|p| p.iter().filter(|&&x| !x).count()),
        );
        let mask = w.newest_action_mask();
        let win = Windows {
            len: h,
            states: &w.states,
            actions: &w.actions,
            valid: &self.valid,
            mask: Some(&mask),
        };
        self.net
            .actor_forward(&mut self.ws[slot], &win, self.pooling)
    }

    /// The DPT's gradient for `dmean[slot]` (`dL/d means` of the last [`HostDptActor::means`] of each slot given),
    /// summed over the slots, registered on the actor's parameter ids in `grads`.
    pub fn register(&mut self, grads: &mut GradientsParams, dmeans: [Option<&[f32]>; 2]) {
        let mut total: Option<Vec<f32>> = None;
        for (slot, dmean) in dmeans.iter().enumerate() {
            let Some(dmean) = dmean else { continue };
            self.net
                .actor_backward(&mut self.ws[slot], dmean, self.pooling);
            match &mut total {
                None => total = Some(self.ws[slot].grad.clone()),
                Some(t) => add_assign(t, &self.ws[slot].grad),
            }
        }
        let Some(total) = total else { return };
        let device = Device::flex();
        for &(id, i) in &self.params {
            let (_, shape, off) = &self.net.layout.tensors[i];
            let n: usize = shape.iter().product();
            let data = TensorData::new(total[*off..off + n].to_vec(), shape.clone());
            match shape.len() {
                1 => grads.register(id, Tensor::<1>::from_data(data, &device)),
                2 => grads.register(id, Tensor::<2>::from_data(data, &device)),
                r => panic!("DPT parameters of rank {r}"),
            }
        }
    }
}
