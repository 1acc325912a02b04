//! TD-MPC2 (Hansen, Su, Wang 2024) as the authors' code (`nicklashansen/tdmpc2`) defines it, on host networks:
//! an encoder to a SimNorm latent, latent dynamics (SimNorm output), a reward head and an ensemble of `num_q` Q
//! functions (dropout on their first layer) by discrete regression (two-hot over `num_bins` symlog-spaced bins),
//! a Gaussian policy prior (tanh-squashed, log-std soft-bounded by tanh into [log_std_min, log_std_max]) trained by
//! the maximum-entropy objective on Q values divided by a running 5-95 percentile scale, and MPPI planning in the
//! latent space ([`mppi`]). One update (the authors' `_update`): TD targets `r + gamma min(Q_target(z', pi(z')))`
//! over two random members, a latent rollout of `horizon` steps from the encoded first observation, the joint loss
//! `consistency_coef * consistency + reward_coef * reward CE + value_coef * value CE` with weight `rho^t` per step,
//! one Adam step on it (encoder at `enc_lr_scale` x lr, global gradient norm clipped), then the policy step on the
//! detached latents, then Polyak targets. Seed steps of uniform random actions first, then as many updates at once,
//! then one per step.
//!
//! Departures, each a measured necessity or a documented equivalence: the policy's "scaled entropy" is
//! `-|A| * (Gaussian log-prob before the squash)`, which is what the authors' `-log_prob * (scaled / (log_prob +
//! 1e-8))` equals; the final elite is drawn from its categorical weights directly (the authors' Gumbel-max is a
//! draw from the same distribution). Single-threaded: a run is a function of its seed and configuration.
pub mod buffer;
pub mod math;
pub mod mppi;
pub mod net;

use crate::config::{EvalConfig, require_counts, require_nonnegative, require_positive};
use crate::error::AgentError;
use crate::flat::FlatNet;
use crate::ppo::{EvalEpisodes, EvalResult};
use crate::sac::concat_rows;
use bsp_core::{RandomState, derive_seed};
use bsp_env::VecEnv;
use bsp_env::wrappers::EnvConfig;
use bsp_nn::host::adam::BlockAdam;
use buffer::{Episode, EpisodeBuffer, Slices};
use math::{RunningScale, Support, two_of};
use mppi::MppiConfig;
use net::{TdActs, TdNet};
use std::path::Path;
use std::time::Instant;

/// `algo = "tdmpc2"`: the key that makes a configuration file a TD-MPC2 run's.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TdAlgo {
    Tdmpc2,
}

/// A TD-MPC2 run (`bsp train --algo tdmpc2`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TdRunConfig {
    pub algo: TdAlgo,
    #[serde(default)]
    pub seed: u64,
    /// Environment control steps (a decision counts `env.action_repeat` of them; the authors use 2).
    pub total_steps: usize,
    #[serde(default)]
    pub env: EnvConfig,
    #[serde(default)]
    pub tdmpc2: TdConfig,
    #[serde(default)]
    pub eval: EvalConfig,
}

/// The `[tdmpc2]` section; defaults are the authors' `config.yaml` (model size 5).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TdConfig {
    /// The authors' presets by parameter count: 1, 5, 19, 48 or 317 (millions).
    pub model_size: usize,
    /// Overrides of the preset's widths (None: the preset's), as the authors' keys of the same names.
    pub enc_dim: Option<usize>,
    pub mlp_dim: Option<usize>,
    pub latent_dim: Option<usize>,
    pub num_q: Option<usize>,
    /// Plan with MPPI (false: act with the policy prior alone).
    pub plan: bool,
    pub batch_size: usize,
    pub horizon: usize,
    pub rho: f64,
    pub lr: f64,
    pub enc_lr_scale: f64,
    pub grad_clip_norm: f64,
    pub tau: f64,
    /// None: the authors' heuristic from the episode length in decisions, clamp((L/5 - 1)/(L/5), 0.95, 0.995).
    pub discount: Option<f64>,
    pub buffer_size: usize,
    /// Decisions of uniform random actions (and the updates at once after them); None: max(1000, 5 x episode
    /// length in decisions), the authors' rule.
    pub seed_steps: Option<usize>,
    pub consistency_coef: f64,
    pub reward_coef: f64,
    pub value_coef: f64,
    pub entropy_coef: f64,
    pub log_std_min: f64,
    pub log_std_max: f64,
    pub num_bins: usize,
    pub vmin: f64,
    pub vmax: f64,
    pub simnorm_dim: usize,
    pub dropout: f64,
    pub iterations: usize,
    pub num_samples: usize,
    pub num_elites: usize,
    pub num_pi_trajs: usize,
    pub min_std: f64,
    pub max_std: f64,
    pub temperature: f64,
    /// Decisions per logged iteration (one line of metrics.jsonl; checkpoints fall between iterations).
    pub log_every: usize,
}

impl Default for TdConfig {
    fn default() -> Self {
        Self {
            model_size: 5,
            enc_dim: None,
            mlp_dim: None,
            latent_dim: None,
            num_q: None,
            plan: true,
            batch_size: 256,
            horizon: 3,
            rho: 0.5,
            lr: 3e-4,
            enc_lr_scale: 0.3,
            grad_clip_norm: 20.0,
            tau: 0.01,
            discount: None,
            buffer_size: 1_000_000,
            seed_steps: None,
            consistency_coef: 20.0,
            reward_coef: 0.1,
            value_coef: 0.1,
            entropy_coef: 1e-4,
            log_std_min: -10.0,
            log_std_max: 2.0,
            num_bins: 101,
            vmin: -10.0,
            vmax: 10.0,
            simnorm_dim: 8,
            dropout: 0.01,
            iterations: 6,
            num_samples: 512,
            num_elites: 64,
            num_pi_trajs: 24,
            min_std: 0.05,
            max_std: 2.0,
            temperature: 0.5,
            log_every: 500,
        }
    }
}

/// The widths of a model-size preset (the authors' `MODEL_SIZE`): encoder width, MLP width, latent, encoder
/// layers, Q functions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    pub enc_dim: usize,
    pub mlp_dim: usize,
    pub latent_dim: usize,
    pub num_enc_layers: usize,
    pub num_q: usize,
}

pub fn model_dims(size: usize) -> Option<Dims> {
    let d = |enc_dim, mlp_dim, latent_dim, num_enc_layers, num_q| Dims {
        enc_dim,
        mlp_dim,
        latent_dim,
        num_enc_layers,
        num_q,
    };
    Some(match size {
        1 => d(256, 384, 128, 2, 2),
        5 => d(256, 512, 512, 2, 5),
        19 => d(1024, 1024, 768, 3, 5),
        48 => d(1792, 1792, 768, 4, 5),
        317 => d(4096, 4096, 1376, 5, 8),
        _ => return None,
    })
}

/// The TD-MPC2 preset of a task (`configs/tdmpc2/<task>.toml`).
pub fn preset(task: &str) -> Option<&'static str> {
    match bsp_env::preset_name(task) {
        "walker-stand" => Some(include_str!("../../../../configs/tdmpc2/walker-stand.toml")),
        "walker-walk" => Some(include_str!("../../../../configs/tdmpc2/walker-walk.toml")),
        "walker-run" => Some(include_str!("../../../../configs/tdmpc2/walker-run.toml")),
        _ => None,
    }
}

/// Whether TOML text is a TD-MPC2 configuration (its `algo` key says "tdmpc2").
pub fn is_tdmpc2(text: &str) -> bool {
    toml::from_str::<toml::Table>(text)
        .ok()
        .and_then(|t| {
            t.get("algo")
                .and_then(|v| v.as_str().map(|s| s == "tdmpc2"))
        })
        .unwrap_or(false)
}

impl TdRunConfig {
    pub fn parse(text: &str, sets: &[String]) -> Result<Self, AgentError> {
        let cfg: Self = crate::config::parse_with_sets(text, sets)?;
        crate::config::refuse_required_unsets(&cfg, sets)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    /// The preset's widths with the overrides applied.
    pub fn dims(&self) -> Dims {
        let t = &self.tdmpc2;
        let d = model_dims(t.model_size).expect("validated model size");
        Dims {
            enc_dim: t.enc_dim.unwrap_or(d.enc_dim),
            mlp_dim: t.mlp_dim.unwrap_or(d.mlp_dim),
            latent_dim: t.latent_dim.unwrap_or(d.latent_dim),
            num_enc_layers: d.num_enc_layers,
            num_q: t.num_q.unwrap_or(d.num_q),
        }
    }

    pub fn mppi(&self) -> MppiConfig {
        let t = &self.tdmpc2;
        MppiConfig {
            horizon: t.horizon,
            samples: t.num_samples,
            elites: t.num_elites,
            iterations: t.iterations,
            pi_trajs: t.num_pi_trajs,
            min_std: t.min_std as f32,
            max_std: t.max_std as f32,
            temperature: t.temperature as f32,
        }
    }

    /// Decisions the run makes.
    fn decisions(&self) -> usize {
        self.total_steps.div_ceil(self.env.action_repeat.max(1))
    }

    pub fn validate(&self) -> Result<(), AgentError> {
        self.env.validate()?;
        let t = &self.tdmpc2;
        if model_dims(t.model_size).is_none() {
            return Err(AgentError::Config(format!(
                "tdmpc2.model_size must be one of the authors' presets 1, 5, 19, 48, 317 (millions of parameters), \
                 got {}",
                t.model_size
            )));
        }
        if self.env.dead_end.enabled {
            return Err(AgentError::Config(
                "TD-MPC2 bootstraps through every step (no termination): set env.dead_end.enabled = false".into(),
            ));
        }
        let (body, tasks) = self.env.tasks()?;
        if tasks.len() != 1 {
            return Err(AgentError::Config(format!(
                "env.task: TD-MPC2 trains on one task, not the {body} body's cycle"
            )));
        }
        let counts = [
            ("total_steps", self.total_steps),
            ("tdmpc2.batch_size", t.batch_size),
            ("tdmpc2.horizon", t.horizon),
            ("tdmpc2.buffer_size", t.buffer_size),
            ("tdmpc2.iterations", t.iterations),
            ("tdmpc2.num_samples", t.num_samples),
            ("tdmpc2.num_elites", t.num_elites),
            ("tdmpc2.simnorm_dim", t.simnorm_dim),
            ("tdmpc2.log_every", t.log_every),
            ("eval.episodes", self.eval.episodes),
        ];
        require_counts(&counts)?;
        if t.num_pi_trajs >= t.num_samples || t.num_elites > t.num_samples {
            return Err(AgentError::Config(format!(
                "tdmpc2: num_pi_trajs ({}) must be below num_samples ({}) and num_elites ({}) at most it",
                t.num_pi_trajs, t.num_samples, t.num_elites
            )));
        }
        let d = self.dims();
        if d.enc_dim == 0 || d.mlp_dim == 0 || d.latent_dim == 0 || d.num_q < 2 {
            return Err(AgentError::Config(
                "tdmpc2: enc_dim, mlp_dim and latent_dim must be at least 1 and num_q at least 2 (targets read two \
                 Q functions)"
                    .into(),
            ));
        }
        if !d.latent_dim.is_multiple_of(t.simnorm_dim) {
            return Err(AgentError::Config(format!(
                "tdmpc2.simnorm_dim ({}) must divide the latent width ({})",
                t.simnorm_dim, d.latent_dim
            )));
        }
        if t.num_bins < 2 || !(t.vmin.is_finite() && t.vmax.is_finite() && t.vmin < t.vmax) {
            return Err(AgentError::Config(
                "tdmpc2.num_bins must be at least 2 and tdmpc2.vmin below tdmpc2.vmax (discrete regression)".into(),
            ));
        }
        for (k, v) in [
            ("tdmpc2.rho", t.rho),
            ("tdmpc2.tau", t.tau),
            ("tdmpc2.dropout", t.dropout),
        ] {
            if !(0.0..=1.0).contains(&v) || (k == "tdmpc2.dropout" && v >= 1.0) {
                return Err(AgentError::Config(format!(
                    "{k} must be in [0, 1), got {v}"
                )));
            }
        }
        if let Some(g) = t.discount
            && !(0.0..1.0).contains(&g)
        {
            return Err(AgentError::Config(format!(
                "tdmpc2.discount must be in [0, 1), got {g}"
            )));
        }
        require_positive(&[
            ("tdmpc2.lr", t.lr),
            ("tdmpc2.enc_lr_scale", t.enc_lr_scale),
            ("tdmpc2.grad_clip_norm", t.grad_clip_norm),
            ("tdmpc2.min_std", t.min_std),
            ("tdmpc2.max_std", t.max_std),
            ("tdmpc2.temperature", t.temperature),
        ])?;
        require_nonnegative(&[
            ("tdmpc2.consistency_coef", t.consistency_coef),
            ("tdmpc2.reward_coef", t.reward_coef),
            ("tdmpc2.value_coef", t.value_coef),
            ("tdmpc2.entropy_coef", t.entropy_coef),
        ])?;
        if t.min_std > t.max_std
            || !(t.log_std_min.is_finite()
                && t.log_std_max.is_finite()
                && t.log_std_min < t.log_std_max)
        {
            return Err(AgentError::Config(
                "tdmpc2: min_std must not exceed max_std, and log_std_min must be below log_std_max".into(),
            ));
        }
        let ds = body.obs_dim() as f64;
        let need = bsp_core::memory::Need {
            what: "the replay buffer",
            keys: "tdmpc2.buffer_size (or the run's decisions, total_steps / env.action_repeat, if fewer)",
            bytes: t.buffer_size.min(self.decisions()) as f64
                * (ds + body.act_dim() as f64 + 1.0)
                * 4.0,
        };
        bsp_core::memory::check_fits(&[need], None)?;
        Ok(())
    }
}

/// What one logged iteration did (means over its updates).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct TdStats {
    pub update: usize,
    /// Environment control steps so far.
    pub step: usize,
    pub gradient_steps: usize,
    pub episodic_return: Option<f64>,
    pub episodes: usize,
    pub sps: f64,
    pub consistency_loss: f64,
    pub reward_loss: f64,
    pub value_loss: f64,
    pub total_loss: f64,
    pub grad_norm: f64,
    pub pi_loss: f64,
    pub pi_grad_norm: f64,
    pub pi_entropy: f64,
    pub pi_scale: f64,
    pub plan_seconds: f64,
    pub update_seconds: f64,
}

/// One update's numbers.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateInfo {
    pub consistency_loss: f64,
    pub reward_loss: f64,
    pub value_loss: f64,
    pub total_loss: f64,
    pub grad_norm: f64,
    pub pi_loss: f64,
    pub pi_grad_norm: f64,
    pub pi_entropy: f64,
}

/// [`TdMpc2::world_model_grads`]: the loss terms (each already averaged over the horizon and, for the value, the
/// ensemble), their weighted sum, the gradients (encoder, dynamics, reward, each Q) and the rollout's latents
/// `[H + 1, B, L]`.
pub struct WorldModelGrads {
    pub consistency: f64,
    pub reward: f64,
    pub value: f64,
    pub total: f64,
    pub grads: Vec<Vec<f32>>,
    pub zs: Vec<f32>,
}

/// The policy prior's output on latents: squashed sample, squashed mean and what the backward needs.
struct PiOut {
    action: Vec<f32>,
    mean: Vec<f32>,
    eps: Vec<f32>,
    std: Vec<f32>,
    /// `tanh` of the raw log-std output (for the soft bound's derivative).
    th: Vec<f32>,
    /// Gaussian log-prob (before the squash), per row.
    log_prob: Vec<f32>,
}

/// Everything of a [`TdMpc2`] between two iterations that weights, moments and the replay do not hold.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TdState {
    steps: usize,
    decisions: usize,
    iterations: usize,
    gradient_steps: usize,
    scale: RunningScale,
    adam_steps: Vec<u64>,
    obs: Vec<f64>,
    episode: Episode,
    ep_return: f64,
    prev_mean: Option<Vec<f32>>,
    streams: Vec<RandomState>,
    envs: (Vec<bsp_env::EnvSnapshot>, bool),
    eval_envs: (Vec<bsp_env::EnvSnapshot>, bool),
}

/// The random streams of a run, each from the root seed.
#[derive(Clone, Debug)]
struct Streams {
    /// Seed-step actions.
    explore: RandomState,
    /// MPPI and the policy prior's noise while acting in training.
    plan: RandomState,
    /// Replay sampling.
    sample: RandomState,
    /// Policy noise inside updates (TD targets, policy step).
    noise: RandomState,
    /// Dropout masks.
    dropout: RandomState,
    /// Which two Q functions a target or policy step reads.
    pick: RandomState,
    /// Planning during evaluation.
    eval: RandomState,
}

impl Streams {
    fn new(seed: u64) -> Self {
        let s = |name| RandomState::new(derive_seed(seed, name, 0));
        Self {
            explore: s("tdmpc2-explore"),
            plan: s("tdmpc2-plan"),
            sample: s("tdmpc2-replay"),
            noise: s("tdmpc2-noise"),
            dropout: s("tdmpc2-dropout"),
            pick: s("tdmpc2-pick"),
            eval: s("tdmpc2-eval"),
        }
    }

    fn to_vec(&self) -> Vec<RandomState> {
        vec![
            self.explore.clone(),
            self.plan.clone(),
            self.sample.clone(),
            self.noise.clone(),
            self.dropout.clone(),
            self.pick.clone(),
            self.eval.clone(),
        ]
    }

    fn from_vec(v: Vec<RandomState>) -> Option<Self> {
        let [explore, plan, sample, noise, dropout, pick, eval]: [RandomState; 7] =
            v.try_into().ok()?;
        Some(Self {
            explore,
            plan,
            sample,
            noise,
            dropout,
            pick,
            eval,
        })
    }
}

pub struct TdMpc2 {
    pub cfg: TdRunConfig,
    pub dims: Dims,
    pub enc: TdNet,
    pub dynamics: TdNet,
    pub reward: TdNet,
    pub pi: TdNet,
    pub qs: Vec<TdNet>,
    pub q_target: Vec<TdNet>,
    /// Encoder, dynamics, reward, then one per Q function.
    opt: Vec<BlockAdam>,
    opt_pi: BlockAdam,
    pub scale: RunningScale,
    pub support: Support,
    pub discount: f32,
    pub seed_steps: usize,
    envs: VecEnv,
    eval_envs: VecEnv,
    pub buffer: EpisodeBuffer,
    episode: Episode,
    ep_return: f64,
    obs: Vec<f64>,
    prev_mean: Option<Vec<f32>>,
    rng: Streams,
    pub steps: usize,
    pub decisions: usize,
    pub iterations: usize,
    pub gradient_steps: usize,
    obs_dim: usize,
    act_dim: usize,
    low: Vec<f64>,
    high: Vec<f64>,
}

/// `0.5 ln(2 pi)`, the authors' constant in the Gaussian log-prob.
const HALF_LOG_2PI: f32 = 0.918_938_5;

impl TdMpc2 {
    pub fn new(cfg: TdRunConfig) -> Result<Self, AgentError> {
        cfg.validate()?;
        let envs = VecEnv::from_config(
            &cfg.env,
            1,
            derive_seed(cfg.seed, "train-envs", 0) as u64,
            1,
        )?;
        let eval_envs = VecEnv::from_config(
            &cfg.env,
            cfg.eval.episodes,
            derive_seed(cfg.seed, "eval-envs", 0) as u64,
            1,
        )?;
        let spec = envs.spec().clone();
        let (ds, da) = (spec.obs_dim, spec.act_dim);
        let t = &cfg.tdmpc2;
        let d = cfg.dims();
        let (l, m) = (d.latent_dim, d.mlp_dim);
        let sn = Some(t.simnorm_dim);
        let mut init = RandomState::new(derive_seed(cfg.seed, "tdmpc2-init", 0));
        let enc_hidden = vec![d.enc_dim; d.num_enc_layers.saturating_sub(1).max(1)];
        let enc = TdNet::new(ds, &enc_hidden, l, sn, 0.0, false, &mut init);
        let dynamics = TdNet::new(l + da, &[m, m], l, sn, 0.0, false, &mut init);
        let reward = TdNet::new(l + da, &[m, m], t.num_bins, None, 0.0, true, &mut init);
        let pi = TdNet::new(l, &[m, m], 2 * da, None, 0.0, false, &mut init);
        let qs: Vec<TdNet> = (0..d.num_q)
            .map(|_| {
                TdNet::new(
                    l + da,
                    &[m, m],
                    t.num_bins,
                    None,
                    t.dropout as f32,
                    true,
                    &mut init,
                )
            })
            .collect();
        let opt = [&enc, &dynamics, &reward]
            .into_iter()
            .chain(qs.iter())
            .map(|n| BlockAdam::new(n.params.len(), 1e-8, 0.0))
            .collect();
        let opt_pi = BlockAdam::new(pi.params.len(), 1e-5, 0.0);
        let episode_len = spec.time_limit;
        let discount = t.discount.unwrap_or_else(|| {
            let frac = episode_len as f64 / 5.0;
            ((frac - 1.0) / frac).clamp(0.95, 0.995)
        }) as f32;
        let seed_steps = t.seed_steps.unwrap_or((5 * episode_len).max(1000));
        Ok(Self {
            dims: d,
            q_target: qs.clone(),
            qs,
            enc,
            dynamics,
            reward,
            pi,
            opt,
            opt_pi,
            scale: RunningScale::default(),
            support: Support::new(t.num_bins, t.vmin as f32, t.vmax as f32),
            discount,
            seed_steps,
            envs,
            eval_envs,
            buffer: EpisodeBuffer::new(t.buffer_size, ds, da),
            episode: Episode::default(),
            ep_return: 0.0,
            obs: Vec::new(),
            prev_mean: None,
            rng: Streams::new(cfg.seed),
            steps: 0,
            decisions: 0,
            iterations: 0,
            gradient_steps: 0,
            obs_dim: ds,
            act_dim: da,
            low: spec.action_low.clone(),
            high: spec.action_high.clone(),
            cfg,
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    fn env_action(&self, a: &[f32]) -> Vec<f64> {
        crate::policy::to_bounds(a, &self.low, &self.high)
    }

    /// The policy prior on latents `z` (`[rows, L]`), sampled with noise from `rng` (None: noise 0).
    fn pi_forward(&self, z: &[f32], acts: &mut TdActs, rng: Option<&mut RandomState>) -> PiOut {
        self.pi.forward(z, acts, None);
        let da = self.act_dim;
        let rows = acts.rows;
        let (lo, hi) = (
            self.cfg.tdmpc2.log_std_min as f32,
            self.cfg.tdmpc2.log_std_max as f32,
        );
        let dif = hi - lo;
        let eps: Vec<f32> = match rng {
            Some(r) => (0..rows * da).map(|_| r.normal() as f32).collect(),
            None => vec![0.0; rows * da],
        };
        let mut o = PiOut {
            action: vec![0.0; rows * da],
            mean: vec![0.0; rows * da],
            std: vec![0.0; rows * da],
            th: vec![0.0; rows * da],
            log_prob: vec![0.0; rows],
            eps,
        };
        for r in 0..rows {
            let row = &acts.out[r * 2 * da..(r + 1) * 2 * da];
            let mut lp = 0.0f32;
            for j in 0..da {
                let i = r * da + j;
                let th = row[da + j].tanh();
                let log_std = lo + 0.5 * dif * (th + 1.0);
                let std = log_std.exp();
                let e = o.eps[i];
                lp += -0.5 * e * e - log_std - HALF_LOG_2PI;
                o.th[i] = th;
                o.std[i] = std;
                o.mean[i] = row[j].tanh();
                o.action[i] = (row[j] + e * std).tanh();
            }
            o.log_prob[r] = lp;
        }
        o
    }

    /// Q values (decoded) of members `which` on `[z, a]` rows, in evaluation mode; their mean or minimum.
    fn q_pair(&self, nets: &[TdNet], which: [usize; 2], x: &[f32], min: bool) -> Vec<f32> {
        let nb = self.support.len();
        let mut p = vec![0.0f32; nb];
        let a = nets[which[0]].output(x);
        let b = nets[which[1]].output(x);
        a.chunks_exact(nb)
            .zip(b.chunks_exact(nb))
            .map(|(la, lb)| {
                let v = [
                    self.support.decode(la, &mut p),
                    self.support.decode(lb, &mut p),
                ];
                reduce_pair(&v, [0, 1], min)
            })
            .collect()
    }

    /// Decoded reward predictions of `[z, a]` rows.
    fn reward_of(&self, x: &[f32]) -> Vec<f32> {
        let nb = self.support.len();
        let mut p = vec![0.0f32; nb];
        self.reward
            .output(x)
            .chunks_exact(nb)
            .map(|l| self.support.decode(l, &mut p))
            .collect()
    }

    /// The value of action sequences `[H, N, A]` from latent `z` (`[L]`): discounted predicted rewards plus the
    /// discounted Q of the policy's action at the end (the authors' `_estimate_value`).
    fn estimate_value(&self, z: &[f32], actions: &[f32], rng: &mut RandomState) -> Vec<f32> {
        let (h, da, l) = (self.cfg.tdmpc2.horizon, self.act_dim, self.dims.latent_dim);
        let n = actions.len() / (h * da);
        let mut zs: Vec<f32> = z.repeat(n);
        let mut g = vec![0.0f32; n];
        let mut disc = 1.0f32;
        for t in 0..h {
            let x = concat_rows(&zs, l, &actions[t * n * da..(t + 1) * n * da], da);
            let r = self.reward_of(&x);
            zs = self.dynamics.output(&x);
            g.iter_mut().zip(&r).for_each(|(gi, ri)| *gi += disc * ri);
            disc *= self.discount;
        }
        let mut acts = TdActs::default();
        let a = self.pi_forward(&zs, &mut acts, Some(rng)).action;
        let which = two_of(self.dims.num_q, rng);
        let q = self.q_pair(&self.qs, which, &concat_rows(&zs, l, &a, da), false);
        g.iter_mut().zip(&q).for_each(|(gi, qi)| *gi += disc * qi);
        g
    }

    /// An action for raw observation `obs` (policy space): MPPI (or the policy prior with `tdmpc2.plan = false`)
    /// from the encoded state; `prev_mean` is the warm start, updated.
    fn act(
        &self,
        obs: &[f64],
        prev_mean: &mut Option<Vec<f32>>,
        rng: &mut RandomState,
        eval_mode: bool,
    ) -> Vec<f32> {
        let x: Vec<f32> = obs.iter().map(|&v| v as f32).collect();
        let z = self.enc.output(&x);
        let mut acts = TdActs::default();
        if !self.cfg.tdmpc2.plan {
            let o = self.pi_forward(&z, &mut acts, (!eval_mode).then_some(&mut *rng));
            return if eval_mode { o.mean } else { o.action };
        }
        let c = self.cfg.mppi();
        let (h, p, da, l) = (c.horizon, c.pi_trajs, self.act_dim, self.dims.latent_dim);
        let mut pi_actions = vec![0.0f32; h * p * da];
        if p > 0 {
            let mut zz = z.repeat(p);
            for t in 0..h {
                let a = self.pi_forward(&zz, &mut acts, Some(rng)).action;
                if t + 1 < h {
                    zz = self.dynamics.output(&concat_rows(&zz, l, &a, da));
                }
                pi_actions[t * p * da..(t + 1) * p * da].copy_from_slice(&a);
            }
        }
        // The value function's draws (policy noise, Q pairs) from a stream seeded by the planner's.
        let mut vr = RandomState::new(rng.next_u32());
        let plan = mppi::plan(
            &c,
            da,
            prev_mean.as_deref(),
            &pi_actions,
            |a| self.estimate_value(&z, a, &mut vr),
            rng,
            eval_mode,
        );
        *prev_mean = Some(plan.mean);
        plan.action
    }

    /// The training action for the current observation (planning as in training, warm start kept): for
    /// benchmarks. Resets the env first if it has not started.
    pub fn act_now(&mut self) -> Result<Vec<f32>, AgentError> {
        if self.obs.is_empty() {
            self.obs = self.envs.reset()?.0;
        }
        let mut pm = self.prev_mean.take();
        let mut rng = std::mem::replace(&mut self.rng.plan, RandomState::new(0));
        let obs = self.obs.clone();
        let a = self.act(&obs, &mut pm, &mut rng, false);
        self.rng.plan = rng;
        self.prev_mean = pm;
        Ok(a)
    }

    /// One update on a batch from the replay (the authors' `_update`, then `update_pi`, then the Polyak step).
    pub fn update(&mut self) -> Result<UpdateInfo, AgentError> {
        let t = self.cfg.tdmpc2.clone();
        let s = self
            .buffer
            .sample(t.batch_size, t.horizon, &mut self.rng.sample);
        let (td, next_z) = self.td_targets(&s);
        let mut w = self.world_model_grads(&s, &td, &next_z, true);
        if !w.total.is_finite() {
            return Err(AgentError::NonFinite(format!(
                "loss: update {} had a non-finite world-model loss (consistency {}, reward {}, value {})",
                self.gradient_steps + 1,
                w.consistency,
                w.reward,
                w.value
            )));
        }
        let grad_norm = clip_all(&mut w.grads, t.grad_clip_norm);
        {
            let mut nets: Vec<&mut TdNet> =
                vec![&mut self.enc, &mut self.dynamics, &mut self.reward];
            nets.extend(self.qs.iter_mut());
            for (k, ((net, g), opt)) in nets
                .into_iter()
                .zip(&w.grads)
                .zip(&mut self.opt)
                .enumerate()
            {
                let lr = if k == 0 { t.lr * t.enc_lr_scale } else { t.lr };
                opt.step(&mut net.params, g, lr, None);
            }
        }
        // The policy on the detached latents.
        let (pi_loss, pi_grad_norm, pi_entropy) =
            self.update_pi(&w.zs, t.horizon + 1, t.batch_size)?;
        for (tg, q) in self.q_target.iter_mut().zip(&self.qs) {
            polyak(&mut tg.params, &q.params, t.tau as f32);
        }
        self.gradient_steps += 1;
        Ok(UpdateInfo {
            consistency_loss: w.consistency,
            reward_loss: w.reward,
            value_loss: w.value,
            total_loss: w.total,
            grad_norm,
            pi_loss,
            pi_grad_norm,
            pi_entropy,
        })
    }

    /// TD targets of sub-trajectories `s` (`[H, B]`): `r + gamma min(Q_target(z', a'))` over two random target
    /// members, `z'` the encoded next observation, `a'` the policy prior's sample there; and `z'` (`[H, B, L]`),
    /// the consistency targets.
    pub fn td_targets(&mut self, s: &Slices) -> (Vec<f32>, Vec<f32>) {
        let (ds, da, l) = (self.obs_dim, self.act_dim, self.dims.latent_dim);
        let b = s.rewards.len() / self.cfg.tdmpc2.horizon;
        let next_z = self.enc.output(&s.obs[b * ds..]);
        let mut acts = TdActs::default();
        let mut noise = std::mem::replace(&mut self.rng.noise, RandomState::new(0));
        let next_a = self.pi_forward(&next_z, &mut acts, Some(&mut noise)).action;
        self.rng.noise = noise;
        let which = two_of(self.dims.num_q, &mut self.rng.pick);
        let tq = self.q_pair(
            &self.q_target,
            which,
            &concat_rows(&next_z, l, &next_a, da),
            true,
        );
        let td = s
            .rewards
            .iter()
            .zip(&tq)
            .map(|(r, q)| r + self.discount * q)
            .collect();
        (td, next_z)
    }

    /// The joint world-model loss on sub-trajectories `s` with TD targets `td` and consistency targets `next_z`
    /// (both held fixed, as the authors' `no_grad` targets), and its gradient per network (encoder, dynamics,
    /// reward, each Q), unclipped; dropout in the Q functions when `dropout`.
    pub fn world_model_grads(
        &mut self,
        s: &Slices,
        td: &[f32],
        next_z: &[f32],
        dropout: bool,
    ) -> WorldModelGrads {
        let t = self.cfg.tdmpc2.clone();
        let (h, ds, da, l) = (t.horizon, self.obs_dim, self.act_dim, self.dims.latent_dim);
        let b = s.rewards.len() / h;
        let nb = self.support.len();
        let nq = self.dims.num_q;
        // Latent rollout.
        let obs0 = &s.obs[..b * ds];
        let mut enc_acts = TdActs::default();
        self.enc.forward(obs0, &mut enc_acts, None);
        let mut zs: Vec<Vec<f32>> = vec![enc_acts.out.clone()];
        let mut xins: Vec<Vec<f32>> = Vec::with_capacity(h);
        let mut dyn_acts: Vec<TdActs> = Vec::with_capacity(h);
        let mut consistency = 0.0f64;
        let mut dz: Vec<Vec<f32>> = vec![vec![0.0f32; b * l]; h + 1];
        for k in 0..h {
            let x = concat_rows(&zs[k], l, &s.actions[k * b * da..(k + 1) * b * da], da);
            let mut a = TdActs::default();
            self.dynamics.forward(&x, &mut a, None);
            let w = t.rho.powi(k as i32);
            let target = &next_z[k * b * l..(k + 1) * b * l];
            let mut se = 0.0f64;
            let cg = (t.consistency_coef * w / h as f64 * 2.0 / (b * l) as f64) as f32;
            for ((g, &zv), &tv) in dz[k + 1].iter_mut().zip(&a.out).zip(target) {
                let e = zv - tv;
                se += (e as f64) * (e as f64);
                *g += cg * e;
            }
            consistency += w * se / (b * l) as f64;
            zs.push(a.out.clone());
            xins.push(x);
            dyn_acts.push(a);
        }
        let xall: Vec<f32> = xins.concat();
        // Reward and value heads on every step's latent.
        let mut rew_acts = TdActs::default();
        self.reward.forward(&xall, &mut rew_acts, None);
        let mut d_rew = vec![0.0f32; h * b * nb];
        let mut reward_loss = 0.0f64;
        for k in 0..h {
            let w = t.rho.powi(k as i32);
            let gscale = (t.reward_coef * w / (h * b) as f64) as f32;
            for i in k * b..(k + 1) * b {
                let dl = &mut d_rew[i * nb..(i + 1) * nb];
                let ce =
                    self.support
                        .soft_ce(&rew_acts.out[i * nb..(i + 1) * nb], s.rewards[i], dl);
                dl.iter_mut().for_each(|v| *v *= gscale);
                reward_loss += w * ce as f64 / b as f64;
            }
        }
        let mut grads: Vec<Vec<f32>> = [&self.enc, &self.dynamics, &self.reward]
            .into_iter()
            .chain(self.qs.iter())
            .map(|n| vec![0.0f32; n.params.len()])
            .collect();
        let mut dx = self
            .reward
            .backward(&xall, &rew_acts, &d_rew, Some(&mut grads[2]), true)
            .expect("input gradient");
        let mut value_loss = 0.0f64;
        for q in 0..nq {
            let mut qa = TdActs::default();
            self.qs[q].forward(&xall, &mut qa, dropout.then_some(&mut self.rng.dropout));
            let mut dq = vec![0.0f32; h * b * nb];
            for k in 0..h {
                let w = t.rho.powi(k as i32);
                let gscale = (t.value_coef * w / (h * nq * b) as f64) as f32;
                for i in k * b..(k + 1) * b {
                    let dl = &mut dq[i * nb..(i + 1) * nb];
                    let ce = self
                        .support
                        .soft_ce(&qa.out[i * nb..(i + 1) * nb], td[i], dl);
                    dl.iter_mut().for_each(|v| *v *= gscale);
                    value_loss += w * ce as f64 / b as f64;
                }
            }
            let dxi = self.qs[q]
                .backward(&xall, &qa, &dq, Some(&mut grads[3 + q]), true)
                .expect("input gradient");
            dx.iter_mut().zip(&dxi).for_each(|(a, b)| *a += b);
        }
        for k in 0..h {
            for r in 0..b {
                let row = (k * b + r) * (l + da);
                dz[k][r * l..(r + 1) * l]
                    .iter_mut()
                    .zip(&dx[row..row + l])
                    .for_each(|(a, b)| *a += b);
            }
        }
        // Back through the rollout, then the encoder.
        for k in (0..h).rev() {
            let gk1 = std::mem::take(&mut dz[k + 1]);
            let di = self
                .dynamics
                .backward(&xins[k], &dyn_acts[k], &gk1, Some(&mut grads[1]), true)
                .expect("input gradient");
            for r in 0..b {
                dz[k][r * l..(r + 1) * l]
                    .iter_mut()
                    .zip(&di[r * (l + da)..r * (l + da) + l])
                    .for_each(|(a, b)| *a += b);
            }
        }
        self.enc
            .backward(obs0, &enc_acts, &dz[0], Some(&mut grads[0]), false);
        let consistency = consistency / h as f64;
        let reward = reward_loss / h as f64;
        let value = value_loss / (h * nq) as f64;
        WorldModelGrads {
            consistency,
            reward,
            value,
            total: t.consistency_coef * consistency + t.reward_coef * reward + t.value_coef * value,
            grads,
            zs: zs.concat(),
        }
    }

    /// The policy step on latents `zp` (`[T, B, L]`): loss `mean_t rho^t mean_b -(entropy_coef * scaled entropy +
    /// Q / scale)` with Q the mean of two random members (training mode: dropout) whose parameters stay fixed.
    fn update_pi(
        &mut self,
        zp: &[f32],
        steps: usize,
        b: usize,
    ) -> Result<(f64, f64, f64), AgentError> {
        let t = self.cfg.tdmpc2.clone();
        let (da, l, nb) = (self.act_dim, self.dims.latent_dim, self.support.len());
        let rows = steps * b;
        let mut acts = TdActs::default();
        let mut noise = std::mem::replace(&mut self.rng.noise, RandomState::new(0));
        let o = self.pi_forward(zp, &mut acts, Some(&mut noise));
        self.rng.noise = noise;
        let x = concat_rows(zp, l, &o.action, da);
        let which = two_of(self.dims.num_q, &mut self.rng.pick);
        let mut qacts = [TdActs::default(), TdActs::default()];
        let mut q = vec![0.0f32; rows];
        let mut probs = [vec![0.0f32; rows * nb], vec![0.0f32; rows * nb]];
        for (m, &w) in which.iter().enumerate() {
            self.qs[w].forward(&x, &mut qacts[m], Some(&mut self.rng.dropout));
            for r in 0..rows {
                let v = self.support.decode(
                    &qacts[m].out[r * nb..(r + 1) * nb],
                    &mut probs[m][r * nb..(r + 1) * nb],
                );
                q[r] += 0.5 * v;
            }
        }
        self.scale.update(&q[..b], t.tau as f32);
        let sc = self.scale.value;
        let a_dim = da as f32;
        let mut loss = 0.0f64;
        let mut entropy = 0.0f64;
        let mut dlogits = [vec![0.0f32; rows * nb], vec![0.0f32; rows * nb]];
        let mut dq = vec![0.0f32; rows];
        for k in 0..steps {
            let w = t.rho.powi(k as i32) / (steps * b) as f64;
            for r in k * b..(k + 1) * b {
                let ent = -a_dim * o.log_prob[r];
                loss += w * -(t.entropy_coef * ent as f64 + (q[r] / sc) as f64);
                entropy += ent as f64 / rows as f64;
                dq[r] = (-w / sc as f64) as f32;
            }
        }
        for m in 0..2 {
            for r in 0..rows {
                self.support.decode_grad(
                    &probs[m][r * nb..(r + 1) * nb],
                    0.5 * dq[r],
                    &mut dlogits[m][r * nb..(r + 1) * nb],
                );
            }
        }
        let mut da_grad = vec![0.0f32; rows * da];
        for m in 0..2 {
            let dxi = self.qs[which[m]]
                .backward(&x, &qacts[m], &dlogits[m], None, true)
                .expect("input gradient");
            for r in 0..rows {
                for j in 0..da {
                    da_grad[r * da + j] += dxi[r * (l + da) + l + j];
                }
            }
        }
        let (lo, hi) = (t.log_std_min as f32, t.log_std_max as f32);
        let half_dif = 0.5 * (hi - lo);
        let mut dout = vec![0.0f32; rows * 2 * da];
        for k in 0..steps {
            let w = (t.rho.powi(k as i32) / (steps * b) as f64) as f32;
            let dent = -(t.entropy_coef as f32) * w * a_dim;
            for r in k * b..(k + 1) * b {
                for j in 0..da {
                    let i = r * da + j;
                    let a = o.action[i];
                    let du = da_grad[i] * (1.0 - a * a);
                    let dls = du * o.eps[i] * o.std[i] + dent;
                    dout[r * 2 * da + j] = du;
                    dout[r * 2 * da + da + j] = dls * half_dif * (1.0 - o.th[i] * o.th[i]);
                }
            }
        }
        if !loss.is_finite() {
            return Err(AgentError::NonFinite(format!(
                "loss: update {} had a non-finite policy loss",
                self.gradient_steps + 1
            )));
        }
        let mut g = vec![0.0f32; self.pi.params.len()];
        self.pi.backward(zp, &acts, &dout, Some(&mut g), false);
        let mut gs = vec![g];
        let norm = clip_all(&mut gs, t.grad_clip_norm);
        self.opt_pi.step(&mut self.pi.params, &gs[0], t.lr, None);
        Ok((loss, norm, entropy))
    }

    /// One decision in the training env, and its updates (the authors' online trainer: seed-step random actions
    /// while `decisions <= seed_steps`, `seed_steps` updates at once at that step, one per step after).
    fn step_once(
        &mut self,
        finished: &mut Vec<f64>,
        infos: &mut Vec<UpdateInfo>,
        plan_s: &mut f64,
        upd_s: &mut f64,
    ) -> Result<(), AgentError> {
        let (ds, da) = (self.obs_dim, self.act_dim);
        if self.obs.is_empty() {
            let (obs, _) = self.envs.reset()?;
            self.episode = Episode {
                obs: obs.iter().map(|&v| v as f32).collect(),
                ..Default::default()
            };
            self.obs = obs;
            self.prev_mean = None;
            self.ep_return = 0.0;
        }
        let tp = Instant::now();
        let action: Vec<f32> = if self.decisions > self.seed_steps {
            let mut pm = self.prev_mean.take();
            let mut rng = std::mem::replace(&mut self.rng.plan, RandomState::new(0));
            let obs = self.obs.clone();
            let a = self.act(&obs, &mut pm, &mut rng, false);
            self.rng.plan = rng;
            self.prev_mean = pm;
            a
        } else {
            (0..da)
                .map(|_| self.rng.explore.uniform(-1.0, 1.0) as f32)
                .collect()
        };
        *plan_s += tp.elapsed().as_secs_f64();
        let step = self.envs.step(&self.env_action(&action))?;
        let done = step.terminated[0] || step.truncated[0];
        let last: Vec<f64> = match &step.final_obs[0] {
            Some(fo) if done => fo.clone(),
            _ => step.obs[..ds].to_vec(),
        };
        self.episode.obs.extend(last.iter().map(|&v| v as f32));
        self.episode.actions.extend_from_slice(&action);
        self.episode.rewards.push(step.reward[0] as f32);
        self.ep_return += step.reward[0];
        if self.decisions >= self.seed_steps && self.buffer.can_sample(self.cfg.tdmpc2.horizon) {
            let n = if self.decisions == self.seed_steps {
                self.seed_steps
            } else {
                1
            };
            let tu = Instant::now();
            for _ in 0..n {
                infos.push(self.update()?);
            }
            *upd_s += tu.elapsed().as_secs_f64();
        }
        if done {
            finished.push(self.ep_return);
            self.buffer.add(std::mem::take(&mut self.episode));
            self.episode.obs = step.obs.iter().map(|&v| v as f32).collect();
            self.prev_mean = None;
            self.ep_return = 0.0;
        }
        self.obs = step.obs;
        self.decisions += 1;
        self.steps += self.cfg.env.action_repeat.max(1);
        Ok(())
    }

    /// One logged iteration of `tdmpc2.log_every` decisions.
    pub fn iterate(&mut self) -> Result<TdStats, AgentError> {
        let start = Instant::now();
        let (mut finished, mut infos) = (Vec::new(), Vec::new());
        let (mut plan_s, mut upd_s) = (0.0, 0.0);
        let steps0 = self.steps;
        let end = (self.decisions + self.cfg.tdmpc2.log_every).min(self.cfg.decisions());
        while self.decisions < end {
            self.step_once(&mut finished, &mut infos, &mut plan_s, &mut upd_s)?;
        }
        self.iterations += 1;
        let mean = |f: fn(&UpdateInfo) -> f64| {
            if infos.is_empty() {
                0.0
            } else {
                infos.iter().map(f).sum::<f64>() / infos.len() as f64
            }
        };
        let k = finished.len();
        Ok(TdStats {
            update: self.iterations,
            step: self.steps,
            gradient_steps: self.gradient_steps,
            episodic_return: (k > 0).then(|| finished.iter().sum::<f64>() / k as f64),
            episodes: k,
            sps: (self.steps - steps0) as f64 / start.elapsed().as_secs_f64(),
            consistency_loss: mean(|i| i.consistency_loss),
            reward_loss: mean(|i| i.reward_loss),
            value_loss: mean(|i| i.value_loss),
            total_loss: mean(|i| i.total_loss),
            grad_norm: mean(|i| i.grad_norm),
            pi_loss: mean(|i| i.pi_loss),
            pi_grad_norm: mean(|i| i.pi_grad_norm),
            pi_entropy: mean(|i| i.pi_entropy),
            pi_scale: self.scale.value as f64,
            plan_seconds: plan_s,
            update_seconds: upd_s,
        })
    }

    /// Evaluation as the authors': one episode per eval env, acting with `eval_mode` (the planner's mean elite
    /// without the final noise, or the policy prior's mean).
    pub fn evaluate(&mut self) -> Result<EvalResult, AgentError> {
        let k = self.eval_envs.len();
        let da = self.act_dim;
        let ds = self.obs_dim;
        let mut ev = EvalEpisodes::start(&mut self.eval_envs)?;
        let mut means: Vec<Option<Vec<f32>>> = vec![None; k];
        let mut rng = std::mem::replace(&mut self.rng.eval, RandomState::new(0));
        while ev.running() {
            let mut actions = vec![0.0f32; k * da];
            for e in 0..k {
                if ev.open(e) {
                    let a = self.act(
                        &ev.obs()[e * ds..(e + 1) * ds],
                        &mut means[e],
                        &mut rng,
                        true,
                    );
                    actions[e * da..(e + 1) * da].copy_from_slice(&a);
                }
            }
            let act = self.env_action(&actions);
            ev.step(&mut self.eval_envs, &act)?;
        }
        self.rng.eval = rng;
        Ok(ev.finish(self.steps))
    }

    /// The networks by name (`encoder`, `dynamics`, `reward`, `pi`, `q{i}`, `q{i}_target`; their tensors are
    /// `<net>.<tensor>`).
    fn nets(&self) -> Vec<(String, &dyn FlatNet)> {
        let mut v: Vec<(String, &dyn FlatNet)> = vec![
            ("encoder".to_string(), &self.enc),
            ("dynamics".into(), &self.dynamics),
            ("reward".into(), &self.reward),
            ("pi".into(), &self.pi),
        ];
        for (i, q) in self.qs.iter().enumerate() {
            v.push((format!("q{i}"), q));
        }
        for (i, q) in self.q_target.iter().enumerate() {
            v.push((format!("q{i}_target"), q));
        }
        v
    }

    /// [`TdMpc2::nets`], mutable, in the same order.
    fn nets_mut(&mut self) -> Vec<(String, &mut dyn FlatNet)> {
        let names: Vec<String> = self.nets().into_iter().map(|(n, _)| n).collect();
        let mut v: Vec<&mut dyn FlatNet> = vec![
            &mut self.enc,
            &mut self.dynamics,
            &mut self.reward,
            &mut self.pi,
        ];
        for q in self.qs.iter_mut().chain(self.q_target.iter_mut()) {
            v.push(q);
        }
        names.into_iter().zip(v).collect()
    }

    fn net_tensors(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        crate::flat::named_tensors(&self.nets())
    }

    /// Weights (`model.safetensors`) and configuration into `dir`.
    pub fn save_weights(&self, dir: &Path) -> Result<(), AgentError> {
        std::fs::create_dir_all(dir).map_err(|e| AgentError::file(dir, e))?;
        crate::flat::save(&dir.join("model.safetensors"), &self.nets())?;
        let c = dir.join("config.toml");
        bsp_core::write_atomic(&c, self.cfg.to_toml().as_bytes())
            .map_err(|e| AgentError::file(&c, e))
    }

    fn load_weights(&mut self, dir: &Path) -> Result<(), AgentError> {
        crate::flat::load(&dir.join("model.safetensors"), self.nets_mut())?;
        Ok(())
    }

    fn opts(&self) -> Vec<(String, &BlockAdam)> {
        let mut v: Vec<(String, &BlockAdam)> = ["encoder", "dynamics", "reward"]
            .iter()
            .map(|s| s.to_string())
            .chain((0..self.dims.num_q).map(|i| format!("q{i}")))
            .zip(self.opt.iter())
            .collect();
        v.push(("pi".into(), &self.opt_pi));
        v
    }

    /// The full state into `dir`: weights, configuration, Adam moments (`optim.safetensors`), the replay's episodes
    /// (`replay.safetensors`) and [`TdState`] (`tdmpc2_state.json`).
    pub fn save_state(&self, dir: &Path) -> Result<(), AgentError> {
        self.save_weights(dir)?;
        let mut moments: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
        for (name, o) in self.opts() {
            moments.push((format!("{name}.m"), vec![o.m.len()], &o.m));
            moments.push((format!("{name}.v"), vec![o.v.len()], &o.v));
        }
        bsp_nn::checkpoint::save_f32(&dir.join("optim.safetensors"), &moments)
            .map_err(bsp_nn::NnError::from)?;
        let mut rep: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
        for (i, e) in self.buffer.episodes.iter().enumerate() {
            let n = e.len();
            rep.push((format!("ep{i}.obs"), vec![n + 1, self.obs_dim], &e.obs));
            rep.push((format!("ep{i}.actions"), vec![n, self.act_dim], &e.actions));
            rep.push((format!("ep{i}.rewards"), vec![n], &e.rewards));
        }
        bsp_nn::checkpoint::save_f32(&dir.join("replay.safetensors"), &rep)
            .map_err(bsp_nn::NnError::from)?;
        let state = TdState {
            steps: self.steps,
            decisions: self.decisions,
            iterations: self.iterations,
            gradient_steps: self.gradient_steps,
            scale: self.scale.clone(),
            adam_steps: self.opts().iter().map(|(_, o)| o.steps).collect(),
            obs: self.obs.clone(),
            episode: self.episode.clone(),
            ep_return: self.ep_return,
            prev_mean: self.prev_mean.clone(),
            streams: self.rng.to_vec(),
            envs: self.envs.snapshot()?,
            eval_envs: self.eval_envs.snapshot()?,
        };
        let p = dir.join(STATE);
        bsp_core::write_atomic(&p, &serde_json::to_vec(&state).expect("serialises"))
            .map_err(|e| AgentError::file(&p, e))
    }

    /// Puts back what [`TdMpc2::save_state`] wrote (this agent built from the run's configuration).
    pub fn load_state(&mut self, dir: &Path) -> Result<(), AgentError> {
        self.load_weights(dir)?;
        let p = dir.join(STATE);
        let text = std::fs::read_to_string(&p)
            .map_err(|e| AgentError::file(&p, format!("cannot read: {e}")))?;
        let st: TdState = serde_json::from_str(&text).map_err(|e| {
            AgentError::file(
                &p,
                format!("corrupt checkpoint file ({e}); resume from the other kept checkpoint"),
            )
        })?;
        let expect: Vec<(String, Vec<usize>)> = self
            .opts()
            .iter()
            .flat_map(|(n, o)| {
                [
                    (format!("{n}.m"), vec![o.m.len()]),
                    (format!("{n}.v"), vec![o.v.len()]),
                ]
            })
            .collect();
        let m = bsp_nn::checkpoint::load_f32(&dir.join("optim.safetensors"), &expect, true)
            .map_err(bsp_nn::NnError::from)?;
        if st.adam_steps.len() != expect.len() / 2 {
            return Err(AgentError::file(
                &p,
                "the optimiser count does not match the model size",
            ));
        }
        let mut it = m.into_iter();
        let mut opts: Vec<&mut BlockAdam> = self.opt.iter_mut().collect();
        opts.push(&mut self.opt_pi);
        for (o, steps) in opts.into_iter().zip(&st.adam_steps) {
            o.m = it.next().expect("m");
            o.v = it.next().expect("v");
            o.steps = *steps;
        }
        let bytes = std::fs::read(dir.join("replay.safetensors")).map_err(|e| {
            AgentError::file(&dir.join("replay.safetensors"), format!("cannot read: {e}"))
        })?;
        let st_rep = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
            AgentError::file(
                &dir.join("replay.safetensors"),
                format!("corrupt replay ({e})"),
            )
        })?;
        let count = st_rep.names().len() / 3;
        let mut expect = Vec::new();
        for i in 0..count {
            let n = st_rep
                .tensor(&format!("ep{i}.rewards"))
                .map_err(|e| {
                    AgentError::file(
                        &dir.join("replay.safetensors"),
                        format!("corrupt replay ({e})"),
                    )
                })?
                .shape()[0];
            expect.push((format!("ep{i}.obs"), vec![n + 1, self.obs_dim]));
            expect.push((format!("ep{i}.actions"), vec![n, self.act_dim]));
            expect.push((format!("ep{i}.rewards"), vec![n]));
        }
        let r = bsp_nn::checkpoint::load_f32(&dir.join("replay.safetensors"), &expect, true)
            .map_err(bsp_nn::NnError::from)?;
        let mut it = r.into_iter();
        let mut buffer =
            EpisodeBuffer::new(self.cfg.tdmpc2.buffer_size, self.obs_dim, self.act_dim);
        for _ in 0..count {
            buffer.add(Episode {
                obs: it.next().expect("obs"),
                actions: it.next().expect("actions"),
                rewards: it.next().expect("rewards"),
            });
        }
        self.buffer = buffer;
        self.rng = Streams::from_vec(st.streams)
            .ok_or_else(|| AgentError::file(&p, "the random streams do not match this version"))?;
        (
            self.steps,
            self.decisions,
            self.iterations,
            self.gradient_steps,
        ) = (st.steps, st.decisions, st.iterations, st.gradient_steps);
        self.scale = st.scale;
        self.obs = st.obs;
        self.episode = st.episode;
        self.ep_return = st.ep_return;
        self.prev_mean = st.prev_mean;
        self.envs.restore(&st.envs.0, st.envs.1)?;
        self.eval_envs.restore(&st.eval_envs.0, st.eval_envs.1)?;
        Ok(())
    }

    /// Every parameter finite, naming the tensor that is not.
    pub fn check_finite(&self) -> Result<(), AgentError> {
        for (name, shape, v) in self.net_tensors() {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(AgentError::NonFinite(format!(
                    "parameter: tensor `{name}` {shape:?} element {i} is non-finite after update {}",
                    self.gradient_steps
                )));
            }
        }
        Ok(())
    }

    /// Multiply-adds of one plan and of one update at this configuration (for `bsp bench tdmpc2`).
    pub fn macs(&self) -> (f64, f64) {
        let t = &self.cfg.tdmpc2;
        let (h, n, p, b) = (
            t.horizon as f64,
            t.num_samples as f64,
            t.num_pi_trajs as f64,
            t.batch_size as f64,
        );
        let (dy, r, pi, q, e) = (
            self.dynamics.macs() as f64,
            self.reward.macs() as f64,
            self.pi.macs() as f64,
            self.qs[0].macs() as f64,
            self.enc.macs() as f64,
        );
        let plan = if t.plan {
            e + p * (h * pi + (h - 1.0) * dy)
                + t.iterations as f64 * n * (h * (dy + r) + pi + 2.0 * q)
        } else {
            e + pi
        };
        let nq = self.dims.num_q as f64;
        // Forward: targets (encoder, policy, two target Qs on H x B), rollout, heads; backward ~2x forward for the
        // trained parts; the policy step's forward and the two Qs' input-gradient backward.
        let fwd_targets = h * b * (e + pi + 2.0 * q);
        let fwd_model = b * e + h * b * (dy + r + nq * q);
        let pi_step = (h + 1.0) * b * (pi + 2.0 * q);
        let update = fwd_targets + 3.0 * fwd_model + 3.0 * pi_step;
        (plan, update)
    }
}

const STATE: &str = "tdmpc2_state.json";

/// Polyak averaging `target <- target + tau (online - target)` (the authors' `lerp_`).
pub fn polyak(target: &mut [f32], online: &[f32], tau: f32) {
    target
        .iter_mut()
        .zip(online)
        .for_each(|(a, &b)| *a += tau * (b - *a));
}

/// The target reduction over an ensemble's values: the minimum (targets) or mean (planning, policy) of members
/// `which`.
pub fn reduce_pair(values: &[f32], which: [usize; 2], min: bool) -> f32 {
    let (a, b) = (values[which[0]], values[which[1]]);
    if min { a.min(b) } else { 0.5 * (a + b) }
}

/// Scales every gradient by `min(1, max_norm / (norm + 1e-6))` (PyTorch's `clip_grad_norm_` over all of them);
/// returns the norm before clipping.
fn clip_all(grads: &mut [Vec<f32>], max_norm: f64) -> f64 {
    let sq: f64 = grads
        .iter()
        .flat_map(|g| g.iter())
        .map(|&v| (v as f64) * (v as f64))
        .sum();
    let norm = sq.sqrt();
    let c = max_norm / (norm + 1e-6);
    if c < 1.0 {
        let c = c as f32;
        grads
            .iter_mut()
            .for_each(|g| g.iter_mut().for_each(|v| *v *= c));
    }
    norm
}
