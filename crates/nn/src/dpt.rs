//! The Dynamics Predictor Transformer (spec 3.1): an encoder-only transformer over interleaved state and action
//! tokens `(s_1, a_1, ..., s_L, a_L)`, with SimNorm latents (spec 4.4), and the heads that read it (spec 3.1, 3.3).
//!
//! Parameter names are stable (`backbone.*`, `recon.*`, `action_head.*`) so a pretrained backbone loads into a
//! policy unchanged.
use crate::error::NnError;
use crate::positional::sinusoidal_from_end;
use crate::simnorm::simnorm;
use burn::module::{Module, Param};
use burn::nn::activation::ActivationConfig;
use burn::nn::transformer::{
    TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput,
};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Bool, Device, Tensor, TensorData};
use std::sync::Mutex;

/// The DPT's configuration: a model's (`model.json`: every field) and, with its input sizes left at 0, the
/// architecture a run configuration names (`[dpt]` of `bsp pretrain`, `[actor.dpt]` of the DPT actor: the
/// environment gives the sizes, [`DptConfig::with_dims`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DptConfig {
    /// Size of a state (observation) vector (0 in a run configuration's architecture).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub obs_dim: usize,
    /// Size of an action vector (0 in a run configuration's architecture).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub act_dim: usize,
    /// Width of every token.
    #[serde(default = "defaults::d_model")]
    pub d_model: usize,
    #[serde(default = "defaults::layers")]
    pub layers: usize,
    #[serde(default = "defaults::heads")]
    pub heads: usize,
    /// Hidden width of each block's MLP over `d_model`.
    #[serde(default = "defaults::mlp_ratio")]
    pub mlp_ratio: usize,
    #[serde(default)]
    pub dropout: f64,
    /// SimNorm on every output position (off only for the ablation).
    #[serde(default = "defaults::yes")]
    pub simnorm: bool,
    /// SimNorm group size (`d_model` must be a multiple of it).
    #[serde(default = "defaults::simnorm_group")]
    pub simnorm_group: usize,
    /// Hidden width of the action head's MLP.
    #[serde(default = "defaults::action_hidden")]
    pub action_hidden: usize,
    /// The next-state query predicts the change from the window's newest state: its output is added to that state
    /// (copy-last is the zero output). Off: the query's output is s_{t+1} itself (what every model before issue 15
    /// was, so a `model.json` that does not name it keeps meaning what it trained).
    #[serde(default)]
    pub next_state_residual: bool,
}

fn is_zero(x: &usize) -> bool {
    *x == 0
}

/// The architecture's defaults, input sizes unset.
impl Default for DptConfig {
    fn default() -> Self {
        Self::new(0, 0)
    }
}

mod defaults {
    pub fn d_model() -> usize {
        64
    }
    pub fn layers() -> usize {
        2
    }
    pub fn heads() -> usize {
        4
    }
    pub fn mlp_ratio() -> usize {
        4
    }
    pub fn yes() -> bool {
        true
    }
    pub fn simnorm_group() -> usize {
        8
    }
    pub fn action_hidden() -> usize {
        256
    }
}

/// How the action head summarises the backbone's outputs (spec 3.3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pooling {
    /// The newest token (for the actor: the masked token of the action being chosen).
    Last,
    /// The mean over valid (unpadded) tokens.
    Mean,
    /// The second newest token: for the actor, the current state's (whose output carries that state through the
    /// residual stream, where the masked action token sees it only through attention).
    State,
}

impl DptConfig {
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            d_model: defaults::d_model(),
            layers: defaults::layers(),
            heads: defaults::heads(),
            mlp_ratio: defaults::mlp_ratio(),
            dropout: 0.0,
            simnorm: true,
            simnorm_group: defaults::simnorm_group(),
            action_hidden: defaults::action_hidden(),
            next_state_residual: false,
        }
    }

    /// This architecture with the environment's input sizes.
    pub fn with_dims(&self, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            ..self.clone()
        }
    }

    /// Checks an architecture as a run configuration names it: the input sizes are the environment's, so they
    /// are not given; the rest as [`DptConfig::validate`] checks it.
    pub fn validate_arch(&self) -> Result<(), NnError> {
        if let Some(name) = [("obs_dim", self.obs_dim), ("act_dim", self.act_dim)]
            .iter()
            .find(|(_, v)| *v != 0)
            .map(|x| x.0)
        {
            return Err(NnError::Config(format!(
                "model.{name} is the environment's (set when the model is built); remove it"
            )));
        }
        self.with_dims(1, 1).validate()
    }

    pub fn validate(&self) -> Result<(), NnError> {
        let positive = [
            ("obs_dim", self.obs_dim),
            ("act_dim", self.act_dim),
            ("d_model", self.d_model),
            ("layers", self.layers),
            ("heads", self.heads),
            ("mlp_ratio", self.mlp_ratio),
            ("simnorm_group", self.simnorm_group),
            ("action_hidden", self.action_hidden),
        ];
        if let Some((name, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(NnError::Config(format!("model.{name} must be at least 1")));
        }
        if !self.d_model.is_multiple_of(self.heads) {
            return Err(NnError::Config(format!(
                "model.d_model ({}) must be a multiple of model.heads ({})",
                self.d_model, self.heads
            )));
        }
        if self.simnorm && !self.d_model.is_multiple_of(self.simnorm_group) {
            return Err(NnError::Config(format!(
                "model.d_model ({}) must be a multiple of model.simnorm_group ({})",
                self.d_model, self.simnorm_group
            )));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(NnError::Config(format!(
                "model.dropout must be in [0, 1), got {}",
                self.dropout
            )));
        }
        Ok(())
    }

    /// Builds the model with every parameter drawn from the backend's generator seeded with `seed`.
    pub fn init(&self, seed: u64, device: &Device) -> Result<Dpt, NnError> {
        self.validate()?;
        Ok(seeded(device, seed, || self.init_unlocked(device)))
    }

    fn init_unlocked(&self, device: &Device) -> Dpt {
        let d = self.d_model;
        let backbone = Backbone {
            state_embed: LinearConfig::new(self.obs_dim, d).init(device),
            action_embed: LinearConfig::new(self.act_dim, d).init(device),
            mask_token: Param::from_tensor(Tensor::random(
                [d],
                burn::tensor::Distribution::Normal(0.0, 0.02),
                device,
            )),
            encoder: TransformerEncoderConfig::new(d, d * self.mlp_ratio, self.heads, self.layers)
                .with_dropout(self.dropout)
                .with_norm_first(true)
                .with_activation(ActivationConfig::Relu)
                .init(device),
            norm: LayerNormConfig::new(d).init(device),
            simnorm_group: if self.simnorm { self.simnorm_group } else { 0 },
        };
        let recon = ReconstructionHead {
            state: LinearConfig::new(d, self.obs_dim).init(device),
            action: LinearConfig::new(d, self.act_dim).init(device),
            residual: self.next_state_residual,
        };
        let action_head = ActionHead {
            hidden: LinearConfig::new(d, self.action_hidden).init(device),
            out: LinearConfig::new(self.action_hidden, self.act_dim).init(device),
        };
        Dpt {
            backbone,
            recon,
            action_head,
        }
    }
}

/// Runs `init` with the backend's generator seeded with `seed`, and draws every parameter of the module it returns
/// before returning: burn initialises parameters lazily, on first use, which would otherwise draw them from
/// whatever state the process-global generator is in then. A lock keeps concurrent initialisations (tests run in
/// parallel threads) from interleaving their draws.
pub fn seeded<T: Module>(device: &Device, seed: u64, init: impl FnOnce() -> T) -> T {
    static INIT: Mutex<()> = Mutex::new(());
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    let module = init();
    module.visit(&mut Materialise);
    module
}

/// Forces each lazily initialised parameter to be drawn now.
struct Materialise;

impl burn::module::ModuleVisitor for Materialise {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }
}

/// A batch of windows, left-padded to a common length L.
#[derive(Clone, Debug)]
pub struct DptInput {
    /// `[B, L, obs_dim]`.
    pub states: Tensor<3>,
    /// `[B, L, act_dim]`.
    pub actions: Tensor<3>,
    /// `[B, L]`: true where a step is padding (padding comes first).
    pub pad: Tensor<2, Bool>,
    /// `[B, 2L]`: true where a token is replaced by the mask token (token 2i is s_i, 2i+1 is a_i).
    pub mask: Option<Tensor<2, Bool>>,
    /// Append a masked state token after the last action, whose output predicts the next state.
    pub query_next: bool,
}

#[derive(Module, Debug)]
pub struct Backbone {
    pub state_embed: Linear,
    pub action_embed: Linear,
    /// The learned token that stands in for masked tokens and the next-state query.
    pub mask_token: Param<Tensor<1>>,
    pub encoder: TransformerEncoder,
    pub norm: LayerNorm,
    /// SimNorm group size; 0 when SimNorm is off.
    pub simnorm_group: usize,
}

impl Backbone {
    /// `[B, 2L (+1 with the query), d_model]`: one latent per token.
    pub fn forward(&self, input: &DptInput) -> Tensor<3> {
        let [b, l, _] = input.states.dims();
        let device = input.states.device();
        let s = self.state_embed.forward(input.states.clone());
        let a = self.action_embed.forward(input.actions.clone());
        let d = s.dims()[2];
        // interleave: [B, L, 2, d] -> [B, 2L, d]
        let mut x: Tensor<3> = Tensor::stack::<4>(vec![s, a], 2).reshape([b, 2 * l, d]);
        let mut pad: Tensor<2, Bool> =
            Tensor::stack::<3>(vec![input.pad.clone(), input.pad.clone()], 2).reshape([b, 2 * l]);
        let token = self.mask_token.val().reshape([1, 1, d]);
        if let Some(mask) = &input.mask {
            let m = mask.clone().unsqueeze_dim::<3>(2).expand([b, 2 * l, d]);
            x = x.mask_where(m, token.clone().expand([b, 2 * l, d]));
        }
        if input.query_next {
            x = Tensor::cat(vec![x, token.expand([b, 1, d])], 1);
            let never_pad =
                Tensor::<2, Bool>::from_data(TensorData::new(vec![false; b], [b, 1]), &device);
            pad = Tensor::cat(vec![pad, never_pad], 1);
        }
        let t = x.dims()[1];
        x = x + sinusoidal_from_end(t, d, &device).unsqueeze_dim::<3>(0);
        let h = self
            .encoder
            .forward(TransformerEncoderInput::new(x).mask_pad(pad));
        let h = self.norm.forward(h);
        if self.simnorm_group > 0 {
            simnorm(h, self.simnorm_group)
        } else {
            h
        }
    }
}

/// Decodes every token's latent back to the state or action it stands for (masked reconstruction, spec 3.2.1).
#[derive(Module, Debug)]
pub struct ReconstructionHead {
    pub state: Linear,
    pub action: Linear,
    /// The next-state query's output is a change added to the newest state ([`DptConfig::next_state_residual`]).
    pub residual: bool,
}

impl ReconstructionHead {
    /// `h: [B, 2L, d]` -> (`[B, L, obs_dim]` from state tokens, `[B, L, act_dim]` from action tokens).
    pub fn forward(&self, h: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let [b, t, d] = h.dims();
        let pairs: Tensor<4> = h.reshape([b, t / 2, 2, d]);
        let states = pairs.clone().narrow(2, 0, 1).reshape([b, t / 2, d]);
        let actions = pairs.narrow(2, 1, 1).reshape([b, t / 2, d]);
        (self.state.forward(states), self.action.forward(actions))
    }

    /// The next-state prediction from the query token's latent `[B, d]` -> `[B, obs_dim]`.
    pub fn next_state(&self, query: Tensor<2>) -> Tensor<2> {
        self.state.forward(query)
    }
}

/// The policy's action head (spec 3.3): an MLP over the pooled backbone output giving the action mean.
#[derive(Module, Debug)]
pub struct ActionHead {
    pub hidden: Linear,
    pub out: Linear,
}

impl ActionHead {
    /// `h: [B, T, d]`, `pad: [B, T]` (true = padding) -> `[B, act_dim]`.
    pub fn forward(&self, h: Tensor<3>, pad: Tensor<2, Bool>, pooling: Pooling) -> Tensor<2> {
        let [b, t, d] = h.dims();
        let pooled: Tensor<2> = match pooling {
            Pooling::Last => h.narrow(1, t - 1, 1).reshape([b, d]),
            Pooling::State => h.narrow(1, t - 2, 1).reshape([b, d]),
            Pooling::Mean => {
                let valid = pad.bool_not().float().unsqueeze_dim::<3>(2);
                let sum: Tensor<2> = (h * valid.clone()).sum_dim(1).reshape([b, d]);
                sum / valid.sum_dim(1).reshape([b, 1]).clamp_min(1.0)
            }
        };
        self.out.forward(relu(self.hidden.forward(pooled)))
    }
}

#[derive(Module, Debug)]
pub struct Dpt {
    pub backbone: Backbone,
    pub recon: ReconstructionHead,
    pub action_head: ActionHead,
}
