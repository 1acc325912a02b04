//! Stage 1 (spec 3.2, 3.2.3, 4.1-4.3, 5.1): reward-free curiosity pretraining of the DPT on one body.
//!
//! Rounds of: (a) collect `collect.n_envs x collect.n_steps` steps with the exploration agent on the body's tasks
//! (cycled uniformly per episode, dead-end truncation on, Welford-normalised observations); (b) store the episodes
//! whole in the trajectory buffer; (c) train the DPT by masked reconstruction on variable-length windows; (d)
//! compute the intrinsic reward `||DPT(tau_{t-h+1:t})_{s_{t+1}} - s_{t+1}||^2` with the current DPT; (e) update the
//! agent on those rewards. The task reward the envs return is dropped where it is received: it is never stored,
//! never given to the agent or to the DPT, and never read by the dead-end rule (validated).
//!
//! Every round builds fresh envs from the seed stream `("pretrain-envs", round)` and restarts the agent's noise
//! streams from the round index; episodes still running when a round's collection ends are cut there (stored with
//! no end reason, bootstrapped by PPO). So the state at a round boundary is fully in the checkpoint (weights,
//! optimiser moments, normalisers, buffer, counters) and a resumed run is bit-identical to an uninterrupted one.
use crate::error::PipelineError;
use bsp_agents::config::{
    ActorConfig, ActorKind, DptArch, EvalConfig, MlpConfig, PpoConfig, RunConfig, parse_with_sets,
};
use bsp_agents::ddpg::{Ddpg, DdpgConfig, DdpgStats, TransitionBatch};
use bsp_agents::nets::{Activation, Mlp};
use bsp_agents::policy::saturation_fraction;
use bsp_agents::ppo::Ppo;
use bsp_agents::rollout::{Segment, collect_segments, random_actions};
use bsp_core::write_atomic;
use bsp_core::{ObsNormalizer, Welford};
use bsp_core::{RandomState, derive_seed};
use bsp_data::record::{DatasetMeta, EpisodeMeta};
use bsp_data::{Dataset, TrajectoryBuffer, Window, WindowLengths};
use bsp_env::wrappers::EnvConfig;
use bsp_env::{Body, EndReason, EnvSpec, VecEnv};
use bsp_nn::intrinsic::{rewards_for_windows, window_for};
use bsp_nn::optim::{HostAdam, load_moments, save_moments};
use bsp_nn::train::{UpdateSpec, dpt_update};
use bsp_nn::{
    Dpt, DptConfig, MaskConfig, WindowBatch, masked_reconstruction_loss, next_state_prediction,
    sample_token_mask,
};
use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    /// PPO (on-policy; the method's choice).
    Ppo,
    /// DDPG (off-policy; spec 5.1's comparison).
    Ddpg,
    /// Uniform random actions, no agent: the control that curiosity must beat.
    Random,
}

impl Algo {
    pub fn name(self) -> &'static str {
        match self {
            Algo::Ppo => "ppo",
            Algo::Ddpg => "ddpg",
            Algo::Random => "random",
        }
    }
}

/// How each round collects (the same for every exploration agent, so their budgets match).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollectConfig {
    pub n_envs: usize,
    /// Steps per env per round (1000 = one full episode of the suite when nothing truncates early).
    pub n_steps: usize,
    /// Worker threads stepping the envs.
    pub threads: usize,
}

impl Default for CollectConfig {
    fn default() -> Self {
        Self {
            n_envs: 8,
            n_steps: 1000,
            threads: 1,
        }
    }
}

/// The DPT's training in each round (spec 3.2.1-3.2.2).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DptTrainConfig {
    pub updates_per_round: usize,
    /// Windows per update.
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub adam_eps: f64,
    /// Weight of the next-state query's squared error beside the masked reconstruction loss.
    pub next_state_weight: f64,
    /// Global gradient-norm clip (None: none, as `bsp dpt train`).
    pub max_grad_norm: Option<f64>,
    pub windows: WindowLengths,
    pub mask: MaskConfig,
}

impl Default for DptTrainConfig {
    fn default() -> Self {
        Self {
            updates_per_round: 25,
            batch: 64,
            lr: 1e-3,
            weight_decay: 1e-4,
            adam_eps: 1e-8,
            next_state_weight: 10.0,
            max_grad_norm: None,
            windows: WindowLengths::default(),
            mask: MaskConfig::default(),
        }
    }
}

/// The intrinsic reward (spec 3.2.3).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IntrinsicConfig {
    /// h: steps of history in each reward's window (bounded by the episode start).
    pub horizon: usize,
    /// Windows per DPT evaluation.
    pub batch: usize,
    /// Divide by the running std of all intrinsic rewards so far (off: the spec's reward as it is).
    pub normalize: bool,
}

impl Default for IntrinsicConfig {
    fn default() -> Self {
        Self {
            horizon: 16,
            batch: 256,
            normalize: false,
        }
    }
}

/// The fixed yardsticks every run is measured with: held-out random-policy trajectories of the body (the same for
/// every run of a body whatever its seed) and the state-coverage estimate.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProbeConfig {
    /// Seed of the held-out random-policy episodes and their windows (not the run's seed, on purpose).
    pub seed: u64,
    pub episodes: usize,
    pub windows: usize,
    /// States per round (sampled from the round's) in the k-nearest-neighbour entropy estimate.
    pub coverage_states: usize,
    pub knn: usize,
}

impl Default for ProbeConfig {
    fn default() -> Self {
        Self {
            seed: 777,
            episodes: 4,
            windows: 512,
            coverage_states: 1000,
            knn: 5,
        }
    }
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainConfig {
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "defaults::algo")]
    pub algo: Algo,
    pub rounds: usize,
    /// Trajectory-buffer capacity in transitions (oldest episodes evicted first).
    #[serde(default = "defaults::capacity")]
    pub buffer_capacity: usize,
    /// Rounds between checkpoints (the last round always writes one).
    #[serde(default = "defaults::one")]
    pub checkpoint_every: usize,
    #[serde(default = "defaults::env")]
    pub env: EnvConfig,
    #[serde(default)]
    pub collect: CollectConfig,
    /// PPO as the explorer; its n_envs, n_steps and threads are `collect`'s.
    #[serde(default = "defaults::ppo")]
    pub ppo: PpoConfig,
    #[serde(default)]
    pub ddpg: DdpgConfig,
    /// The explorer's actor (PPO's Gaussian mean or DDPG's deterministic policy) and critic.
    #[serde(default = "defaults::net")]
    pub actor: MlpConfig,
    #[serde(default = "defaults::net")]
    pub critic: MlpConfig,
    #[serde(default)]
    pub dpt: DptArch,
    #[serde(default)]
    pub dpt_train: DptTrainConfig,
    #[serde(default)]
    pub intrinsic: IntrinsicConfig,
    #[serde(default)]
    pub probe: ProbeConfig,
}

mod defaults {
    use super::*;
    pub fn algo() -> Algo {
        Algo::Ppo
    }
    pub fn capacity() -> usize {
        300_000
    }
    pub fn one() -> usize {
        1
    }
    pub fn env() -> EnvConfig {
        EnvConfig {
            task: "walker".into(),
            action_repeat: 1,
            dead_end: bsp_env::wrappers::DeadEndConfig {
                enabled: true,
                cumulative_reward: None,
                ..Default::default()
            },
        }
    }
    pub fn ppo() -> PpoConfig {
        let c = CollectConfig::default();
        PpoConfig {
            n_envs: c.n_envs,
            n_steps: c.n_steps,
            threads: c.threads,
            reward_norm: false,
            ent_coef: 0.005,
            smooth_coef: 0.1,
            target_kl: Some(0.02),
            ..PpoConfig::default()
        }
    }
    pub fn net() -> MlpConfig {
        MlpConfig {
            hidden: vec![256, 256],
            activation: Activation::Relu,
        }
    }
}

impl PretrainConfig {
    /// Parses TOML with `--set` overrides and validates. `ppo.n_envs`, `ppo.n_steps` and `ppo.threads` are taken
    /// from `collect`; setting them to anything else is refused.
    pub fn parse(text: &str, sets: &[String]) -> Result<Self, PipelineError> {
        let raw: toml::Table = parse_with_sets(text, sets)?;
        let given = |k: &str| {
            raw.get("ppo")
                .and_then(|p| p.get(k))
                .and_then(|v| v.as_integer())
        };
        let mut cfg: PretrainConfig = toml::Value::Table(raw.clone())
            .try_into()
            .map_err(|e| PipelineError::Config(format!("config: {e}")))?;
        let c = cfg.collect.clone();
        for (k, want) in [
            ("n_envs", c.n_envs),
            ("n_steps", c.n_steps),
            ("threads", c.threads),
        ] {
            if let Some(v) = given(k)
                && v as usize != want
            {
                return Err(PipelineError::Config(format!(
                    "ppo.{k} = {v} differs from collect.{k} = {want}: pretraining collects the same way for every \
                     explorer, set collect.{k} instead"
                )));
            }
        }
        (cfg.ppo.n_envs, cfg.ppo.n_steps, cfg.ppo.threads) = (c.n_envs, c.n_steps, c.threads);
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    pub fn body(&self) -> Result<Body, PipelineError> {
        self.env.task.parse::<Body>().map_err(|_| {
            PipelineError::Config(format!(
                "env.task must be a body (walker, humanoid) whose tasks pretraining cycles, got {:?}",
                self.env.task
            ))
        })
    }

    /// Environment control steps per round.
    pub fn steps_per_round(&self) -> usize {
        self.collect.n_envs * self.collect.n_steps * self.env.action_repeat
    }

    pub fn validate(&self) -> Result<(), PipelineError> {
        self.body()?;
        self.env.validate()?;
        if self.env.dead_end.enabled && self.env.dead_end.cumulative_reward.is_some() {
            return Err(PipelineError::Config("env.dead_end.cumulative_reward reads the task reward, which pretraining must never see: \
                        remove it (the rule then looks at observation changes only)"
                .into()));
        }
        if self.ppo.reward_norm {
            return Err(PipelineError::Config("ppo.reward_norm scales the task reward; pretraining replaces it: use intrinsic.normalize \
                        to normalise the intrinsic reward"
                .into()));
        }
        let counts = [
            ("rounds", self.rounds),
            ("buffer_capacity", self.buffer_capacity),
            ("checkpoint_every", self.checkpoint_every),
            ("collect.n_envs", self.collect.n_envs),
            ("collect.n_steps", self.collect.n_steps),
            ("collect.threads", self.collect.threads),
            (
                "dpt_train.updates_per_round",
                self.dpt_train.updates_per_round,
            ),
            ("dpt_train.batch", self.dpt_train.batch),
            ("intrinsic.horizon", self.intrinsic.horizon),
            ("intrinsic.batch", self.intrinsic.batch),
            ("probe.episodes", self.probe.episodes),
            ("probe.windows", self.probe.windows),
            ("probe.knn", self.probe.knn),
        ];
        if let Some((k, _)) = counts.iter().find(|(_, v)| *v == 0) {
            return Err(PipelineError::Config(format!("{k} must be at least 1")));
        }
        if self.probe.coverage_states <= self.probe.knn {
            return Err(PipelineError::Config(
                "probe.coverage_states must exceed probe.knn".into(),
            ));
        }
        if self.collect.n_steps > self.buffer_capacity {
            return Err(PipelineError::Config(
                "buffer_capacity must hold at least one round's episode (collect.n_steps)".into(),
            ));
        }
        let t = &self.dpt_train;
        for (k, v) in [("dpt_train.lr", t.lr), ("dpt_train.adam_eps", t.adam_eps)] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(PipelineError::Config(format!(
                    "{k} must be a positive number, got {v}"
                )));
            }
        }
        if !(t.weight_decay >= 0.0 && t.next_state_weight >= 0.0) {
            return Err(PipelineError::Config(
                "dpt_train.weight_decay and dpt_train.next_state_weight must be >= 0".into(),
            ));
        }
        t.windows
            .validate()
            .map_err(|e| PipelineError::Config(format!("dpt_train.windows: {e}")))?;
        t.mask
            .validate()
            .map_err(|e| PipelineError::Config(format!("dpt_train.{e}")))?;
        self.ddpg.validate()?;
        self.dpt
            .config(1, 1)
            .validate()
            .map_err(|e| PipelineError::Config(e.to_string().replace("model.", "dpt.")))?;
        Ok(self.run_config().validate()?)
    }

    /// The PPO run configuration of the explorer.
    pub fn run_config(&self) -> RunConfig {
        RunConfig {
            seed: self.seed,
            total_steps: self.rounds * self.steps_per_round(),
            env: self.env.clone(),
            ppo: PpoConfig {
                n_envs: self.collect.n_envs,
                n_steps: self.collect.n_steps,
                threads: self.collect.threads,
                ..self.ppo.clone()
            },
            actor: ActorConfig {
                kind: ActorKind::Mlp,
                mlp: self.actor.clone(),
                ..ActorConfig::default()
            },
            critic: self.critic.clone(),
            eval: EvalConfig {
                every: 0,
                episodes: 1,
            },
            finetune: Default::default(),
        }
    }
}

/// The configuration `bsp pretrain` runs: `config`'s text (or the body's preset) with the body, the explorer and
/// `sets` applied.
pub fn resolve(
    body: &str,
    algo: Algo,
    config: Option<&Path>,
    sets: &[String],
) -> Result<PretrainConfig, PipelineError> {
    let text = match config {
        Some(p) => std::fs::read_to_string(p).map_err(|e| {
            PipelineError::Config(format!("cannot read the config {}: {e}", p.display()))
        })?,
        None => match preset(body) {
            Some(t) => t.to_string(),
            None => {
                return Err(PipelineError::Config(format!(
                    "no preset for body {body:?} (presets: walker, humanoid); pass --config FILE"
                )));
            }
        },
    };
    let mut all = vec![
        format!("env.task={body:?}"),
        format!("algo={:?}", algo.name()),
    ];
    all.extend(sets.iter().cloned());
    PretrainConfig::parse(&text, &all)
}

/// The preset of a body (`configs/pretrain/<body>.toml`).
pub fn preset(body: &str) -> Option<&'static str> {
    match body {
        "walker" => Some(include_str!("../../../configs/pretrain/walker.toml")),
        "humanoid" => Some(include_str!("../../../configs/pretrain/humanoid.toml")),
        _ => None,
    }
}

/// What one round logged.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct RoundMetrics {
    pub round: usize,
    /// Environment control steps so far.
    pub step: usize,
    pub dpt_updates: usize,
    /// Masked-reconstruction loss (the MLM part) and total DPT loss, means over this round's updates.
    pub mlm_loss_train: f64,
    pub dpt_loss_train: f64,
    /// Masked-reconstruction loss on the held-out random-policy windows (fixed masks).
    pub mlm_loss_heldout: f64,
    /// Next-state squared error on the held-out random-policy windows, in units of the held-out set's own
    /// per-dimension std (the same yardstick for every run of the body), and of predicting "no change".
    pub next_state_error_heldout: f64,
    pub copy_last_error_heldout: f64,
    /// The round's intrinsic rewards (after the DPT's training, before any normalisation).
    pub intrinsic_mean: f64,
    pub intrinsic_std: f64,
    pub intrinsic_max: f64,
    /// Episodes (or parts of one) collected this round per task.
    pub task_mix: BTreeMap<String, usize>,
    /// How the round's episodes ended: time_limit, dead_end, terminated, round_end (cut by the round's end).
    pub truncations: BTreeMap<String, usize>,
    /// Share of applied action components with |a| >= 0.99.
    pub action_saturation: f64,
    /// Kozachenko-Leonenko k-NN entropy estimate (nats) of the round's visited states, standardised by the
    /// held-out random-policy statistics.
    pub coverage_knn_entropy: f64,
    pub buffer_transitions: usize,
    pub buffer_episodes: usize,
    pub buffer_evicted: usize,
    /// The explorer's own diagnostics (PPO: CleanRL names; DDPG: critic/actor losses).
    pub agent: serde_json::Value,
    pub seconds: Seconds,
}

/// Wall time of a round's phases (excluded when runs are compared for identity).
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Seconds {
    pub collect: f64,
    pub dpt_train: f64,
    pub intrinsic: f64,
    pub agent: f64,
    pub total: f64,
}

/// Held-out random-policy trajectories with fixed windows and masks.
struct Probe {
    buffer: TrajectoryBuffer,
    chunks: Vec<(Vec<Window>, Vec<bool>)>,
    mean: Vec<f64>,
    std: Vec<f64>,
}

impl Probe {
    fn new(cfg: &PretrainConfig, spec: &EnvSpec) -> Result<Self, PipelineError> {
        let p = &cfg.probe;
        let mut envs = VecEnv::from_config(&cfg.env, p.episodes, p.seed, 1)?;
        let mut rng = RandomState::new(derive_seed(p.seed, "probe-actions", 0));
        let mut identity = ObsNormalizer::new(spec.obs_dim, None, 1e-8)?;
        let segments =
            collect_segments(&mut envs, bsp_env::TIME_LIMIT_STEPS, &mut identity, |obs| {
                random_actions(spec, obs.len() / spec.obs_dim, &mut rng)
            })?;
        let total: usize = segments.iter().map(|s| s.episode.steps()).sum();
        let mut buffer = TrajectoryBuffer::new(total);
        let mut stats = Welford::new(spec.obs_dim);
        for s in segments {
            for t in 0..=s.episode.steps() {
                let o: Vec<f64> = s.episode.obs_at(t).iter().map(|&x| x as f64).collect();
                stats.update(&o);
            }
            buffer.push(s.episode)?;
        }
        let mut wrng = RandomState::new(derive_seed(p.seed, "probe-windows", 0));
        let windows = buffer.sample(p.windows, cfg.dpt_train.windows, &mut wrng);
        let chunks = windows
            .chunks(256)
            .map(|c| {
                let l = c.iter().map(|w| w.len).max().unwrap_or(1);
                let valid: Vec<usize> = c.iter().map(|w| w.len).collect();
                let mask =
                    sample_token_mask(&valid, l, cfg.dpt_train.mask.ratio, || wrng.random_sample());
                (c.to_vec(), mask)
            })
            .collect();
        let std = stats
            .variance()
            .iter()
            .map(|v| v.sqrt().max(1e-6))
            .collect();
        Ok(Self {
            buffer,
            chunks,
            mean: stats.mean.clone(),
            std,
        })
    }

    /// (MLM loss, next-state error, copy-last error) of `model` on the held-out windows.
    fn evaluate(
        &self,
        model: &Dpt,
        normalizer: &ObsNormalizer,
        mask: &MaskConfig,
    ) -> (f64, f64, f64) {
        let dev = Device::flex();
        let (mut mlm, mut err, mut copy, mut n) = (0.0, 0.0, 0.0, 0usize);
        let (mu, var): (Vec<f64>, Vec<f64>) =
            (normalizer.stats.mean.clone(), normalizer.stats.variance());
        for (windows, m) in &self.chunks {
            let b = WindowBatch::gather(&self.buffer, windows, Some(normalizer));
            let input = b.input(Some(m.clone()), false, &dev);
            mlm += bsp_agents::policy::host(masked_reconstruction_loss(model, &input, mask))[0]
                as f64
                * b.batch as f64;
            let pred =
                bsp_agents::policy::host(next_state_prediction(model, &b.input(None, true, &dev)));
            let raw = WindowBatch::gather(&self.buffer, windows, None);
            let ds = b.obs_dim;
            for i in 0..b.batch {
                let (l, next) = (raw.len, &raw.next_states[i * ds..(i + 1) * ds]);
                let last = &raw.states[(i * l + l - 1) * ds..(i * l + l) * ds];
                for j in 0..ds {
                    // The prediction back in raw units, then in the probe's std units.
                    let p = pred[i * ds + j] as f64 * (var[j] + normalizer.epsilon).sqrt() + mu[j];
                    err += ((p - next[j] as f64) / self.std[j]).powi(2);
                    copy += ((last[j] as f64 - next[j] as f64) / self.std[j]).powi(2);
                }
            }
            n += b.batch;
        }
        let n = n.max(1) as f64;
        (mlm / n, err / n, copy / n)
    }
}

/// Kozachenko-Leonenko entropy estimate (nats) of `points` (`[n, d]` row-major) with the k-th nearest neighbour:
/// `psi(n) - psi(k) + ln V_d + (d / n) sum_i ln eps_i`, eps_i the distance to point i's k-th neighbour (floored at
/// 1e-6 so repeated states do not give minus infinity).
pub fn knn_entropy(points: &[f64], d: usize, k: usize) -> f64 {
    let n = points.len() / d;
    assert!(n > k && k >= 1, "knn_entropy needs more than k points");
    let digamma = |m: usize| -> f64 {
        -0.577_215_664_901_532_9 + (1..m).map(|j| 1.0 / j as f64).sum::<f64>()
    };
    // ln Gamma(d/2 + 1) exactly for integer and half-integer arguments.
    let ln_gamma_half = |twice: usize| -> f64 {
        // Gamma(twice / 2)
        if twice % 2 == 0 {
            (1..twice / 2).map(|j| (j as f64).ln()).sum()
        } else {
            0.5 * std::f64::consts::PI.ln()
                + (0..twice / 2).map(|j| (j as f64 + 0.5).ln()).sum::<f64>()
        }
    };
    let ln_vd = d as f64 / 2.0 * std::f64::consts::PI.ln() - ln_gamma_half(d + 2);
    let mut sum_ln = 0.0;
    let mut dist = vec![0.0f64; n];
    for i in 0..n {
        let pi = &points[i * d..(i + 1) * d];
        for (j, dj) in dist.iter_mut().enumerate() {
            let pj = &points[j * d..(j + 1) * d];
            *dj = pi
                .iter()
                .zip(pj)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>();
        }
        dist[i] = f64::INFINITY;
        let (_, kth, _) = dist.select_nth_unstable_by(k - 1, |a, b| a.total_cmp(b));
        sum_ln += kth.sqrt().max(1e-6).ln();
    }
    digamma(n) - digamma(k) + ln_vd + d as f64 / n as f64 * sum_ln
}

/// The DPT, its optimiser, the buffer and the intrinsic-reward statistics: everything but the explorer.
struct Learner {
    cfg: PretrainConfig,
    dpt: Dpt,
    optim: HostAdam,
    buffer: TrajectoryBuffer,
    intrinsic_stats: Welford,
    probe: Probe,
    updates: usize,
    device: Device,
}

/// What absorbing one round's episodes measured.
#[derive(Default)]
struct Absorbed {
    mlm: f64,
    loss: f64,
    rewards: Vec<Vec<f32>>,
    dpt_seconds: f64,
    intrinsic_seconds: f64,
}

impl Learner {
    /// Steps (b)-(d) of a round: store the episodes (task reward dropped), train the DPT, then the intrinsic reward
    /// of every new transition under the trained DPT (raw, per segment).
    fn absorb(
        &mut self,
        segments: &[Segment],
        normalizer: &ObsNormalizer,
        round: usize,
    ) -> Result<Absorbed, PipelineError> {
        let mut out = Absorbed::default();
        for s in segments {
            let mut e = s.episode.clone();
            e.rewards.iter_mut().for_each(|r| *r = 0.0);
            self.buffer.push(e)?;
        }
        let t0 = Instant::now();
        let tc = self.cfg.dpt_train.clone();
        let mut rng = RandomState::new(derive_seed(self.cfg.seed, "dpt-train", round as u64));
        let spec = UpdateSpec {
            batch: tc.batch,
            windows: tc.windows,
            mask: &tc.mask,
            next_state_weight: tc.next_state_weight,
        };
        for _ in 0..tc.updates_per_round {
            let update = dpt_update(
                &self.dpt,
                &self.buffer,
                normalizer,
                &mut rng,
                &spec,
                &self.device,
            )
            .map_err(|value| {
                PipelineError::NonFinite(format!(
                    "DPT loss became {value} at update {} (round {}): lower dpt_train.lr or set \
                     dpt_train.max_grad_norm",
                    self.updates + 1,
                    round + 1
                ))
            })?;
            let (dpt, _) = self
                .optim
                .step(tc.lr, self.dpt.clone(), update.grads, tc.max_grad_norm);
            self.dpt = dpt;
            self.updates += 1;
            out.loss += update.loss / tc.updates_per_round as f64;
            out.mlm += update.recon / tc.updates_per_round as f64;
        }
        out.dpt_seconds = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let k = segments.len();
        let first = self.buffer.episodes().len() - k;
        let model = self.dpt.valid();
        for (i, s) in segments.iter().enumerate() {
            let windows: Vec<Window> = (0..s.episode.steps())
                .map(|t| window_for(first + i, t, self.cfg.intrinsic.horizon))
                .collect();
            let r = rewards_for_windows(
                &model,
                &self.buffer,
                &windows,
                Some(normalizer),
                self.cfg.intrinsic.batch,
                &Device::flex(),
            )?;
            for &x in &r {
                self.intrinsic_stats.update(&[x as f64]);
            }
            out.rewards.push(r);
        }
        out.intrinsic_seconds = t1.elapsed().as_secs_f64();
        Ok(out)
    }

    /// The reward the agent is given for raw intrinsic reward `r`.
    fn scale(&self, r: f32) -> f32 {
        if self.cfg.intrinsic.normalize {
            (r as f64 / (self.intrinsic_stats.variance()[0] + 1e-8).sqrt()) as f32
        } else {
            r
        }
    }

    /// `b` transitions uniform over the buffer, observations normalised, rewards the intrinsic reward under the
    /// current DPT computed now (spec 3.2: "rewards replaced ... at sampling time").
    fn sample_transitions(
        &self,
        b: usize,
        normalizer: &ObsNormalizer,
        rng: &mut RandomState,
    ) -> Result<TransitionBatch, PipelineError> {
        let eps = self.buffer.episodes();
        let total = self.buffer.transitions();
        let mut picks = Vec::with_capacity(b);
        for _ in 0..b {
            let mut u = rng.below(total);
            let mut ei = 0;
            while u >= eps[ei].steps() {
                u -= eps[ei].steps();
                ei += 1;
            }
            picks.push((ei, u));
        }
        let windows: Vec<Window> = picks
            .iter()
            .map(|&(e, t)| window_for(e, t, self.cfg.intrinsic.horizon))
            .collect();
        let raw = rewards_for_windows(
            &self.dpt.valid(),
            &self.buffer,
            &windows,
            Some(normalizer),
            self.cfg.intrinsic.batch,
            &Device::flex(),
        )?;
        let norm = |o: &[f32]| -> Vec<f32> {
            let mut x: Vec<f64> = o.iter().map(|&v| v as f64).collect();
            normalizer.normalize(&mut x);
            x.into_iter().map(|v| v as f32).collect()
        };
        let mut out = TransitionBatch {
            obs: Vec::new(),
            actions: Vec::new(),
            rewards: raw.iter().map(|&r| self.scale(r)).collect(),
            next_obs: Vec::new(),
            terminal: Vec::new(),
            continues: Vec::new(),
        };
        for &(e, t) in &picks {
            let ep = &eps[e];
            out.obs.extend(norm(ep.obs_at(t)));
            out.actions.extend_from_slice(ep.action_at(t));
            out.next_obs.extend(norm(ep.obs_at(t + 1)));
            let last = t + 1 == ep.steps();
            out.terminal
                .push(last && ep.end == Some(EndReason::Terminated));
            out.continues.push(!last);
        }
        Ok(out)
    }
}

enum Explorer {
    Ppo(Box<Ppo>),
    Ddpg {
        agent: Box<Ddpg>,
        normalizer: ObsNormalizer,
    },
    Random {
        normalizer: ObsNormalizer,
    },
}

impl Explorer {
    fn normalizer(&self) -> &ObsNormalizer {
        match self {
            Explorer::Ppo(p) => &p.normalizer,
            Explorer::Ddpg { normalizer, .. } | Explorer::Random { normalizer } => normalizer,
        }
    }
}

/// Builds the envs of a round (replaceable in tests).
pub type EnvFactory = Box<dyn Fn(&PretrainConfig, usize) -> Result<VecEnv, PipelineError>>;

/// The round's envs as the configuration says: seed stream ("pretrain-envs", round).
pub fn default_envs(cfg: &PretrainConfig, round: usize) -> Result<VecEnv, PipelineError> {
    VecEnv::from_config(
        &cfg.env,
        cfg.collect.n_envs,
        derive_seed(cfg.seed, "pretrain-envs", round as u64) as u64,
        cfg.collect.threads,
    )
    .map_err(PipelineError::from)
}

pub struct Pretrainer {
    pub cfg: PretrainConfig,
    pub dpt_config: DptConfig,
    learner: Learner,
    explorer: Explorer,
    envs: EnvFactory,
    spec: EnvSpec,
    /// Rounds completed.
    pub round: usize,
    pub steps: usize,
}

impl Pretrainer {
    pub fn new(cfg: PretrainConfig) -> Result<Self, PipelineError> {
        Self::with_env_factory(cfg, Box::new(default_envs))
    }

    pub fn with_env_factory(cfg: PretrainConfig, envs: EnvFactory) -> Result<Self, PipelineError> {
        cfg.validate()?;
        let first = envs(&cfg, 0)?;
        let spec = first.spec().clone();
        let (ds, da) = (spec.obs_dim, spec.act_dim);
        let device = Device::flex().autodiff();
        let dpt_config = cfg.dpt.config(ds, da);
        let dpt = dpt_config.init(derive_seed(cfg.seed, "dpt", 0) as u64, &device)?;
        let norm =
            || ObsNormalizer::new(ds, Some(cfg.ppo.obs_clip), 1e-8).map_err(PipelineError::from);
        let explorer = match cfg.algo {
            Algo::Ppo => {
                let rc = cfg.run_config();
                let eval = VecEnv::from_config(&cfg.env, 1, 0, 1)?;
                let mut ppo = Ppo::with_envs(rc, first, eval, device.clone(), None)?;
                ppo.record = true;
                Explorer::Ppo(Box::new(ppo))
            }
            Algo::Ddpg => Explorer::Ddpg {
                agent: Box::new(Ddpg::new(
                    cfg.ddpg.clone(),
                    &cfg.actor,
                    &cfg.critic,
                    ds,
                    da,
                    spec.action_low.clone(),
                    spec.action_high.clone(),
                    cfg.seed,
                    device.clone(),
                )?),
                normalizer: norm()?,
            },
            Algo::Random => Explorer::Random {
                normalizer: norm()?,
            },
        };
        let probe = Probe::new(&cfg, &spec)?;
        let learner = Learner {
            optim: HostAdam::new(cfg.dpt_train.adam_eps)
                .with_weight_decay(cfg.dpt_train.weight_decay),
            buffer: TrajectoryBuffer::new(cfg.buffer_capacity),
            intrinsic_stats: Welford::new(1),
            probe,
            updates: 0,
            dpt,
            device,
            cfg: cfg.clone(),
        };
        Ok(Self {
            cfg,
            dpt_config,
            learner,
            explorer,
            envs,
            spec,
            round: 0,
            steps: 0,
        })
    }

    pub fn dpt(&self) -> &Dpt {
        &self.learner.dpt
    }

    pub fn normalizer(&self) -> &ObsNormalizer {
        self.explorer.normalizer()
    }

    pub fn buffer(&self) -> &TrajectoryBuffer {
        &self.learner.buffer
    }

    /// One round: collect, store, train the DPT, intrinsic rewards, agent update.
    pub fn round(&mut self) -> Result<RoundMetrics, PipelineError> {
        let r = self.round;
        let t0 = Instant::now();
        let mut envs = (self.envs)(&self.cfg, r)?;
        let learner = &mut self.learner;
        let mut seconds = Seconds::default();
        let mut segments_seen = Vec::new();
        let mut absorbed = Absorbed::default();
        let agent = match &mut self.explorer {
            Explorer::Ppo(ppo) => {
                ppo.set_envs(envs, r as u64)?;
                let total_rows = self.cfg.collect.n_envs * self.cfg.collect.n_steps;
                let stats = ppo.iterate_with(|segments, normalizer| {
                    let a = learner.absorb(&segments, normalizer, r)?;
                    let mut rewards = vec![0.0f32; total_rows];
                    for (s, rs) in segments.iter().zip(&a.rewards) {
                        for (&row, &x) in s.rows.iter().zip(rs) {
                            rewards[row] = learner.scale(x);
                        }
                    }
                    absorbed = a;
                    segments_seen = segments;
                    Ok::<_, PipelineError>(Some(rewards))
                })?;
                seconds.collect = stats.collect_seconds;
                seconds.agent = stats.update_seconds;
                serde_json::json!({
                    "policy_loss": stats.policy_loss,
                    "value_loss": stats.value_loss,
                    "entropy_loss": stats.entropy_loss,
                    "smoothness_loss": stats.smoothness_loss,
                    "approx_kl": stats.approx_kl,
                    "clip_fraction": stats.clip_fraction,
                    "explained_variance": stats.explained_variance,
                    "log_std_mean": stats.log_std_mean,
                    "grad_norm": stats.grad_norm,
                    "minibatches": stats.minibatches,
                })
            }
            Explorer::Ddpg { agent, normalizer } => {
                let tc = Instant::now();
                let acting = agent.acting();
                let mut noise =
                    RandomState::new(derive_seed(self.cfg.seed, "ddpg-noise", r as u64));
                let segments =
                    collect_segments(&mut envs, self.cfg.collect.n_steps, normalizer, |obs| {
                        agent.explore(&acting, obs, &mut noise)
                    })?;
                seconds.collect = tc.elapsed().as_secs_f64();
                absorbed = learner.absorb(&segments, normalizer, r)?;
                segments_seen = segments;
                let ta = Instant::now();
                let mut rng = RandomState::new(derive_seed(self.cfg.seed, "ddpg-sample", r as u64));
                let mut st = DdpgStats::default();
                let n = self.cfg.ddpg.updates_per_round;
                for _ in 0..n {
                    let b = learner.sample_transitions(
                        self.cfg.ddpg.batch_size,
                        normalizer,
                        &mut rng,
                    )?;
                    let [c, a, q, s] = agent.update(&b)?;
                    st.critic_loss += c / n as f64;
                    st.actor_loss += a / n as f64;
                    st.q_mean += q / n as f64;
                    st.smoothness_loss += s / n as f64;
                }
                st.updates = agent.updates;
                seconds.agent = ta.elapsed().as_secs_f64();
                serde_json::to_value(&st).expect("stats serialise")
            }
            Explorer::Random { normalizer } => {
                let tc = Instant::now();
                let mut rng =
                    RandomState::new(derive_seed(self.cfg.seed, "random-actions", r as u64));
                let spec = &self.spec;
                let segments =
                    collect_segments(&mut envs, self.cfg.collect.n_steps, normalizer, |obs| {
                        random_actions(spec, obs.len() / spec.obs_dim, &mut rng)
                    })?;
                seconds.collect = tc.elapsed().as_secs_f64();
                absorbed = learner.absorb(&segments, normalizer, r)?;
                segments_seen = segments;
                serde_json::json!({})
            }
        };
        seconds.dpt_train = absorbed.dpt_seconds;
        seconds.intrinsic = absorbed.intrinsic_seconds;
        self.round += 1;
        self.steps += self.cfg.steps_per_round();
        let normalizer = self.explorer.normalizer();
        let (mlm_h, err_h, copy_h) = self.learner.probe.evaluate(
            &self.learner.dpt.valid(),
            normalizer,
            &self.cfg.dpt_train.mask,
        );
        let all: Vec<f64> = absorbed
            .rewards
            .iter()
            .flatten()
            .map(|&x| x as f64)
            .collect();
        let mean = all.iter().sum::<f64>() / all.len().max(1) as f64;
        let std =
            (all.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / all.len().max(1) as f64).sqrt();
        let mut task_mix = BTreeMap::new();
        let mut truncations: BTreeMap<String, usize> =
            ["time_limit", "dead_end", "terminated", "round_end"]
                .iter()
                .map(|k| (k.to_string(), 0))
                .collect();
        let mut actions = Vec::new();
        let mut states = Vec::new();
        for s in &segments_seen {
            *task_mix
                .entry(s.episode.task.name().to_string())
                .or_insert(0) += 1;
            let k = match s.episode.end {
                Some(EndReason::TimeLimit) => "time_limit",
                Some(EndReason::DeadEnd) => "dead_end",
                Some(EndReason::Terminated) => "terminated",
                None => "round_end",
            };
            *truncations.get_mut(k).expect("known key") += 1;
            actions.extend(s.episode.actions.iter().map(|&a| a as f64));
            for t in 0..s.episode.steps() {
                states.push(s.episode.obs_at(t));
            }
        }
        let ds = self.spec.obs_dim;
        let mut crng = RandomState::new(derive_seed(self.cfg.seed, "coverage", r as u64));
        let m = self.cfg.probe.coverage_states.min(states.len());
        let mut pts = Vec::with_capacity(m * ds);
        for _ in 0..m {
            let o = states[crng.below(states.len())];
            for j in 0..ds {
                pts.push((o[j] as f64 - self.learner.probe.mean[j]) / self.learner.probe.std[j]);
            }
        }
        let coverage = if m > self.cfg.probe.knn {
            knn_entropy(&pts, ds, self.cfg.probe.knn)
        } else {
            f64::NAN
        };
        seconds.total = t0.elapsed().as_secs_f64();
        let b = &self.learner.buffer;
        Ok(RoundMetrics {
            round: self.round,
            step: self.steps,
            dpt_updates: self.learner.updates,
            mlm_loss_train: absorbed.mlm,
            dpt_loss_train: absorbed.loss,
            mlm_loss_heldout: mlm_h,
            next_state_error_heldout: err_h,
            copy_last_error_heldout: copy_h,
            intrinsic_mean: mean,
            intrinsic_std: std,
            intrinsic_max: all.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            task_mix,
            truncations,
            action_saturation: saturation_fraction(&actions),
            coverage_knn_entropy: coverage,
            buffer_transitions: b.transitions(),
            buffer_episodes: b.episodes().len(),
            buffer_evicted: b.evicted(),
            agent,
            seconds,
        })
    }

    /// Writes the whole state after the current round into `dir` (each file atomically).
    pub fn save(&self, dir: &Path) -> Result<(), PipelineError> {
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        bsp_nn::checkpoint::save(&self.learner.dpt, &self.dpt_config, &dir.join("dpt"))?;
        self.normalizer()
            .save(&dir.join("dpt").join("normalizer.json"))?;
        save_moments(
            &dir.join("dpt_optim.safetensors"),
            &self.learner.optim.export(&self.learner.dpt),
        )?;
        let stats = serde_json::to_vec(&self.learner.intrinsic_stats).expect("serialises");
        write_atomic(&dir.join("intrinsic_stats.json"), &stats).map_err(|e| io(dir, e))?;
        let agent_updates = match &self.explorer {
            Explorer::Ppo(p) => {
                save_module(&p.model, &dir.join("agent.safetensors"))?;
                save_moments(
                    &dir.join("agent_optim.safetensors"),
                    &p.optimizer().export(&p.model),
                )?;
                p.updates
            }
            Explorer::Ddpg { agent, .. } => {
                let nets = DdpgNets::of(agent);
                save_module(&nets, &dir.join("agent.safetensors"))?;
                let [a, c] = agent.moments();
                save_moments(&dir.join("agent_optim.safetensors"), &a)?;
                save_moments(&dir.join("critic_optim.safetensors"), &c)?;
                agent.updates
            }
            Explorer::Random { .. } => 0,
        };
        let mut meta = DatasetMeta::new(
            &self.cfg.env.task,
            self.cfg.algo.name(),
            self.cfg.seed,
            &self.spec,
        );
        meta.episodes = self
            .learner
            .buffer
            .episodes()
            .iter()
            .map(|e| EpisodeMeta {
                task: e.task.name().to_string(),
                steps: e.steps(),
                end: e.end,
            })
            .collect();
        Dataset {
            meta,
            episodes: self.learner.buffer.episodes().iter().cloned().collect(),
        }
        .save(&dir.join("buffer"))?;
        let state = State {
            round: self.round,
            steps: self.steps,
            dpt_updates: self.learner.updates,
            agent_updates,
            buffer_evicted: self.learner.buffer.evicted(),
        };
        write_atomic(
            &dir.join(STATE),
            &serde_json::to_vec_pretty(&state).expect("serialises"),
        )
        .map_err(|e| io(dir, e))
    }

    /// Puts back the state [`Pretrainer::save`] wrote into `dir` (the configuration must be the run's).
    pub fn load(&mut self, dir: &Path) -> Result<(), PipelineError> {
        let text = std::fs::read_to_string(dir.join(STATE)).map_err(|e| io(&dir.join(STATE), e))?;
        let state: State = serde_json::from_str(&text).map_err(|e| io(&dir.join(STATE), e))?;
        let (dpt, cfg) = bsp_nn::checkpoint::load(&dir.join("dpt"), &self.learner.device)?;
        if cfg != self.dpt_config {
            return Err(PipelineError::RunDir(format!(
                "{}: the DPT of this checkpoint is not the configuration's",
                dir.display()
            )));
        }
        let ds = self.spec.obs_dim;
        let normalizer = ObsNormalizer::load(&dir.join("dpt").join("normalizer.json"), ds)?;
        self.learner
            .optim
            .import(&dpt, load_moments(&dir.join("dpt_optim.safetensors"))?)?;
        self.learner.dpt = dpt;
        self.learner.updates = state.dpt_updates;
        let p = dir.join("intrinsic_stats.json");
        let text = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
        self.learner.intrinsic_stats = serde_json::from_str(&text).map_err(|e| io(&p, e))?;
        let data = Dataset::load(&dir.join("buffer"))?;
        let mut buffer = TrajectoryBuffer::new(self.cfg.buffer_capacity);
        for e in data.episodes {
            buffer.push(e)?;
        }
        buffer.set_evicted(state.buffer_evicted);
        self.learner.buffer = buffer;
        match &mut self.explorer {
            Explorer::Ppo(ppo) => {
                let model = load_module(
                    Ppo::init_model(&ppo.cfg, ds, self.spec.act_dim, &self.learner.device)?,
                    &dir.join("agent.safetensors"),
                )?;
                let moments = load_moments(&dir.join("agent_optim.safetensors"))?;
                ppo.restore(model, moments, normalizer, state.steps, state.agent_updates)?;
            }
            Explorer::Ddpg {
                agent,
                normalizer: n,
            } => {
                let fresh = DdpgNets::of(agent);
                let nets = load_module(fresh, &dir.join("agent.safetensors"))?;
                let moments = [
                    load_moments(&dir.join("agent_optim.safetensors"))?,
                    load_moments(&dir.join("critic_optim.safetensors"))?,
                ];
                agent.restore(
                    [
                        nets.actor,
                        nets.critic,
                        nets.target_actor,
                        nets.target_critic,
                    ],
                    moments,
                    state.agent_updates,
                )?;
                *n = normalizer;
            }
            Explorer::Random { normalizer: n } => *n = normalizer,
        }
        self.round = state.round;
        self.steps = state.steps;
        Ok(())
    }
}

const STATE: &str = "state.json";

#[derive(serde::Serialize, serde::Deserialize)]
struct State {
    round: usize,
    steps: usize,
    dpt_updates: usize,
    agent_updates: usize,
    buffer_evicted: usize,
}

/// DDPG's four networks in one checkpoint file.
#[derive(Module, Debug)]
struct DdpgNets {
    actor: Mlp,
    critic: Mlp,
    target_actor: Mlp,
    target_critic: Mlp,
}

impl DdpgNets {
    fn of(agent: &Ddpg) -> Self {
        Self {
            actor: agent.actor.clone(),
            critic: agent.critic.clone(),
            target_actor: agent.target_actor.clone(),
            target_critic: agent.target_critic.clone(),
        }
    }
}

fn io(path: &Path, e: impl std::fmt::Display) -> PipelineError {
    PipelineError::file(path, e)
}

/// A module's weights as safetensors (module-path names), atomically.
pub fn save_module<M: Module>(model: &M, path: &Path) -> Result<(), PipelineError> {
    let mut store = SafetensorsStore::from_bytes(None);
    model.save_into(&mut store).map_err(|e| io(path, e))?;
    let bytes = store.get_bytes().map_err(|e| io(path, e))?;
    write_atomic(path, &bytes).map_err(|e| io(path, e))
}

/// Loads weights written by [`save_module`] into `model` (same architecture; every tensor must fit).
pub fn load_module<M: Module>(mut model: M, path: &Path) -> Result<M, PipelineError> {
    let bytes =
        std::fs::read(path).map_err(|e| io(path, format!("cannot read the weights: {e}")))?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes))
        .validate(true)
        .allow_partial(false);
    model.load_from(&mut store).map_err(|e| {
        io(
            path,
            format!("weights do not fit the configuration (or the file is cut off): {e}"),
        )
    })?;
    Ok(model)
}

/// What the caller is told as the run goes.
pub enum Event<'a> {
    /// The run (re)starts at this round of `cfg.rounds`.
    Start {
        round: usize,
    },
    Round(&'a RoundMetrics),
}

/// Runs `cfg` into the new directory `out`, or, with `resume`, continues the run in `out` from its last checkpoint
/// (its own config.toml; `cfg` is ignored). Directory: config.toml, metrics.jsonl (one line per round),
/// checkpoints/round-NNNNN/ (the full state; `checkpoints/latest` names the newest), dpt/ (the latest DPT with its
/// normaliser, for fine-tuning), buffer.json (buffer statistics).
pub fn run(
    cfg: Option<PretrainConfig>,
    out: &Path,
    resume: bool,
    mut on_event: impl FnMut(Event),
) -> Result<PathBuf, PipelineError> {
    let metrics_path = out.join("metrics.jsonl");
    let cfg_path = out.join("config.toml");
    let (cfg, start) = if resume {
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| {
            io(
                &cfg_path,
                format!("cannot read ({e}); is this a pretraining run directory?"),
            )
        })?;
        let cfg = PretrainConfig::parse(&text, &[])?;
        let latest = std::fs::read_to_string(out.join("checkpoints").join("latest")).ok();
        (cfg, latest.map(|l| out.join("checkpoints").join(l.trim())))
    } else {
        let cfg = cfg.ok_or(PipelineError::Config("no configuration given".into()))?;
        if metrics_path.exists() {
            return Err(PipelineError::RunDir(format!(
                "{} already holds a pretraining run; continue it with --resume, or choose another --out",
                out.display()
            )));
        }
        std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
        write_atomic(&cfg_path, cfg.to_toml().as_bytes()).map_err(|e| io(&cfg_path, e))?;
        (cfg, None)
    };
    let mut p = Pretrainer::new(cfg)?;
    // Metrics lines past the checkpoint are from rounds that will be run again.
    let mut kept = String::new();
    if let Some(dir) = &start {
        p.load(dir)?;
        let text = std::fs::read_to_string(&metrics_path).unwrap_or_default();
        for line in text.lines() {
            let m: RoundMetrics = serde_json::from_str(line).map_err(|e| io(&metrics_path, e))?;
            if m.round <= p.round {
                kept.push_str(line);
                kept.push('\n');
            }
        }
    }
    write_atomic(&metrics_path, kept.as_bytes()).map_err(|e| io(&metrics_path, e))?;
    let mut metrics = std::fs::OpenOptions::new()
        .append(true)
        .open(&metrics_path)
        .map_err(|e| io(&metrics_path, e))?;
    on_event(Event::Start { round: p.round });
    let ckpts = out.join("checkpoints");
    while p.round < p.cfg.rounds {
        let m = p.round()?;
        writeln!(
            metrics,
            "{}",
            serde_json::to_string(&m).expect("serialises")
        )
        .map_err(|e| io(&metrics_path, e))?;
        metrics.flush().map_err(|e| io(&metrics_path, e))?;
        if p.round % p.cfg.checkpoint_every == 0 || p.round == p.cfg.rounds {
            let name = format!("round-{:05}", p.round);
            p.save(&ckpts.join(&name))?;
            write_atomic(&ckpts.join("latest"), name.as_bytes()).map_err(|e| io(&ckpts, e))?;
            for old in std::fs::read_dir(&ckpts)
                .map_err(|e| io(&ckpts, e))?
                .flatten()
            {
                let n = old.file_name().to_string_lossy().to_string();
                if n.starts_with("round-") && n != name {
                    std::fs::remove_dir_all(old.path()).map_err(|e| io(&old.path(), e))?;
                }
            }
            // The DPT for fine-tuning, beside the checkpoint.
            let dpt = out.join("dpt");
            bsp_nn::checkpoint::save(p.dpt(), &p.dpt_config, &dpt)?;
            p.normalizer().save(&dpt.join("normalizer.json"))?;
        }
        on_event(Event::Round(&m));
    }
    let b = p.buffer();
    let stats = serde_json::json!({
        "episodes": b.episodes().len(),
        "transitions": b.transitions(),
        "evicted": b.evicted(),
        "bytes_per_transition": b.bytes_per_transition(),
        "capacity": p.cfg.buffer_capacity,
    });
    let bpath = out.join("buffer.json");
    write_atomic(
        &bpath,
        &serde_json::to_vec_pretty(&stats).expect("serialises"),
    )
    .map_err(|e| io(&bpath, e))?;
    Ok(out.join("dpt"))
}
