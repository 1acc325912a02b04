//! PPO's MLP actor-critic trained on the host (`ppo.engine = "host"`): the networks are [`Net`]s, the host MLP
//! SAC and TD-MPC2 use (forward and backward by hand on `gemm`'s matrix kernels, the ones burn's flex backend
//! calls), so a minibatch costs a dozen matrix products instead of a tensor graph of ~60 operations with their
//! allocations. The loss is [`crate::loss`]'s, the
//! one both engines use (clipped surrogate, value loss with optional clipping, entropy bonus, smoothness penalty on
//! consecutive means, tanh soft-clipped log-std); the engines differ in how the networks are differentiated, so in
//! the last bits.
//!
//! The parameters live in the burn [`ActorCritic`] between iterations (checkpoints, evaluation, the optimiser's
//! parameter ids are the module's): an iteration copies them out ([`HostActorCritic::of`]), steps them with
//! [`bsp_nn::optim::BurnAdam::step_host`] and writes them back ([`HostActorCritic::write_back`]).
use crate::burn_nets::{ActorCritic, ActorNet, Mlp, floats};
use crate::host_mlp::{Acts, Net};
use crate::loss::{Ctx, LossCoefs, Minibatch};
use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::tensor::{Tensor, TensorData};
use std::collections::HashMap;

pub use bsp_nn::host::kernels::tanh;

/// An MLP of the actor-critic on the host ([`Mlp::host`]) with each tensor of its block: the burn parameter id,
/// the offset and the length (found once: the loss and the optimiser step of every minibatch use them).
#[derive(Clone, Debug)]
pub struct HostMlpParams {
    pub net: Net,
    tensors: Vec<(ParamId, usize, usize)>,
}

impl HostMlpParams {
    fn of(m: &Mlp) -> Self {
        let net = m.host();
        let tensors = m
            .param_ids()
            .into_iter()
            .zip(net.ranges())
            .map(|(id, (o, n))| (id, o, n))
            .collect();
        Self { net, tensors }
    }

    /// The block's tensors as `(id, values)`, in block order.
    fn params_mut(&mut self) -> Vec<(ParamId, &mut [f32])> {
        let mut rest = self.net.params.as_mut_slice();
        let mut out = Vec::with_capacity(self.tensors.len());
        for &(id, _, n) in &self.tensors {
            let (t, r) = std::mem::take(&mut rest).split_at_mut(n);
            rest = r;
            out.push((id, t));
        }
        out
    }

    fn values_by_id(&self, out: &mut HashMap<ParamId, Vec<f32>>) {
        for &(id, o, n) in &self.tensors {
            out.insert(id, self.net.params[o..o + n].to_vec());
        }
    }

    /// A gradient of the whole block split into its tensors (block order).
    fn split(&self, g: &[f32]) -> Vec<Vec<f32>> {
        self.tensors
            .iter()
            .map(|&(_, o, n)| g[o..o + n].to_vec())
            .collect()
    }
}

/// The MLP actor, the raw log-std and the critic on the host.
pub struct HostActorCritic {
    pub actor: HostMlpParams,
    pub log_std: Vec<f32>,
    log_std_id: ParamId,
    pub critic: HostMlpParams,
}

/// Sets the parameters named in the map (by id) to the given values.
struct SetParams(HashMap<ParamId, Vec<f32>>);

impl ModuleMapper for SetParams {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        match self.0.remove(&id) {
            None => Param::from_mapped_value(id, tensor, mapper),
            Some(v) => {
                let shape = tensor.shape();
                let device = tensor.device();
                let t = Tensor::<D>::from_data(TensorData::new(v, shape), &device).require_grad();
                Param::from_mapped_value(id, t, mapper)
            }
        }
    }
}

impl HostActorCritic {
    /// None for the DPT actor (the host engine trains MLPs only).
    pub fn of(model: &ActorCritic) -> Option<Self> {
        let ActorNet::Mlp(actor) = &model.actor else {
            return None;
        };
        Some(Self {
            actor: HostMlpParams::of(actor),
            log_std: floats(model.log_std.val()),
            log_std_id: model.log_std.id,
            critic: HostMlpParams::of(&model.critic),
        })
    }

    /// The parameters in the module's order (actor layers, log-std, critic layers), as [`HostActorCritic::loss`]
    /// orders its gradients.
    pub fn params_mut(&mut self) -> Vec<(ParamId, &mut [f32])> {
        let mut v = self.actor.params_mut();
        v.push((self.log_std_id, self.log_std.as_mut_slice()));
        v.extend(self.critic.params_mut());
        v
    }

    /// `model` with this host copy's parameter values.
    pub fn write_back(&self, model: ActorCritic) -> ActorCritic {
        let mut values = HashMap::new();
        self.actor.values_by_id(&mut values);
        values.insert(self.log_std_id, self.log_std.clone());
        self.critic.values_by_id(&mut values);
        model.map(&mut SetParams(values))
    }

    /// PPO's loss on one minibatch ([`crate::loss`]): the statistics `[policy loss, value loss, entropy loss (-H),
    /// smoothness, approx KL, clip fraction]` and the gradient of `policy + vf_coef value - ent_coef H + smooth_coef
    /// smoothness` with respect to every parameter, in [`HostActorCritic::params_mut`]'s order. With `threads >= 2`
    /// the rows are split in two contiguous halves computed side by side and summed in a fixed order (so the result
    /// depends on `threads`, never on scheduling).
    pub fn loss(&self, mb: &Minibatch, c: &LossCoefs, threads: usize) -> ([f32; 6], Vec<Vec<f32>>) {
        let m = mb.old_logp.len();
        let ctx = Ctx::new(mb, c, &self.log_std, mb.successors.len());
        // Splitting pays where a half's matrix products dwarf a thread's start (~50 us): not for SB3's 64x64 nets.
        let macs = self.actor.net.macs() + self.critic.net.macs();
        let part = if threads >= 2 && m >= 2 && m * macs >= 1 << 22 {
            let half = m / 2;
            let (a, b) = std::thread::scope(|s| {
                let second = s.spawn(|| self.part(&ctx, mb, half..m));
                let first = self.part(&ctx, mb, 0..half);
                (first, second.join().expect("PPO loss thread panicked"))
            });
            a.add(b)
        } else {
            self.part(&ctx, mb, 0..m)
        };
        let (stats, dlog_std) = ctx.finish(&self.log_std, part.sums, part.dls);
        let mut grads = self.actor.split(&part.actor);
        grads.push(dlog_std);
        grads.extend(self.critic.split(&part.critic));
        (stats, grads)
    }

    /// The loss's sums and gradients over minibatch rows `rows`: the networks' forward passes, the loss on their
    /// outputs ([`Ctx::rows`]), the backward passes.
    fn part(&self, x: &Ctx, mb: &Minibatch, rows: std::ops::Range<usize>) -> Part {
        let (actor, critic) = (&self.actor.net, &self.critic.net);
        let ds = actor.d_in();
        let obs = &mb.obs[rows.start * ds..rows.end * ds];
        let (mut a_acts, mut c_acts, mut n_acts) =
            (Acts::default(), Acts::default(), Acts::default());
        actor.forward(obs, &mut a_acts);
        critic.forward(obs, &mut c_acts);
        let succ: Vec<&(usize, Vec<f32>)> = if x.has_pairs() {
            mb.successors
                .iter()
                .filter(|(k, _)| rows.contains(k))
                .collect()
        } else {
            Vec::new()
        };
        let p = succ.len();
        let ks: Vec<usize> = succ.iter().map(|s| s.0).collect();
        let next_obs: Vec<f32> = succ.iter().flat_map(|(_, o)| o.iter().copied()).collect();
        if p > 0 {
            actor.forward(&next_obs, &mut n_acts);
        }
        let r = x.rows(rows, &a_acts.out, &c_acts.out, &ks, &n_acts.out);
        let mut ga = vec![0.0f32; actor.params.len()];
        if p > 0 {
            actor.backward(&next_obs, &n_acts, &r.dnext, Some(&mut ga), false);
        }
        actor.backward(obs, &a_acts, &r.dmu, Some(&mut ga), false);
        let mut gc = vec![0.0f32; critic.params.len()];
        critic.backward(obs, &c_acts, &r.dv, Some(&mut gc), false);
        Part {
            sums: r.sums,
            dls: r.dls,
            actor: ga,
            critic: gc,
        }
    }
}

/// One part's sums (policy objective, squared value error, smoothness, KL, clipped count) and gradients (the
/// log-std's before the soft clip and without the entropy term).
struct Part {
    sums: [f64; 5],
    dls: Vec<f32>,
    actor: Vec<f32>,
    critic: Vec<f32>,
}

impl Part {
    fn add(mut self, o: Part) -> Part {
        for (a, b) in self.sums.iter_mut().zip(o.sums) {
            *a += b;
        }
        let add = |x: &mut [f32], y: &[f32]| x.iter_mut().zip(y).for_each(|(a, b)| *a += b);
        add(&mut self.dls, &o.dls);
        add(&mut self.actor, &o.actor);
        add(&mut self.critic, &o.critic);
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::burn_nets::{Activation, ActorInput};
    use crate::loss::tests::{Batch, coefs, rand_vec};
    use crate::policy::{Clip, LogStdBounds, host, tensor2};
    use burn::optim::GradientsParams;
    use burn::tensor::Device;

    /// The loss as one burn graph (the tests' oracle, [`crate::loss::tests::tensor_loss`]) and its gradients, on `mb`.
    fn tensor_loss(
        model: &ActorCritic,
        mb: &Minibatch,
        c: &LossCoefs,
        ds: usize,
        device: &Device,
    ) -> (crate::loss::LossStats, GradientsParams) {
        let m = mb.old_logp.len();
        let obs = tensor2(mb.obs.to_vec(), m, ds, device);
        let rows: Vec<usize> = mb.successors.iter().map(|s| s.0).collect();
        let next_obs: Vec<f32> = mb.successors.iter().flat_map(|s| s.1.clone()).collect();
        let next = ActorInput::Obs(tensor2(next_obs, rows.len(), ds, device));
        let (loss, stats) = crate::loss::tests::tensor_loss(
            model,
            mb,
            &ActorInput::Obs(obs),
            Some((&rows, next)),
            c,
            device,
        );
        let grads = GradientsParams::from_grads(loss.backward(), model);
        (stats, grads)
    }

    #[test]
    fn host_loss_and_gradients_match_the_graph_loss() {
        let device = Device::flex().autodiff();
        let (ds, da, m) = (7, 3, 37);
        let soft = Some(LogStdBounds {
            min: -5.0,
            max: 2.0,
            clip: Clip::Soft,
        });
        for (relu, clip_vf, bounds, threads) in [
            (true, None, soft, 1),
            (true, None, soft, 2),
            (false, Some(0.1f64), None, 2),
            // The hard clamp with the raw log-std -0.4 inside, 0.3 above and -1.2 below [-1, 0].
            (
                true,
                None,
                Some(LogStdBounds {
                    min: -1.0,
                    max: 0.0,
                    clip: Clip::Hard,
                }),
                1,
            ),
        ] {
            let act = if relu {
                Activation::Relu
            } else {
                Activation::Tanh
            };
            let model = bsp_nn::seeded(&device, 3, || ActorCritic {
                actor: ActorNet::Mlp(Mlp::new(ds, &[16, 12], da, act, 0.5, &device)),
                log_std: Param::from_tensor(
                    Tensor::<1>::from_data(
                        TensorData::new(vec![-0.4f32, 0.3, -1.2], [da]),
                        &device,
                    )
                    .require_grad(),
                ),
                critic: Mlp::new(ds, &[16, 12], 1, act, 1.0, &device),
            });
            let mut rng = bsp_core::RandomState::new(11);
            let hm = HostActorCritic::of(&model).unwrap();
            let ls: Vec<f32> = hm
                .log_std
                .iter()
                .map(|&x| bounds.map_or(x, |b| b.apply(x as f64) as f32))
                .collect();
            let mean = |x: &[f32]| hm.actor.net.output(x);
            let batch = Batch::new(&mut rng, [m, ds, da], mean, &ls);
            let successors: Vec<(usize, Vec<f32>)> = (0..m)
                .step_by(3)
                .map(|k| (k, rand_vec(&mut rng, ds, 2.0)))
                .collect();
            let mb = batch.minibatch(&successors);
            let c = coefs(clip_vf, bounds);
            let (stats, grads) = hm.loss(&mb, &c, threads);
            let (want, mut tgrads) = tensor_loss(&model, &mb, &c, ds, &device);
            crate::loss::tests::assert_stats(&stats, &want, 1e-4);
            let ids = bsp_nn::optim::param_ids(&model);
            assert_eq!(ids.len(), grads.len());
            for ((id, rank), g) in ids.into_iter().zip(&grads) {
                let t = match rank {
                    1 => floats(tgrads.remove::<1>(id).expect("grad")),
                    _ => floats(tgrads.remove::<2>(id).expect("grad")),
                };
                assert_eq!(t.len(), g.len());
                let scale = t.iter().fold(0.0f32, |a, x| a.max(x.abs())).max(1e-3);
                for (a, b) in g.iter().zip(&t) {
                    assert!(
                        (a - b).abs() <= 1e-4 * scale,
                        "gradient {a} vs {b} (scale {scale})"
                    );
                }
            }
        }
    }

    #[test]
    fn write_back_round_trips_and_changes_only_what_was_changed() {
        let device = Device::flex().autodiff();
        let model = bsp_nn::seeded(&device, 5, || ActorCritic {
            actor: ActorNet::Mlp(Mlp::new(4, &[8], 2, Activation::Relu, 0.01, &device)),
            log_std: Param::from_tensor(Tensor::<1>::zeros([2], &device).require_grad()),
            critic: Mlp::new(4, &[8], 1, Activation::Relu, 1.0, &device),
        });
        let mut h = HostActorCritic::of(&model).unwrap();
        // The block: l0.weight [4, 8], l0.bias [8], l1.weight [8, 2], l1.bias [2].
        let l1_bias = 4 * 8 + 8 + 8 * 2;
        h.actor.net.params[l1_bias + 1] = 7.0;
        h.log_std[0] = -1.5;
        let back = h.write_back(model.clone());
        let h2 = HostActorCritic::of(&back).unwrap();
        assert_eq!(h2.actor.net.layer(1).1, &[0.0, 7.0]);
        assert_eq!(h2.log_std, vec![-1.5, 0.0]);
        let ActorNet::Mlp(m) = &model.actor else {
            unreachable!()
        };
        assert_eq!(h2.actor.net.layer(0), m.host().layer(0));
        assert_eq!(h2.critic.net.params, h.critic.net.params);
        // Forward passes agree with the tensor MLP.
        let x = vec![0.5f32, -1.0, 2.0, 0.1, 1.0, 1.0, -0.3, 0.0];
        let t = host(back.critic.forward(tensor2(x.clone(), 2, 4, &device)));
        let o = h2.critic.net.output(&x);
        for (a, b) in o.iter().zip(&t) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }
}
