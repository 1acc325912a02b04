//! PPO's loss (SB3's, with the method's terms): the clipped surrogate, the value loss with optional clipping, the
//! entropy bonus (spec 4.2), the smoothness penalty on consecutive action means (spec 4.2) and the tanh soft-clipped
//! log-std (spec 4.5). [`Minibatch`] is what one minibatch brings from the rollout, for either engine;
//! [`tensor_loss`] is the tensor engine's loss as a burn graph (its gradients by autodiff), used by training and by
//! the test that checks the host engine's hand-derived gradients (`crate::ppo_host`) against it.
use crate::burn_nets::{ActorCritic, ActorInput};
use crate::policy::{
    LogStdBounds, gaussian_entropy, gaussian_log_prob, host, smoothness_penalty, tensor1, tensor2,
};
use burn::tensor::{Device, Int, Tensor, TensorData};

/// What one minibatch needs from the rollout (row-major, `m` rows).
pub struct Minibatch<'a> {
    pub obs: &'a [f32],
    pub actions: &'a [f32],
    pub old_logp: &'a [f32],
    /// Advantages, already normalised if they are to be.
    pub adv: &'a [f32],
    pub old_values: &'a [f32],
    pub returns: &'a [f32],
    /// For the smoothness term: (row k of this minibatch, observation of the step after it in its episode).
    pub successors: &'a [(usize, Vec<f32>)],
}

/// The loss's coefficients, as `[ppo]` gives them.
#[derive(Clone, Copy, Debug)]
pub struct LossCoefs {
    pub clip_range: f64,
    pub clip_range_vf: Option<f64>,
    pub vf_coef: f64,
    pub ent_coef: f64,
    pub smooth_coef: f64,
    pub bounds: Option<LogStdBounds>,
}

impl LossCoefs {
    pub fn of(p: &crate::config::PpoConfig) -> Self {
        Self {
            clip_range: p.clip_range,
            clip_range_vf: p.clip_range_vf,
            vf_coef: p.vf_coef,
            ent_coef: p.ent_coef,
            smooth_coef: p.smooth_coef,
            bounds: p.log_std_bounds,
        }
    }
}

/// The minibatch's statistics in the order the engines report them: policy loss, value loss, entropy loss (-H),
/// smoothness, approx KL, clip fraction.
pub type LossStats = [f32; 6];

/// The log-std in use: the raw parameter clipped into `bounds` (soft, spec 4.5; or the hard clamp), or as it is.
pub fn log_std(model: &ActorCritic, bounds: Option<LogStdBounds>) -> Tensor<1> {
    let raw = model.log_std.val();
    match bounds {
        Some(b) => b.apply_tensor(raw),
        None => raw,
    }
}

/// The tensor engine's loss on one minibatch: `policy + vf_coef value - ent_coef H + smooth_coef smoothness` as a
/// burn graph, and its statistics. `input` is the minibatch's actor input (its observations or history windows);
/// `next` the smoothness pairs (rows of this minibatch, and the actor input of the step after each), None when the
/// term is off or no row has a successor in its episode.
pub fn tensor_loss(
    model: &ActorCritic,
    mb: &Minibatch,
    input: &ActorInput,
    next: Option<(&[usize], ActorInput)>,
    c: &LossCoefs,
    device: &Device,
) -> (Tensor<1>, LossStats) {
    let m = mb.old_logp.len();
    let (ds, da) = (mb.obs.len() / m.max(1), mb.actions.len() / m.max(1));
    // policy loss
    let mean = model.actor.forward(input);
    let log_std = log_std(model, c.bounds);
    let logp = gaussian_log_prob(
        mean.clone(),
        log_std.clone(),
        tensor2(mb.actions.to_vec(), m, da, device),
    );
    let log_ratio = logp - tensor1(mb.old_logp.to_vec(), device);
    let ratio = log_ratio.clone().exp();
    let adv = tensor1(mb.adv.to_vec(), device);
    let s1 = ratio.clone() * adv.clone();
    let s2 = ratio.clone().clamp(1.0 - c.clip_range, 1.0 + c.clip_range) * adv;
    let policy_loss = s1.min_pair(s2).mean().neg();
    // value loss
    let v = model.value(tensor2(mb.obs.to_vec(), m, ds, device));
    let old_v = tensor1(mb.old_values.to_vec(), device);
    let v = match c.clip_range_vf {
        Some(r) => old_v.clone() + (v - old_v).clamp(-r, r),
        None => v,
    };
    let value_loss = (tensor1(mb.returns.to_vec(), device) - v)
        .powi_scalar(2)
        .mean();
    // entropy bonus
    let entropy = gaussian_entropy(log_std);
    let mut loss =
        policy_loss.clone() + value_loss.clone() * c.vf_coef - entropy.clone() * c.ent_coef;
    // smoothness penalty
    let mut smooth = Tensor::<1>::zeros([1], device);
    if let Some((rows, next_input)) = next {
        let ks: Vec<i64> = rows.iter().map(|&k| k as i64).collect();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(ks, [rows.len()]), device);
        let now = mean.select(0, idx);
        let next = model.actor.forward(&next_input);
        smooth = smoothness_penalty(now, next);
        loss = loss + smooth.clone() * c.smooth_coef;
    }
    // diagnostics
    let kl = ((ratio.clone() - 1.0) - log_ratio).mean();
    let clipped = (ratio - 1.0)
        .abs()
        .greater_elem(c.clip_range)
        .float()
        .mean();
    let stats = host(Tensor::cat(
        vec![
            policy_loss,
            value_loss,
            entropy.neg(),
            smooth,
            kl.detach(),
            clipped,
        ],
        0,
    ));
    (loss, stats.try_into().expect("six statistics"))
}
