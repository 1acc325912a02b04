//! The networks PPO trains: an MLP (actor or critic), the DPT actor (backbone + action head of spec 3.3), and the
//! actor-critic module that holds them with the state-independent log-std.
use crate::error::AgentError;
use crate::host_mlp::Net;
use bsp_nn::{ActionHead, Backbone, DptConfig, DptInput, Pooling};
use burn::module::{Module, Param, ParamId};
use burn::nn::{Initializer, Linear};
use burn::tensor::activation::relu;
use burn::tensor::{Bool, Device, Tensor};

/// Hidden-layer activation of an MLP.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Tanh,
    Relu,
}

/// A fully connected network; hidden layers orthogonally initialised with gain sqrt(2), the output layer with
/// `out_gain`, biases zero (Stable-Baselines3's `ortho_init`).
#[derive(Module, Debug)]
pub struct Mlp {
    pub layers: Vec<Linear>,
    /// Hidden activation: ReLU when true, tanh otherwise.
    pub relu: bool,
}

fn ortho_linear(d_in: usize, d_out: usize, gain: f64, device: &Device) -> Linear {
    let weight = Initializer::Orthogonal { gain }.init([d_in, d_out], device);
    let bias = Initializer::Zeros.init([d_out], device);
    Linear {
        weight,
        bias: Some(bias),
    }
}

impl Mlp {
    /// Call inside [`bsp_nn::seeded`] for reproducible weights.
    pub fn new(
        d_in: usize,
        hidden: &[usize],
        d_out: usize,
        activation: Activation,
        out_gain: f64,
        device: &Device,
    ) -> Self {
        let mut dims = vec![d_in];
        dims.extend_from_slice(hidden);
        let mut layers: Vec<Linear> = dims
            .windows(2)
            .map(|w| ortho_linear(w[0], w[1], 2f64.sqrt(), device))
            .collect();
        layers.push(ortho_linear(*dims.last().unwrap(), d_out, out_gain, device));
        Self {
            layers,
            relu: activation == Activation::Relu,
        }
    }

    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let mut h = x;
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(h);
            if i < last {
                h = if self.relu { relu(h) } else { h.tanh() };
            }
        }
        h
    }

    /// Every layer's weight (`[in, out]` row-major) then bias, in layer order: the parameters as one vector.
    pub fn flat(&self) -> Vec<f32> {
        self.host().params
    }

    /// The weights copied to the host as a [`Net`] (its block: [`Mlp::flat`]'s order), for PPO's host engine and
    /// acting.
    pub fn host(&self) -> Net {
        let layers = self.layers.iter().map(|l| {
            let bias = l.bias.as_ref().expect("MLP layers have biases");
            (floats(l.weight.val()), floats(bias.val()))
        });
        Net::from_layers(layers, self.relu)
    }

    /// The burn parameter ids of every layer's weight then bias, in layer order (the tensors of [`Mlp::host`]'s
    /// block).
    pub fn param_ids(&self) -> Vec<ParamId> {
        self.layers
            .iter()
            .flat_map(|l| {
                [
                    l.weight.id,
                    l.bias.as_ref().expect("MLP layers have biases").id,
                ]
            })
            .collect()
    }
}

/// A parameter tensor's values on the host.
pub(crate) fn floats<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 parameter")
}

/// An [`Mlp`]'s weights copied to the host, for rollouts: at the batch sizes of acting (one row per env) a plain
/// loop avoids dispatching a dozen tensor ops per step, and it computes the same function (summation order, and so
/// the last bits, may differ from the tensor path and from [`Net::output`]'s gemm). The weights are
/// [`Mlp::host`]'s; this is their row-by-row forward (DDPG's acting).
#[derive(Clone, Debug)]
pub struct HostMlp {
    net: Net,
    relu: bool,
}

impl HostMlp {
    pub fn new(m: &Mlp) -> Self {
        Self {
            net: m.host(),
            relu: m.relu,
        }
    }

    /// `x: [rows, in]` row-major -> `[rows, out]`.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let d_in = self.net.d_in();
        let rows = x.len() / d_in;
        let last = self.net.depth() - 1;
        let mut out = Vec::new();
        for r in 0..rows {
            let mut h: Vec<f32> = x[r * d_in..(r + 1) * d_in].to_vec();
            for k in 0..=last {
                let (w, b) = self.net.layer(k);
                let o = b.len();
                let mut y = b.to_vec();
                for (a, xi) in h.iter().enumerate() {
                    let row = &w[a * o..(a + 1) * o];
                    for (yj, wj) in y.iter_mut().zip(row) {
                        *yj += xi * wj;
                    }
                }
                if k < last {
                    for v in &mut y {
                        *v = if self.relu { v.max(0.0) } else { v.tanh() };
                    }
                }
                h = y;
            }
            out.extend(h);
        }
        out
    }
}

/// The DPT as an actor (spec 3.3): the window `(s_{t-H+1}, a_{t-H+1}, ..., s_t, [mask])` goes through the backbone
/// with the not-yet-chosen action `a_t` replaced by the mask token; the action head reads the output (the newest
/// position's, or the mean over valid positions) and gives the action mean.
#[derive(Module, Debug)]
pub struct DptActor {
    pub backbone: Backbone,
    pub action_head: ActionHead,
    /// Pool by the mean over valid tokens instead of the newest one.
    pub mean_pool: bool,
    /// Read the current state's token instead of the newest (the masked action's).
    pub state_pool: bool,
}

impl DptActor {
    pub fn new(
        cfg: &DptConfig,
        pooling: Pooling,
        seed: u64,
        device: &Device,
    ) -> Result<Self, AgentError> {
        let dpt = cfg.init(seed, device)?;
        Ok(Self {
            backbone: dpt.backbone,
            action_head: dpt.action_head,
            mean_pool: pooling == Pooling::Mean,
            state_pool: pooling == Pooling::State,
        })
    }

    /// How the action head pools the backbone's outputs.
    pub fn pooling(&self) -> Pooling {
        if self.mean_pool {
            Pooling::Mean
        } else if self.state_pool {
            Pooling::State
        } else {
            Pooling::Last
        }
    }

    /// Scales the action head's output layer (weights and bias) by `gain`: a small gain starts the policy's means
    /// near zero, as the MLP actor's orthogonal init with gain 0.01 does.
    pub fn scale_head_output(mut self, gain: f64) -> Self {
        let out = &mut self.action_head.out;
        out.weight = Param::from_tensor((out.weight.val() * gain).detach()).set_require_grad(true);
        if let Some(b) = out.bias.take() {
            out.bias = Some(Param::from_tensor((b.val() * gain).detach()).set_require_grad(true));
        }
        self
    }

    /// `input.mask` must mask each window's last action token (see [`crate::history::WindowBatchHost`]).
    pub fn forward(&self, input: &DptInput) -> Tensor<2> {
        let h = self.backbone.forward(input);
        let [b, l] = input.pad.dims();
        let pad: Tensor<2, Bool> =
            Tensor::stack::<3>(vec![input.pad.clone(), input.pad.clone()], 2).reshape([b, 2 * l]);
        self.action_head.forward(h, pad, self.pooling())
    }
}

/// The actor network.
#[derive(Module, Debug)]
pub enum ActorNet {
    Mlp(Mlp),
    Dpt(DptActor),
}

/// What the actor reads: the current normalised observation, or a history window.
pub enum ActorInput {
    Obs(Tensor<2>),
    Window(DptInput),
}

impl ActorNet {
    /// `[B, act_dim]` action means.
    pub fn forward(&self, input: &ActorInput) -> Tensor<2> {
        match (self, input) {
            (ActorNet::Mlp(m), ActorInput::Obs(x)) => m.forward(x.clone()),
            (ActorNet::Dpt(d), ActorInput::Window(w)) => d.forward(w),
            _ => panic!("actor input does not match the actor kind"),
        }
    }
}

/// Actor, state-independent log-std (raw: soft-clipped before use) and the MLP critic on the observation.
#[derive(Module, Debug)]
pub struct ActorCritic {
    pub actor: ActorNet,
    pub log_std: Param<Tensor<1>>,
    pub critic: Mlp,
}

impl ActorCritic {
    /// `[B]` values of normalised observations `[B, obs_dim]`.
    pub fn value(&self, obs: Tensor<2>) -> Tensor<1> {
        let v = self.critic.forward(obs);
        let [b, _] = v.dims();
        v.reshape([b])
    }
}
