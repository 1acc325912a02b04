//! Soft Actor-Critic (Haarnoja et al. 2018) as Stable-Baselines3 2.x has it: a tanh-squashed Gaussian actor whose
//! log-prob carries the tanh correction (`log(1 - tanh(u)^2 + 1e-6)`), twin Q critics with Polyak-averaged targets,
//! the minimum of the two target critics minus the current temperature times the next log-prob as the bootstrap,
//! the temperature learnt towards a target entropy of -|A|, a uniform replay buffer, uniform random actions for the
//! first `learning_starts` transitions, and `utd` gradient steps per transition. One update runs in SB3's order:
//! the actor samples on the batch, the temperature steps, the critics step on the target, the actor steps on the
//! updated critics (the minimum of the two), the targets move by `tau`.
//!
//! Networks are host MLPs ([`crate::qnet::Net`], PyTorch's default initialisation) with an optional LayerNorm in
//! the critic's hidden layers (`sac.critic_layer_norm`, the critic blocks of BRO and CrossQ). The two critics are
//! computed on two threads; everything else is deterministic single-threaded code, so a run is a function of its
//! seed and configuration.
//!
//! The DPT actor (`actor.kind = "dpt"`) reads a frozen DPT: the backbone's output at the current state's token and
//! at the masked action's token of the history window ([`HostDpt::features`]), computed once per transition when
//! it is collected and stored in the replay buffer beside the observation, concatenated with the normalised
//! observation (a skip from the state) as the actor MLP's input. The backbone is the pretrained one handed in
//! (stage 2) or a random one from the run's seed; it is never trained here.
use crate::config::{
    ActorConfig, ActorKind, EvalConfig, FinetuneConfig, MlpConfig, require_counts,
    require_positive, require_unit,
};
use crate::error::AgentError;
use crate::flat::FlatNet;
use crate::history::{History, WindowBatchHost};
use crate::nets::{Activation, DptActor};
use crate::policy::{Clip, LogStdBounds};
use crate::ppo::{EvalEpisodes, EvalResult, Pretrained, push_running};
use crate::qnet::{Acts, Net};
use bsp_core::{ObsNormalizer, RandomState, derive_seed};
use bsp_env::VecEnv;
use bsp_env::wrappers::EnvConfig;
use bsp_nn::host::adam::BlockAdam;
use bsp_nn::host::dpt::{HostDpt, Windows, Workspace};
use std::path::Path;
use std::time::Instant;

/// `algo = "sac"` or `"ddpg"`: the key that makes a configuration file an off-policy run's (`bsp train --resume`
/// reads it), and which of the two it is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SacAlgo {
    Sac,
    /// DDPG as Stable-Baselines3 has it (its TD3 with one critic, no target-policy noise and no policy delay): a
    /// deterministic `tanh` actor with a target copy, Gaussian exploration noise of std `sac.action_noise` on the
    /// action in [-1, 1] (clipped back into it), one critic trained on `mean((Q - y)^2)` with
    /// `y = r + gamma (1 - terminal) Q'(s', mu'(s'))`, then the actor on `-mean Q(s, mu(s))`, then both targets by
    /// `tau`. The spec's fine-tuning algorithm of 5.2.
    Ddpg,
}

/// A SAC run (`bsp train --algo sac`, `bsp finetune --algo sac`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SacRunConfig {
    pub algo: SacAlgo,
    #[serde(default)]
    pub seed: u64,
    /// Environment control steps (summed over the envs; a decision counts `env.action_repeat` steps).
    pub total_steps: usize,
    #[serde(default)]
    pub env: EnvConfig,
    #[serde(default)]
    pub sac: SacConfig,
    /// `kind`, `mlp.hidden` (ReLU) and, for the DPT actor, `dpt`, `history`, `engine` (ignored: the host engine).
    #[serde(default)]
    pub actor: ActorConfig,
    /// Each of the twin critics: `hidden` (ReLU).
    #[serde(default)]
    pub critic: MlpConfig,
    #[serde(default)]
    pub eval: EvalConfig,
    /// `init` (the DPT actor's backbone: a pretraining run, or "random") and `freeze_normalizer`.
    #[serde(default)]
    pub finetune: FinetuneConfig,
}

/// The `[sac]` section. Defaults are Stable-Baselines3's SAC defaults.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Parallel training envs (each vector step adds one transition per env).
    pub n_envs: usize,
    /// Replay capacity in transitions (the oldest are overwritten).
    pub buffer_size: usize,
    /// Transitions collected with uniform random actions before the first update.
    pub learning_starts: usize,
    pub batch_size: usize,
    /// Gradient steps per collected transition (update-to-data ratio).
    pub utd: usize,
    pub gamma: f64,
    /// Polyak coefficient of the target critics.
    pub tau: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub alpha_lr: f64,
    /// Initial temperature (SB3's `ent_coef = "auto"` starts at 1).
    pub init_alpha: f64,
    /// Target entropy of the temperature loss (None: -|A|).
    pub target_entropy: Option<f64>,
    /// LayerNorm after each hidden affine layer of the critics, before the ReLU.
    pub critic_layer_norm: bool,
    /// 0: the critics are the MLP `critic.hidden`. N > 0: SimBa's residual critic instead, N blocks
    /// `h + W2 relu(W1 LN(h))` of width `critic.hidden[0]` (inner 4x), a final LayerNorm and the output layer.
    pub critic_blocks: usize,
    /// Welford observation normalisation (applied when sampling, with the current statistics; SB3's SAC has none).
    /// The DPT actor needs it (its backbone reads normalised states).
    pub obs_norm: bool,
    pub obs_clip: f64,
    /// The actor's log-std is kept in [log_std_min, log_std_max] (SB3: -20, 2) by `log_std_clip`.
    pub log_std_min: f64,
    pub log_std_max: f64,
    /// `hard` (SB3's clamp, the default; no gradient outside the bounds) or `soft` (CleanRL's SAC and spec 4.5:
    /// `min + (max - min) (tanh(raw) + 1) / 2`, a gradient everywhere).
    #[serde(skip_serializing_if = "is_hard")]
    pub log_std_clip: Clip,
    /// DDPG only: the std of the Gaussian exploration noise on the action in [-1, 1] (None: 0.1, the
    /// `NormalActionNoise(sigma=0.1)` of SB3's DDPG examples).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_noise: Option<f64>,
    pub adam_eps: f64,
    /// The DPT actor's features: the backbone outputs read, in order (`state`: the current state's token,
    /// `action`: the masked action token, `query`: the next-state query appended to the window, the newest action
    /// masked), `d_model` values each. Default (left out of a written configuration): state and action.
    #[serde(skip_serializing_if = "is_default_features")]
    pub features: Vec<DptOutput>,
    /// The critics read the DPT features too (`[features, normalised state, action]`); off: state and action only.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub critic_features: bool,
    /// The actor reads the normalised state beside the features (the default); false: the features alone (an
    /// ablation).
    #[serde(skip_serializing_if = "is_true")]
    pub actor_obs: bool,
    /// Transitions per logged iteration (one line of metrics.jsonl; checkpoints fall between iterations).
    pub log_every: usize,
    /// Threads for the envs, the twin critics and the DPT features.
    pub threads: usize,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            n_envs: 1,
            buffer_size: 1_000_000,
            learning_starts: 100,
            batch_size: 256,
            utd: 1,
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            init_alpha: 1.0,
            target_entropy: None,
            critic_layer_norm: false,
            critic_blocks: 0,
            obs_norm: false,
            obs_clip: 10.0,
            log_std_min: -20.0,
            log_std_max: 2.0,
            log_std_clip: Clip::Hard,
            action_noise: None,
            adam_eps: 1e-8,
            features: default_features(),
            critic_features: false,
            actor_obs: true,
            log_every: 1000,
            threads: 2,
        }
    }
}

fn is_hard(c: &Clip) -> bool {
    *c == Clip::Hard
}

fn is_true(b: &bool) -> bool {
    *b
}

/// One output of the DPT backbone that the SAC agents can read as a feature (`sac.features`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DptOutput {
    /// The current state's token.
    State,
    /// The masked newest action's token.
    Action,
    /// The next-state query token appended to the window (newest action masked): the row the next-state head
    /// reads.
    Query,
}

fn default_features() -> Vec<DptOutput> {
    vec![DptOutput::State, DptOutput::Action]
}

fn is_default_features(f: &[DptOutput]) -> bool {
    f == default_features().as_slice()
}

/// DDPG's exploration noise when `sac.action_noise` is not set.
pub const DDPG_NOISE: f64 = 0.1;

/// The SAC preset of a task (`configs/sac/<task>.toml`).
pub fn preset(task: &str) -> Option<&'static str> {
    match bsp_env::preset_name(task) {
        "walker-stand" => Some(include_str!("../../../configs/sac/walker-stand.toml")),
        "walker-walk" => Some(include_str!("../../../configs/sac/walker-walk.toml")),
        "walker-run" => Some(include_str!("../../../configs/sac/walker-run.toml")),
        "cheetah-run" => Some(include_str!("../../../configs/sac/cheetah-run.toml")),
        _ => None,
    }
}

/// The DDPG preset of a task (`configs/ddpg/<task>.toml`; `bsp train --algo ddpg`).
pub fn ddpg_preset(task: &str) -> Option<&'static str> {
    match bsp_env::preset_name(task) {
        "walker-stand" => Some(include_str!("../../../configs/ddpg/walker-stand.toml")),
        _ => None,
    }
}

/// Whether TOML text is an off-policy configuration of this module (its `algo` key says "sac" or "ddpg").
pub fn is_sac(text: &str) -> bool {
    toml::from_str::<toml::Table>(text)
        .ok()
        .and_then(|t| {
            t.get("algo")
                .and_then(|v| v.as_str().map(|s| s == "sac" || s == "ddpg"))
        })
        .unwrap_or(false)
}

impl SacRunConfig {
    /// Parses TOML text with `key=value` overrides (as [`crate::RunConfig::parse`]) and validates it.
    pub fn parse(text: &str, sets: &[String]) -> Result<Self, AgentError> {
        let cfg: Self = crate::config::parse_with_sets(text, sets)?;
        crate::config::refuse_required_unsets(&cfg, sets)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    /// Whether this is a DDPG run (`algo = "ddpg"`).
    pub fn is_ddpg(&self) -> bool {
        self.algo == SacAlgo::Ddpg
    }

    /// Decisions (vector steps x envs) the run makes.
    fn transitions(&self) -> usize {
        self.total_steps.div_ceil(self.env.action_repeat.max(1))
    }

    /// The DPT features' width (0 for the MLP actor).
    pub fn feat_width(&self) -> usize {
        self.feat_dim()
    }

    fn feat_dim(&self) -> usize {
        match self.actor.kind {
            ActorKind::Dpt => self.sac.features.len() * self.actor.dpt.d_model,
            ActorKind::Mlp => 0,
        }
    }

    /// The biggest buffers this configuration allocates (bytes): the replay buffer, and for the DPT actor the
    /// attention scores of a feature batch.
    pub fn memory_needs(&self) -> Result<Vec<bsp_core::memory::Need>, AgentError> {
        use bsp_core::memory::Need;
        let (body, _) = self.env.tasks()?;
        let (ds, da) = (self.env.obs_dim()? as f64, body.act_dim() as f64);
        let rows = self.sac.buffer_size.min(self.transitions()) as f64;
        let f = self.feat_dim() as f64;
        Ok(vec![Need {
            what: "the replay buffer",
            keys: "sac.buffer_size (or the run's transitions, total_steps / env.action_repeat, if fewer)",
            bytes: rows * (2.0 * ds + da + 2.0 + 2.0 * f) * 4.0,
        }])
    }

    pub fn validate(&self) -> Result<(), AgentError> {
        self.env.validate()?;
        bsp_core::memory::check_fits(&self.memory_needs()?, None)?;
        let s = &self.sac;
        let counts = [
            ("total_steps", self.total_steps),
            ("sac.n_envs", s.n_envs),
            ("sac.buffer_size", s.buffer_size),
            ("sac.batch_size", s.batch_size),
            ("sac.utd", s.utd),
            ("sac.log_every", s.log_every),
            ("sac.threads", s.threads),
            ("eval.episodes", self.eval.episodes),
            ("actor.history", self.actor.history),
        ];
        require_counts(&counts)?;
        require_unit(&[("sac.gamma", s.gamma), ("sac.tau", s.tau)])?;
        require_positive(&[
            ("sac.actor_lr", s.actor_lr),
            ("sac.critic_lr", s.critic_lr),
            ("sac.alpha_lr", s.alpha_lr),
            ("sac.init_alpha", s.init_alpha),
            ("sac.adam_eps", s.adam_eps),
            ("sac.obs_clip", s.obs_clip),
        ])?;
        if !(s.log_std_min.is_finite()
            && s.log_std_max.is_finite()
            && s.log_std_min < s.log_std_max)
        {
            return Err(AgentError::Config(format!(
                "sac.log_std_min ({}) must be below sac.log_std_max ({})",
                s.log_std_min, s.log_std_max
            )));
        }
        match (self.algo, s.action_noise) {
            (SacAlgo::Sac, Some(_)) => {
                return Err(AgentError::Config(
                    "sac.action_noise is DDPG's exploration noise (algo = \"ddpg\"); SAC samples its own".into(),
                ));
            }
            (SacAlgo::Ddpg, Some(n)) => {
                crate::config::require_nonnegative(&[("sac.action_noise", n)])?
            }
            _ => {}
        }
        if self.is_ddpg() && s.log_std_clip != Clip::Hard {
            return Err(AgentError::Config(
                "sac.log_std_clip: DDPG's actor is deterministic and has no log-std (leave it out)"
                    .into(),
            ));
        }
        if let Some(t) = s.target_entropy
            && !t.is_finite()
        {
            return Err(AgentError::Config(format!(
                "sac.target_entropy must be finite, got {t}"
            )));
        }
        for (k, m) in [("actor.mlp", &self.actor.mlp), ("critic", &self.critic)] {
            if m.hidden.contains(&0) {
                return Err(AgentError::Config(format!(
                    "{k}.hidden: every layer needs at least 1 unit"
                )));
            }
            if m.activation != Activation::Relu {
                return Err(AgentError::Config(format!(
                    "{k}.activation: SAC's networks use ReLU (set {k}.activation = \"relu\")"
                )));
            }
        }
        if s.critic_blocks > 0 && (self.critic.hidden.is_empty() || s.critic_layer_norm) {
            return Err(AgentError::Config(
                "sac.critic_blocks: the residual critic takes its width from critic.hidden[0] and has its own \
                 LayerNorms (leave sac.critic_layer_norm off)"
                    .into(),
            ));
        }
        if s.features.is_empty()
            || (1..s.features.len()).any(|i| s.features[..i].contains(&s.features[i]))
        {
            return Err(AgentError::Config(format!(
                "sac.features must name each of \"state\", \"action\", \"query\" at most once, and at least one; \
                 got {:?}",
                s.features
            )));
        }
        if self.actor.kind != ActorKind::Dpt
            && (s.critic_features || !s.actor_obs || !is_default_features(&s.features))
        {
            return Err(AgentError::Config(
                "sac.features, sac.critic_features and sac.actor_obs = false are about the DPT features: they need \
                 the DPT actor (actor.kind = \"dpt\")"
                    .into(),
            ));
        }
        let f = &self.finetune;
        if self.actor.kind == ActorKind::Dpt {
            if !s.obs_norm {
                return Err(AgentError::Config(
                    "the DPT actor reads normalised states: set sac.obs_norm = true".into(),
                ));
            }
            self.actor
                .dpt
                .config(1, 1)
                .validate()
                .map_err(|e| AgentError::Config(e.to_string().replace("model.", "actor.dpt.")))?;
        } else if f.init.is_some() {
            return Err(AgentError::Config(
                "finetune.init needs the DPT actor (actor.kind = \"dpt\")".into(),
            ));
        }
        if f.freeze_backbone_updates > 0 || f.backbone_lr.is_some() {
            return Err(AgentError::Config(
                "finetune.freeze_backbone_updates and finetune.backbone_lr are PPO's: SAC's DPT actor is frozen \
                 (its features are computed once per transition)"
                    .into(),
            ));
        }
        if f.normalizer.is_some() && !(self.actor.kind == ActorKind::Dpt && s.obs_norm) {
            return Err(AgentError::Config(
                "finetune.normalizer needs the DPT actor and sac.obs_norm = true".into(),
            ));
        }
        f.replay_run()?;
        if f.model_settings()?.is_some() && (self.is_ddpg() || self.actor.kind != ActorKind::Mlp) {
            return Err(AgentError::Config(
                "finetune.model imagines transitions for SAC with the MLP actor and critics (algo = \"sac\", \
                 actor.kind = \"mlp\"): imagined states have no DPT features"
                    .into(),
            ));
        }
        if f.replay_init.is_some() {
            if self.env.task.parse::<bsp_env::TaskId>().is_err() {
                return Err(AgentError::Config(format!(
                    "finetune.replay_init relabels the data with one task's reward: env.task must be a task, not \
                     {:?}",
                    self.env.task
                )));
            }
            if self.env.action_repeat != 1 || self.env.reward_in_obs {
                return Err(AgentError::Config(
                    "finetune.replay_init: stage 1's transitions are single control steps of the body's own \
                     observation; set env.action_repeat = 1 and leave env.reward_in_obs off"
                        .into(),
                ));
            }
        }
        if f.freeze_normalizer && !s.obs_norm {
            return Err(AgentError::Config(
                "finetune.freeze_normalizer needs sac.obs_norm = true".into(),
            ));
        }
        Ok(())
    }
}

/// Transitions in insertion order, overwritten oldest first once full. Observations are stored raw (normalised
/// when sampled), actions in the policy's [-1, 1] space.
#[derive(Clone, Debug, Default)]
pub struct Replay {
    pub cap: usize,
    /// Next slot to write.
    pub pos: usize,
    pub len: usize,
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    /// 1 where the episode terminated (no bootstrap); a time-limit truncation is 0.
    pub terminal: Vec<f32>,
    pub feat: Vec<f32>,
    pub next_feat: Vec<f32>,
    /// With [`Replay::linked`] (the body model's windows need each transition's history): how many slots back
    /// the same episode's previous transition was written, 0 at an episode's first (f32, exact for these counts).
    pub gap: Vec<f32>,
    pub linked: bool,
    dims: (usize, usize, usize),
}

impl Replay {
    pub fn new(cap: usize, obs_dim: usize, act_dim: usize, feat_dim: usize) -> Self {
        Self {
            cap,
            dims: (obs_dim, act_dim, feat_dim),
            ..Default::default()
        }
    }

    /// A buffer that also keeps each transition's link to its episode's previous one ([`Replay::prev`]).
    pub fn linked(cap: usize, obs_dim: usize, act_dim: usize, feat_dim: usize) -> Self {
        Self {
            linked: true,
            ..Self::new(cap, obs_dim, act_dim, feat_dim)
        }
    }

    /// The slot of the transition before slot `i` in its episode, None at the episode's first or where it has been
    /// overwritten.
    pub fn prev(&self, i: usize) -> Option<usize> {
        let gap = *self.gap.get(i)? as usize;
        // Slots age in writing order: the newest is pos - 1.
        let age = (self.pos + self.cap - 1 - i) % self.cap;
        (gap > 0 && age + gap < self.len).then(|| (i + self.cap - gap) % self.cap)
    }

    fn put(v: &mut Vec<f32>, at: usize, width: usize, x: &[f32]) {
        debug_assert_eq!(x.len(), width);
        if v.len() < (at + 1) * width {
            v.extend_from_slice(x);
        } else {
            v[at * width..(at + 1) * width].copy_from_slice(x);
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        terminal: bool,
        next_obs: &[f32],
        feat: &[f32],
        next_feat: &[f32],
        gap: usize,
    ) {
        let (ds, da, f) = self.dims;
        let i = self.pos;
        if self.linked {
            Self::put(&mut self.gap, i, 1, &[gap as f32]);
        }
        Self::put(&mut self.obs, i, ds, obs);
        Self::put(&mut self.next_obs, i, ds, next_obs);
        Self::put(&mut self.actions, i, da, action);
        Self::put(&mut self.rewards, i, 1, &[reward]);
        Self::put(&mut self.terminal, i, 1, &[f32::from(u8::from(terminal))]);
        Self::put(&mut self.feat, i, f, feat);
        Self::put(&mut self.next_feat, i, f, next_feat);
        self.pos = (self.pos + 1) % self.cap;
        self.len = (self.len + 1).min(self.cap);
    }

    /// `n` indices uniform over the stored transitions, with replacement (SB3's `randint`).
    pub fn sample(&self, n: usize, rng: &mut RandomState) -> Vec<usize> {
        (0..n).map(|_| rng.below(self.len)).collect()
    }

    /// The arrays as named tensors, for a checkpoint.
    fn tensors(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        let (ds, da, f) = self.dims;
        let n = self.obs.len() / ds.max(1);
        let mut t: Vec<(String, Vec<usize>, &[f32])> = vec![
            ("obs".into(), vec![n, ds], &self.obs),
            ("next_obs".into(), vec![n, ds], &self.next_obs),
            ("actions".into(), vec![n, da], &self.actions),
            ("rewards".into(), vec![n], &self.rewards),
            ("terminal".into(), vec![n], &self.terminal),
        ];
        if f > 0 {
            t.push(("feat".into(), vec![n, f], &self.feat));
            t.push(("next_feat".into(), vec![n, f], &self.next_feat));
        }
        if self.linked {
            t.push(("gap".into(), vec![n], &self.gap));
        }
        t
    }

    fn expect(&self, n: usize) -> Vec<(String, Vec<usize>)> {
        let (ds, da, f) = self.dims;
        let mut t = vec![
            ("obs".to_string(), vec![n, ds]),
            ("next_obs".into(), vec![n, ds]),
            ("actions".into(), vec![n, da]),
            ("rewards".into(), vec![n]),
            ("terminal".into(), vec![n]),
        ];
        if f > 0 {
            t.push(("feat".into(), vec![n, f]));
            t.push(("next_feat".into(), vec![n, f]));
        }
        if self.linked {
            t.push(("gap".into(), vec![n]));
        }
        t
    }
}

/// What one logged iteration did (means over its updates).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct SacStats {
    /// Iterations so far.
    pub update: usize,
    /// Environment control steps so far.
    pub step: usize,
    /// Gradient steps so far.
    pub gradient_steps: usize,
    pub episodic_return: Option<f64>,
    pub episodic_length: Option<f64>,
    pub episodes: usize,
    pub sps: f64,
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub alpha_loss: f64,
    pub q_mean: f64,
    /// -mean log-prob of the sampled actions.
    pub entropy: f64,
    pub log_std_mean: f64,
    /// Share of the policy's deterministic action components (`tanh` of the mean) on the batches' states with
    /// `|a| >= 0.99`: spec 5.2's divergence signal.
    pub action_saturation: f64,
    /// L2 norm of the actor loss's gradient in the actor's parameters.
    pub actor_grad_norm: f64,
    pub collect_seconds: f64,
    pub update_seconds: f64,
    /// With a body model (`finetune.model`): its last generation's one-step error on the newest real transitions
    /// over copy-last's, the reward model's squared error on them, the DPT's training loss (0 when frozen), and
    /// the imagined transitions held.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_error_ratio: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_model_mse: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_dpt_loss: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub imagined: Option<usize>,
}

/// One gradient step's numbers.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepInfo {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub alpha_loss: f64,
    pub q_mean: f64,
    pub entropy: f64,
    pub log_std_mean: f64,
    pub action_saturation: f64,
    pub actor_grad_norm: f64,
}

/// A sampled batch, ready for [`Sac::update_on`]: the actor's inputs (`[B, feat + obs]`), the critics' state part
/// (`[B, obs]`, normalised; `[B, feat + obs]` with `sac.critic_features`), actions, rewards, terminal flags and
/// the same for the next states.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    pub actor_in: Vec<f32>,
    pub next_actor_in: Vec<f32>,
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminal: Vec<f32>,
}

impl Batch {
    /// Appends `other`'s rows.
    pub fn extend(&mut self, other: Batch) {
        self.actor_in.extend(other.actor_in);
        self.next_actor_in.extend(other.next_actor_in);
        self.obs.extend(other.obs);
        self.next_obs.extend(other.next_obs);
        self.actions.extend(other.actions);
        self.rewards.extend(other.rewards);
        self.terminal.extend(other.terminal);
    }
}

/// Everything of a [`Sac`] between two iterations that the weights, moments, normaliser and replay buffer do not
/// hold; with them it resumes the run bit for bit.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SacState {
    pub steps: usize,
    pub transitions: usize,
    pub iterations: usize,
    pub gradient_steps: usize,
    log_alpha: f32,
    alpha_adam: (f32, f32, u64),
    adam_steps: [u64; 3],
    replay: (usize, usize),
    obs: Vec<f64>,
    ep_return: Vec<f64>,
    ep_len: Vec<usize>,
    explore: RandomState,
    noise: RandomState,
    sample: RandomState,
    history: Option<Vec<Vec<(Vec<f32>, Vec<f32>)>>>,
    /// The body model's counters and stream (`finetune.model`; its tensors are in `body_model.safetensors`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    model: Option<crate::model::ModelState>,
    envs: (Vec<bsp_env::EnvSnapshot>, bool),
    eval_envs: (Vec<bsp_env::EnvSnapshot>, bool),
}

/// The frozen DPT of the DPT actor, with its workspace.
struct Features {
    net: HostDpt,
    ws: Workspace,
    horizon: usize,
}

impl Features {
    /// `[n, k d_model]` features of the windows `w`: the outputs of `outputs`, in order.
    fn of(&mut self, w: &WindowBatchHost, outputs: &[DptOutput]) -> Vec<f32> {
        let h = w.horizon;
        let valid = w.valid();
        let mask = w.newest_action_mask();
        let win = Windows {
            len: h,
            states: &w.states,
            actions: &w.actions,
            valid: &valid,
            mask: Some(&mask),
        };
        if outputs == [DptOutput::State, DptOutput::Action] {
            return self.net.features(&mut self.ws, &win);
        }
        let d = self.net.cfg.d_model;
        let pair = outputs
            .iter()
            .any(|o| *o != DptOutput::Query)
            .then(|| self.net.features(&mut self.ws, &win));
        let query = outputs
            .contains(&DptOutput::Query)
            .then(|| self.net.query_features(&mut self.ws, &win));
        let mut out = Vec::with_capacity(w.batch * outputs.len() * d);
        for i in 0..w.batch {
            for o in outputs {
                out.extend_from_slice(match o {
                    DptOutput::State => &pair.as_ref().expect("pair")[2 * i * d..(2 * i + 1) * d],
                    DptOutput::Action => {
                        &pair.as_ref().expect("pair")[(2 * i + 1) * d..(2 * i + 2) * d]
                    }
                    DptOutput::Query => &query.as_ref().expect("query")[i * d..(i + 1) * d],
                });
            }
        }
        out
    }
}

pub struct Sac {
    pub cfg: SacRunConfig,
    pub actor: Net,
    /// DDPG's target actor (None for SAC).
    pub actor_target: Option<Net>,
    pub q: [Net; 2],
    pub q_target: [Net; 2],
    opt_actor: BlockAdam,
    opt_q: [BlockAdam; 2],
    pub log_alpha: f32,
    opt_alpha: BlockAdam,
    pub target_entropy: f64,
    envs: VecEnv,
    eval_envs: VecEnv,
    pub normalizer: ObsNormalizer,
    pub replay: Replay,
    obs: Vec<f64>,
    history: Option<History>,
    features: Option<Features>,
    /// The body model imagining part of every batch (`finetune.model`).
    pub model: Option<crate::model::BodyModel>,
    explore: RandomState,
    noise: RandomState,
    sample: RandomState,
    ep_return: Vec<f64>,
    ep_len: Vec<usize>,
    pub steps: usize,
    pub transitions: usize,
    pub iterations: usize,
    pub gradient_steps: usize,
    obs_dim: usize,
    act_dim: usize,
    feat_dim: usize,
    low: Vec<f64>,
    high: Vec<f64>,
}

const LOG_2PI: f64 = 1.837_877_066_409_345_5;
/// SB3's epsilon in the tanh correction.
const SQUASH_EPS: f32 = 1e-6;

/// The squashed sample of actor outputs `out` (`[B, 2A]`: means, then raw log-stds) with noise `eps`: actions
/// `tanh(mu + std eps)`, their log-probs, and what the backward needs (`std`, whether each log-std was clamped, the
/// derivative of the clipped log-std in the raw output).
pub struct Squashed {
    pub actions: Vec<f32>,
    pub log_prob: Vec<f32>,
    pub std: Vec<f32>,
    pub clamped: Vec<bool>,
    /// `d log_std / d raw`: 1 for the hard clamp (0 where `clamped`), the soft clip's `(max - min) (1 - tanh^2) / 2`.
    pub dls: Vec<f32>,
    pub log_std_mean: f64,
}

/// [`Squashed`] for `out` `[B, 2A]` and noise `eps` `[B, A]` (None: the mean action, log-probs 0), the log-std
/// kept in `bounds` by its clip.
pub fn squash(out: &[f32], eps: Option<&[f32]>, da: usize, bounds: LogStdBounds) -> Squashed {
    let b = out.len() / (2 * da);
    let mut s = Squashed {
        actions: vec![0.0; b * da],
        log_prob: vec![0.0; b],
        std: vec![0.0; b * da],
        clamped: vec![false; b * da],
        dls: vec![1.0; b * da],
        log_std_mean: 0.0,
    };
    let (lo, hi) = (bounds.min, bounds.max);
    let mut ls_sum = 0.0;
    for r in 0..b {
        let mut lp = 0.0f64;
        for j in 0..da {
            let mu = out[r * 2 * da + j];
            let raw = out[r * 2 * da + da + j] as f64;
            let ls = match bounds.clip {
                Clip::Hard => {
                    s.clamped[r * da + j] = raw < lo || raw > hi;
                    raw.clamp(lo, hi)
                }
                Clip::Soft => {
                    let t = raw.tanh();
                    s.dls[r * da + j] = (0.5 * (hi - lo) * (1.0 - t * t)) as f32;
                    bounds.soft_clip(raw)
                }
            };
            ls_sum += ls;
            let std = ls.exp() as f32;
            s.std[r * da + j] = std;
            let (u, e) = match eps {
                Some(e) => {
                    let e = e[r * da + j];
                    (mu + std * e, e as f64)
                }
                None => (mu, 0.0),
            };
            let a = u.tanh();
            s.actions[r * da + j] = a;
            lp += -0.5 * e * e - ls - 0.5 * LOG_2PI - ((1.0 - a * a + SQUASH_EPS) as f64).ln();
        }
        s.log_prob[r] = lp as f32;
    }
    s.log_std_mean = ls_sum / (b * da).max(1) as f64;
    s
}

/// L2 norm of `g`.
fn l2_norm(g: &[f32]) -> f64 {
    g.iter()
        .map(|&v| (v as f64) * (v as f64))
        .sum::<f64>()
        .sqrt()
}

/// [`crate::policy::saturation_fraction`] of f32 actions.
fn saturation(a: &[f32]) -> f64 {
    let a: Vec<f64> = a.iter().map(|&v| v as f64).collect();
    crate::policy::saturation_fraction(&a)
}

/// Runs `a` and `b` on two threads when `parallel`, else one after the other.
fn both<A: Send, B: Send>(
    parallel: bool,
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    if !parallel {
        return (a(), b());
    }
    std::thread::scope(|s| {
        let h = s.spawn(b);
        let ra = a();
        (ra, h.join().expect("SAC worker panicked"))
    })
}

/// `[B, x | y]` from row-major `x` `[B, dx]` and `y` `[B, dy]`.
pub(crate) fn concat_rows(x: &[f32], dx: usize, y: &[f32], dy: usize) -> Vec<f32> {
    let b = if dx > 0 { x.len() / dx } else { y.len() / dy };
    let mut out = Vec::with_capacity(b * (dx + dy));
    for r in 0..b {
        out.extend_from_slice(&x[r * dx..(r + 1) * dx]);
        out.extend_from_slice(&y[r * dy..(r + 1) * dy]);
    }
    out
}

impl Sac {
    /// Builds envs, networks and optimisers from `cfg` (validated); `pretrained` is the DPT actor's backbone and
    /// normaliser from stage 2.
    pub fn new(cfg: SacRunConfig, pretrained: Option<Pretrained>) -> Result<Self, AgentError> {
        cfg.validate()?;
        let s = &cfg.sac;
        // No more env threads than envs: an idle pool worker spins for a while after each step, on the core the
        // second critic needs.
        let envs = VecEnv::from_config(
            &cfg.env,
            s.n_envs,
            derive_seed(cfg.seed, "train-envs", 0) as u64,
            s.threads.min(s.n_envs),
        )?;
        let eval_cfg = EnvConfig {
            dead_end: bsp_env::wrappers::DeadEndConfig {
                enabled: false,
                ..cfg.env.dead_end.clone()
            },
            ..cfg.env.clone()
        };
        let eval_envs = VecEnv::from_config(
            &eval_cfg,
            cfg.eval.episodes,
            derive_seed(cfg.seed, "eval-envs", 0) as u64,
            s.threads,
        )?;
        let spec = envs.spec().clone();
        let (ds, da, f) = (spec.obs_dim, spec.act_dim, cfg.feat_dim());
        let mut normalizer = ObsNormalizer::new(ds, Some(s.obs_clip), 1e-8)?;
        let features = match cfg.actor.kind {
            ActorKind::Mlp => {
                if pretrained.is_some() {
                    return Err(AgentError::Config(
                        "a pretrained backbone was handed in for the MLP actor".into(),
                    ));
                }
                None
            }
            ActorKind::Dpt => {
                let dcfg = cfg.actor.dpt.config(ds, da);
                let device = burn::tensor::Device::flex();
                let mut actor = DptActor::new(
                    &dcfg,
                    cfg.actor.pooling,
                    derive_seed(cfg.seed, "sac-dpt", 0) as u64,
                    &device,
                )?;
                let dcfg = match (pretrained, cfg.finetune.pretrained()) {
                    (Some(p), Some(_)) => {
                        crate::ppo::check_pretrained(&p, &dcfg, &cfg.env.task, spec.body)?;
                        actor.backbone = p.backbone;
                        if cfg.finetune.normalizer.as_deref() != Some("fresh") {
                            normalizer = p.normalizer;
                        }
                        bsp_nn::DptConfig {
                            next_state_residual: p.config.next_state_residual,
                            ..dcfg
                        }
                    }
                    (None, None) => dcfg,
                    (None, Some(run)) => {
                        return Err(AgentError::Config(format!(
                            "finetune.init names the pretraining run {run}, but no backbone was handed in: build \
                             the agent through bsp_pipeline::finetune (as `bsp finetune` does)"
                        )));
                    }
                    (Some(_), None) => {
                        return Err(AgentError::Config(
                            "a pretrained backbone was handed in, but finetune.init = \"random\""
                                .into(),
                        ));
                    }
                };
                Some(Features {
                    net: HostDpt::from_burn(&actor, &dcfg, false)?,
                    ws: Workspace::new(s.threads),
                    horizon: cfg.actor.history,
                })
            }
        };
        let mut init = RandomState::new(derive_seed(cfg.seed, "sac-init", 0));
        let out = if cfg.is_ddpg() { da } else { 2 * da };
        let actor_in = f + if s.actor_obs { ds } else { 0 };
        let critic_in = ds + da + if s.critic_features { f } else { 0 };
        let actor = Net::new(actor_in, &cfg.actor.mlp.hidden, out, false, &mut init);
        let q = [0, 1].map(|_| {
            if s.critic_blocks > 0 {
                Net::residual(
                    critic_in,
                    cfg.critic.hidden[0],
                    s.critic_blocks,
                    1,
                    &mut init,
                )
            } else {
                Net::new(
                    critic_in,
                    &cfg.critic.hidden,
                    1,
                    s.critic_layer_norm,
                    &mut init,
                )
            }
        });
        let opt_actor = BlockAdam::new(actor.params.len(), s.adam_eps, 0.0);
        let opt_q = [0, 1].map(|i| BlockAdam::new(q[i].params.len(), s.adam_eps, 0.0));
        let cap = s.buffer_size.min(cfg.transitions());
        let history = features
            .as_ref()
            .map(|x| History::new(s.n_envs, x.horizon, ds, da));
        let model = match cfg.finetune.model_settings()? {
            None => None,
            Some(set) => Some(crate::model::BodyModel::load(
                set,
                cfg.seed,
                (ds, da),
                (&spec.action_low, &spec.action_high),
                s.threads,
            )?),
        };
        let replay = if model.is_some() {
            Replay::linked(cap, ds, da, f)
        } else {
            Replay::new(cap, ds, da, f)
        };
        Ok(Self {
            q_target: q.clone(),
            q,
            actor_target: cfg.is_ddpg().then(|| actor.clone()),
            actor,
            opt_actor,
            opt_q,
            log_alpha: s.init_alpha.ln() as f32,
            opt_alpha: BlockAdam::new(1, s.adam_eps, 0.0),
            target_entropy: s.target_entropy.unwrap_or(-(da as f64)),
            envs,
            eval_envs,
            normalizer,
            replay,
            obs: Vec::new(),
            history,
            features,
            model,
            explore: RandomState::new(derive_seed(cfg.seed, "sac-explore", 0)),
            noise: RandomState::new(derive_seed(cfg.seed, "sac-noise", 0)),
            sample: RandomState::new(derive_seed(cfg.seed, "sac-replay", 0)),
            ep_return: vec![0.0; s.n_envs],
            ep_len: vec![0; s.n_envs],
            steps: 0,
            transitions: 0,
            iterations: 0,
            gradient_steps: 0,
            obs_dim: ds,
            act_dim: da,
            feat_dim: f,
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

    /// The current training observations (raw).
    pub fn current_obs(&self) -> &[f64] {
        &self.obs
    }

    fn normalise(&self, raw: &[f64]) -> Vec<f32> {
        let mut x = raw.to_vec();
        if self.cfg.sac.obs_norm {
            for row in x.chunks_mut(self.obs_dim) {
                self.normalizer.normalize(row);
            }
        }
        x.into_iter().map(|v| v as f32).collect()
    }

    fn normalise_f32(&self, raw: &[f32]) -> Vec<f32> {
        if !self.cfg.sac.obs_norm {
            return raw.to_vec();
        }
        let x: Vec<f64> = raw.iter().map(|&v| v as f64).collect();
        self.normalise(&x)
    }

    fn observe(&mut self, raw: &[f64]) {
        if self.cfg.sac.obs_norm && !self.cfg.finetune.freeze_normalizer {
            for row in raw.chunks(self.obs_dim) {
                self.normalizer.update(row);
            }
        }
    }

    /// Features of the windows of `history` ending in the normalised states `norm` (empty for the MLP actor).
    fn features_of(&mut self, norm: &[f32], history: Option<&History>) -> Vec<f32> {
        let (Some(x), Some(h)) = (self.features.as_mut(), history) else {
            return Vec::new();
        };
        let mut w = WindowBatchHost::new(h.horizon, self.obs_dim, self.act_dim);
        for (e, row) in norm.chunks(self.obs_dim).enumerate() {
            h.write(e, row, &mut w);
        }
        x.of(&w, &self.cfg.sac.features)
    }

    /// The actor's input rows from features `feat` and normalised states `norm`: `[feat, norm]`, or the features
    /// alone with `sac.actor_obs = false`.
    fn actor_input(&self, feat: &[f32], norm: &[f32]) -> Vec<f32> {
        if self.cfg.sac.actor_obs {
            concat_rows(feat, self.feat_dim, norm, self.obs_dim)
        } else {
            feat.to_vec()
        }
    }

    /// The critics' state part's width: the normalised state, after the features with `sac.critic_features`.
    pub fn critic_state_dim(&self) -> usize {
        self.obs_dim
            + if self.cfg.sac.critic_features {
                self.feat_dim
            } else {
                0
            }
    }

    fn env_action(&self, a: &[f32]) -> Vec<f64> {
        crate::policy::to_bounds(a, &self.low, &self.high)
    }

    fn normals(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.noise.normal() as f32).collect()
    }

    /// One vector step of collection (and its gradient steps once learning has started); returns the episodes that
    /// ended as (return, length) and the update info of the gradient steps.
    fn collect_step(&mut self, finished: &mut Vec<(f64, usize)>) -> Result<Vec<f32>, AgentError> {
        let (n, ds, da, f) = (
            self.cfg.sac.n_envs,
            self.obs_dim,
            self.act_dim,
            self.feat_dim,
        );
        if self.obs.is_empty() {
            let (obs, _) = self.envs.reset()?;
            self.observe(&obs);
            self.obs = obs;
            if let Some(h) = &mut self.history {
                (0..n).for_each(|e| h.reset(e));
            }
        }
        let norm = self.normalise(&self.obs);
        let history = self.history.take();
        let feat = self.features_of(&norm, history.as_ref());
        self.history = history;
        let actions: Vec<f32> = if self.transitions < self.cfg.sac.learning_starts {
            (0..n * da)
                .map(|_| self.explore.uniform(-1.0, 1.0) as f32)
                .collect()
        } else {
            let x = self.actor_input(&feat, &norm);
            let out = self.actor.output(&x);
            if self.cfg.is_ddpg() {
                let sd = self.cfg.sac.action_noise.unwrap_or(DDPG_NOISE) as f32;
                let eps = self.normals(n * da);
                out.iter()
                    .zip(&eps)
                    .map(|(o, e)| (o.tanh() + sd * e).clamp(-1.0, 1.0))
                    .collect()
            } else {
                let eps = self.normals(n * da);
                squash(&out, Some(&eps), da, self.bounds()).actions
            }
        };
        let applied = self.env_action(&actions);
        let step = self.envs.step(&applied)?;
        let mut next_raw = step.obs.clone();
        for e in 0..n {
            if let Some(fo) = &step.final_obs[e] {
                next_raw[e * ds..(e + 1) * ds].copy_from_slice(fo);
            }
        }
        let next_norm = self.normalise(&next_raw);
        if let Some(h) = &mut self.history {
            for e in 0..n {
                let a: Vec<f32> = applied[e * da..(e + 1) * da]
                    .iter()
                    .map(|&v| v as f32)
                    .collect();
                h.push(e, &norm[e * ds..(e + 1) * ds], &a);
            }
        }
        let history = self.history.take();
        let next_feat = self.features_of(&next_norm, history.as_ref());
        self.history = history;
        let r = self.cfg.env.action_repeat.max(1);
        for e in 0..n {
            let obs32: Vec<f32> = self.obs[e * ds..(e + 1) * ds]
                .iter()
                .map(|&v| v as f32)
                .collect();
            let next32: Vec<f32> = next_raw[e * ds..(e + 1) * ds]
                .iter()
                .map(|&v| v as f32)
                .collect();
            self.replay.push(
                &obs32,
                &actions[e * da..(e + 1) * da],
                step.reward[e] as f32,
                step.terminated[e],
                &next32,
                &feat[e * f..(e + 1) * f],
                &next_feat[e * f..(e + 1) * f],
                if self.ep_len[e] == 0 { 0 } else { n },
            );
            self.ep_return[e] += step.reward[e];
            self.ep_len[e] += r;
            if step.terminated[e] || step.truncated[e] {
                finished.push((self.ep_return[e], self.ep_len[e]));
                self.ep_return[e] = 0.0;
                self.ep_len[e] = 0;
                if let Some(h) = &mut self.history {
                    h.reset(e);
                }
            }
        }
        self.observe(&step.obs);
        self.obs = step.obs;
        self.transitions += n;
        self.steps += n * r;
        Ok(actions)
    }

    /// Fills the replay buffer with `data`'s transitions (stage 1's, `finetune.replay_init`), every one's reward
    /// relabelled by this run's task from its reward inputs ([`bsp_data::Episode::relabel`]: the env's own reward
    /// on that state, to the bit), terminal only where an episode terminated (dead-end and time-limit truncations
    /// and round cuts are bootstrapped, as in the env's own transitions); the observation normaliser (when it
    /// updates) first takes every observation of the data, and the DPT features come from each episode's own
    /// history, as during collection. The capacity grows by the data's transitions (up to `sac.buffer_size`).
    /// Returns the transitions added. Call it on a new agent, before the first step.
    pub fn prefill(&mut self, data: &bsp_data::Dataset) -> Result<usize, AgentError> {
        let task: bsp_env::TaskId = self.cfg.env.task.parse()?;
        let (ds, da, f) = (self.obs_dim, self.act_dim, self.feat_dim);
        if self.transitions > 0 || self.replay.len > 0 {
            return Err(AgentError::Config(
                "finetune.replay_init: the replay buffer is filled before the first step only"
                    .into(),
            ));
        }
        if data.meta.obs_dim != ds || data.meta.act_dim != da {
            return Err(AgentError::Config(format!(
                "finetune.replay_init: the data's observations and actions are {} and {} wide, this task's {ds} \
                 and {da}: give a pretraining run of {}'s body",
                data.meta.obs_dim,
                data.meta.act_dim,
                task.body()
            )));
        }
        let n: usize = data.episodes.iter().map(|e| e.steps()).sum();
        self.replay.cap = self
            .cfg
            .sac
            .buffer_size
            .min(self.cfg.transitions() + n)
            .max(self.replay.cap);
        let mut rewards = Vec::with_capacity(data.episodes.len());
        for e in &data.episodes {
            if e.task.body() != task.body() {
                return Err(AgentError::Config(format!(
                    "finetune.replay_init: the data hold a {} episode, this run's task is {task}",
                    e.task
                )));
            }
            rewards.push(e.relabel(task)?);
        }
        for e in &data.episodes {
            for t in 0..=e.steps() {
                let o: Vec<f64> = e.obs_at(t).iter().map(|&v| v as f64).collect();
                self.observe(&o);
            }
        }
        for (e, r) in data.episodes.iter().zip(&rewards) {
            let steps = e.steps();
            let norm = self.normalise_f32(&e.obs);
            // Features of every state s_0..s_T under the episode's own history (none for the MLP actor).
            let mut feats = Vec::new();
            if let Some(x) = self.features.as_mut() {
                let mut h = History::new(1, x.horizon, ds, da);
                let mut w = WindowBatchHost::new(x.horizon, ds, da);
                for t in 0..=steps {
                    h.write(0, &norm[t * ds..(t + 1) * ds], &mut w);
                    if t < steps {
                        h.push(0, &norm[t * ds..(t + 1) * ds], e.action_at(t));
                    }
                    if w.batch == 256 || t == steps {
                        feats.extend(x.of(&w, &self.cfg.sac.features));
                        w = WindowBatchHost::new(x.horizon, ds, da);
                    }
                }
            }
            for t in 0..steps {
                let a = crate::policy::from_bounds(e.action_at(t), &self.low, &self.high);
                let terminal = t + 1 == steps && e.end == Some(bsp_env::EndReason::Terminated);
                self.replay.push(
                    e.obs_at(t),
                    &a,
                    r[t] as f32,
                    terminal,
                    e.obs_at(t + 1),
                    &feats[t * f..(t + 1) * f],
                    &feats[(t + 1) * f..(t + 2) * f],
                    usize::from(t > 0),
                );
            }
        }
        Ok(n)
    }

    /// A batch of `idx` from the replay buffer, observations normalised with the current statistics.
    pub fn batch(&self, idx: &[usize]) -> Batch {
        self.batch_from(&self.replay, idx)
    }

    /// A batch of `idx` from `rb` (the replay, or the body model's imagined pool).
    pub fn batch_from(&self, rb: &Replay, idx: &[usize]) -> Batch {
        let (ds, da, f) = (self.obs_dim, self.act_dim, self.feat_dim);
        let rows = |v: &[f32], w: usize| -> Vec<f32> {
            idx.iter()
                .flat_map(|&i| v[i * w..(i + 1) * w].iter().copied())
                .collect()
        };
        let obs = self.normalise_f32(&rows(&rb.obs, ds));
        let next_obs = self.normalise_f32(&rows(&rb.next_obs, ds));
        let feat = rows(&rb.feat, f);
        let next_feat = rows(&rb.next_feat, f);
        let critic = |feat: &[f32], obs: Vec<f32>| {
            if self.cfg.sac.critic_features {
                concat_rows(feat, f, &obs, ds)
            } else {
                obs
            }
        };
        Batch {
            actor_in: self.actor_input(&feat, &obs),
            next_actor_in: self.actor_input(&next_feat, &next_obs),
            obs: critic(&feat, obs),
            next_obs: critic(&next_feat, next_obs),
            actions: rows(&rb.actions, da),
            rewards: rows(&rb.rewards, 1),
            terminal: rows(&rb.terminal, 1),
        }
    }

    /// The log-std bounds and clip of the actor (`sac.log_std_min`, `_max`, `_clip`).
    pub fn bounds(&self) -> LogStdBounds {
        let s = &self.cfg.sac;
        LogStdBounds {
            min: s.log_std_min,
            max: s.log_std_max,
            clip: s.log_std_clip,
        }
    }

    /// The deterministic action of actor outputs `out`: `tanh` of the mean (SAC's first half of each row; DDPG's
    /// whole row).
    pub fn mean_action(&self, out: &[f32]) -> Vec<f32> {
        if self.cfg.is_ddpg() {
            out.iter().map(|v| v.tanh()).collect()
        } else {
            squash(out, None, self.act_dim, self.bounds()).actions
        }
    }

    /// The current temperature.
    pub fn alpha(&self) -> f64 {
        (self.log_alpha as f64).exp()
    }

    /// The bootstrap targets `r + gamma (1 - terminal) (min_i Q'_i(s', a') - alpha log pi(a'|s'))` of a batch whose
    /// next actions and log-probs are given.
    pub fn targets(
        &self,
        b: &Batch,
        next_actions: &[f32],
        next_log_prob: &[f32],
        alpha: f32,
    ) -> Vec<f32> {
        let (ds, da) = (self.critic_state_dim(), self.act_dim);
        let xn = concat_rows(&b.next_obs, ds, next_actions, da);
        let par = self.cfg.sac.threads > 1;
        let (t0, t1) = (&self.q_target[0], &self.q_target[1]);
        let (q1, q2) = both(par, || t0.output(&xn), || t1.output(&xn));
        let g = self.cfg.sac.gamma as f32;
        (0..b.rewards.len())
            .map(|i| {
                let v = q1[i].min(q2[i]) - alpha * next_log_prob[i];
                b.rewards[i] + (1.0 - b.terminal[i]) * g * v
            })
            .collect()
    }

    /// One gradient step on `b` with the noise `eps` (`[B, A]` for the current states) and `eps_next` (the next).
    pub fn update_on(
        &mut self,
        b: &Batch,
        eps: &[f32],
        eps_next: &[f32],
    ) -> Result<StepInfo, AgentError> {
        let (ds, da) = (self.critic_state_dim(), self.act_dim);
        let bsz = b.rewards.len();
        let s = self.cfg.sac.clone();
        let lim = self.bounds();
        let par = s.threads > 1;
        let actor = &self.actor;
        let ((acts_pi, pi), nxt) = both(
            par,
            || {
                let mut a = Acts::default();
                actor.forward(&b.actor_in, &mut a);
                let sq = squash(&a.out, Some(eps), da, lim);
                (a, sq)
            },
            || squash(&actor.output(&b.next_actor_in), Some(eps_next), da, lim),
        );
        // Temperature: the loss -log_alpha (log pi + target) has gradient -mean(log pi + target); alpha itself is the
        // value before this step (SB3).
        let alpha = self.log_alpha.exp();
        let mean_lp = pi.log_prob.iter().map(|&v| v as f64).sum::<f64>() / bsz as f64;
        let g_alpha = -(mean_lp + self.target_entropy) as f32;
        let alpha_loss = -(self.log_alpha as f64) * (mean_lp + self.target_entropy);
        let mut la = [self.log_alpha];
        self.opt_alpha.step(&mut la, &[g_alpha], s.alpha_lr, None);
        self.log_alpha = la[0];
        let y = self.targets(b, &nxt.actions, &nxt.log_prob, alpha);
        // Critics: 0.5 * sum_i mean((Q_i - y)^2), each stepped on its own thread, then Q_i(s, a_pi) kept for the
        // actor's backward.
        let xq = concat_rows(&b.obs, ds, &b.actions, da);
        let xpi = concat_rows(&b.obs, ds, &pi.actions, da);
        let critic_lr = s.critic_lr;
        let step_critic = |q: &mut Net, opt: &mut BlockAdam| {
            let mut a = Acts::default();
            q.forward(&xq, &mut a);
            let dq: Vec<f32> = a
                .out
                .iter()
                .zip(&y)
                .map(|(&q, &t)| (q - t) / bsz as f32)
                .collect();
            let loss: f64 = a
                .out
                .iter()
                .zip(&y)
                .map(|(&q, &t)| ((q - t) as f64).powi(2))
                .sum::<f64>()
                / bsz as f64
                * 0.5;
            let qm = a.out.iter().map(|&v| v as f64).sum::<f64>() / bsz as f64;
            let mut g = vec![0.0f32; q.params.len()];
            q.backward(&xq, &a, &dq, Some(&mut g), false);
            opt.step(&mut q.params, &g, critic_lr, None);
            let mut api = Acts::default();
            q.forward(&xpi, &mut api);
            (loss, qm, api)
        };
        let [q1, q2] = &mut self.q;
        let [o1, o2] = &mut self.opt_q;
        let ((l1, m1, a1), (l2, m2, a2)) =
            both(par, || step_critic(q1, o1), || step_critic(q2, o2));
        let (actor_loss, ga) = self.actor_grad(b, &acts_pi, &pi, eps, alpha, [&a1, &a2]);
        let actor_grad_norm = l2_norm(&ga);
        let mean_action: Vec<f32> = acts_pi
            .out
            .chunks_exact(2 * da)
            .flat_map(|row| row[..da].iter().map(|v| v.tanh()))
            .collect();
        self.opt_actor
            .step(&mut self.actor.params, &ga, s.actor_lr, None);
        for i in 0..2 {
            self.q_target[i].polyak_from(&self.q[i], s.tau);
        }
        self.gradient_steps += 1;
        let info = StepInfo {
            critic_loss: l1 + l2,
            actor_loss,
            alpha: alpha as f64,
            alpha_loss,
            q_mean: 0.5 * (m1 + m2),
            entropy: -mean_lp,
            log_std_mean: pi.log_std_mean,
            action_saturation: saturation(&mean_action),
            actor_grad_norm,
        };
        if !(info.critic_loss.is_finite() && info.actor_loss.is_finite() && info.alpha.is_finite())
        {
            return Err(AgentError::NonFinite(format!(
                "loss: gradient step {} gave critic loss {}, actor loss {}, alpha {}",
                self.gradient_steps, info.critic_loss, info.actor_loss, info.alpha
            )));
        }
        Ok(info)
    }

    /// The actor loss `mean(alpha log pi(a|s) - min_i Q_i(s, a))` at the sampled actions `pi` (from the actor's
    /// forward `acts` on `b.actor_in` with noise `eps`) and its gradient with respect to the actor's parameters,
    /// given both critics' forward passes `q_acts` on `[b.obs, pi.actions]`. The minimum's gradient flows into the
    /// critic that gave it (the first on ties); the Gaussian part of the log-prob has gradient -1 with respect to
    /// each log-std and none with respect to the mean (reparameterised), the tanh correction
    /// `-log(1 - a^2 + 1e-6)` its own; a clamped log-std passes no gradient.
    pub fn actor_grad(
        &self,
        b: &Batch,
        acts: &Acts,
        pi: &Squashed,
        eps: &[f32],
        alpha: f32,
        q_acts: [&Acts; 2],
    ) -> (f64, Vec<f32>) {
        let (ds, da) = (self.critic_state_dim(), self.act_dim);
        let bsz = b.rewards.len();
        let [a1, a2] = q_acts;
        let pick1: Vec<bool> = a1.out.iter().zip(&a2.out).map(|(x, y)| x <= y).collect();
        let d1: Vec<f32> = pick1
            .iter()
            .map(|&p| if p { -1.0 / bsz as f32 } else { 0.0 })
            .collect();
        let d2: Vec<f32> = pick1
            .iter()
            .map(|&p| if p { 0.0 } else { -1.0 / bsz as f32 })
            .collect();
        let min_q: Vec<f32> = a1.out.iter().zip(&a2.out).map(|(x, y)| x.min(*y)).collect();
        let loss = (0..bsz)
            .map(|i| (alpha * pi.log_prob[i] - min_q[i]) as f64)
            .sum::<f64>()
            / bsz as f64;
        let xpi = concat_rows(&b.obs, ds, &pi.actions, da);
        let (q1, q2) = (&self.q[0], &self.q[1]);
        let (g1, g2) = both(
            self.cfg.sac.threads > 1,
            || {
                q1.backward(&xpi, a1, &d1, None, true)
                    .expect("input gradient")
            },
            || {
                q2.backward(&xpi, a2, &d2, None, true)
                    .expect("input gradient")
            },
        );
        let w = ds + da;
        let k = alpha / bsz as f32;
        let mut dout = vec![0.0f32; bsz * 2 * da];
        for r in 0..bsz {
            for j in 0..da {
                let i = r * da + j;
                let a = pi.actions[i];
                let ga = g1[r * w + ds + j] + g2[r * w + ds + j];
                let one = 1.0 - a * a;
                let du = ga * one + k * 2.0 * a * one / (one + SQUASH_EPS);
                dout[r * 2 * da + j] = du;
                dout[r * 2 * da + da + j] = if pi.clamped[i] {
                    0.0
                } else {
                    (du * pi.std[i] * eps[i] - k) * pi.dls[i]
                };
            }
        }
        let mut g = vec![0.0f32; self.actor.params.len()];
        self.actor
            .backward(&b.actor_in, acts, &dout, Some(&mut g), false);
        (loss, g)
    }

    /// One DDPG gradient step on `b` (`algo = "ddpg"`; see [`SacAlgo::Ddpg`]): the critic on the target
    /// `r + gamma (1 - terminal) Q'(s', tanh(mu'(s')))`, then the actor on `-mean Q(s, tanh(mu(s)))` through the
    /// updated critic, then the target critic and actor by `tau`.
    pub fn update_ddpg(&mut self, b: &Batch) -> Result<StepInfo, AgentError> {
        let (ds, da) = (self.critic_state_dim(), self.act_dim);
        let bsz = b.rewards.len();
        let s = self.cfg.sac.clone();
        let target = self
            .actor_target
            .as_ref()
            .expect("a DDPG agent has a target actor");
        let next_a: Vec<f32> = target
            .output(&b.next_actor_in)
            .iter()
            .map(|v| v.tanh())
            .collect();
        let qn = self.q_target[0].output(&concat_rows(&b.next_obs, ds, &next_a, da));
        let g = s.gamma as f32;
        let y: Vec<f32> = (0..bsz)
            .map(|i| b.rewards[i] + (1.0 - b.terminal[i]) * g * qn[i])
            .collect();
        // The critic: mean((Q - y)^2) (SB3's F.mse_loss).
        let xq = concat_rows(&b.obs, ds, &b.actions, da);
        let mut a = Acts::default();
        self.q[0].forward(&xq, &mut a);
        let dq: Vec<f32> = a
            .out
            .iter()
            .zip(&y)
            .map(|(&q, &t)| 2.0 * (q - t) / bsz as f32)
            .collect();
        let critic_loss = a
            .out
            .iter()
            .zip(&y)
            .map(|(&q, &t)| ((q - t) as f64).powi(2))
            .sum::<f64>()
            / bsz as f64;
        let q_mean = a.out.iter().map(|&v| v as f64).sum::<f64>() / bsz as f64;
        let mut gq = vec![0.0f32; self.q[0].params.len()];
        self.q[0].backward(&xq, &a, &dq, Some(&mut gq), false);
        self.opt_q[0].step(&mut self.q[0].params, &gq, s.critic_lr, None);
        // The actor through the updated critic.
        let (actor_loss, ga, mu) = self.ddpg_actor_grad(b);
        let actor_grad_norm = l2_norm(&ga);
        self.opt_actor
            .step(&mut self.actor.params, &ga, s.actor_lr, None);
        self.q_target[0].polyak_from(&self.q[0], s.tau);
        if let Some(t) = &mut self.actor_target {
            t.polyak_from(&self.actor, s.tau);
        }
        self.gradient_steps += 1;
        let info = StepInfo {
            critic_loss,
            actor_loss,
            q_mean,
            action_saturation: saturation(&mu),
            actor_grad_norm,
            ..StepInfo::default()
        };
        if !(critic_loss.is_finite() && actor_loss.is_finite()) {
            return Err(AgentError::NonFinite(format!(
                "loss: DDPG gradient step {} gave critic loss {critic_loss}, actor loss {actor_loss}",
                self.gradient_steps
            )));
        }
        Ok(info)
    }

    /// DDPG's actor loss `-mean Q_0(s, tanh(mu(s)))` on `b`, its gradient in the actor's parameters, and the
    /// actions `tanh(mu(s))`.
    pub fn ddpg_actor_grad(&self, b: &Batch) -> (f64, Vec<f32>, Vec<f32>) {
        let (ds, da) = (self.critic_state_dim(), self.act_dim);
        let bsz = b.rewards.len();
        let mut acts = Acts::default();
        self.actor.forward(&b.actor_in, &mut acts);
        let mu: Vec<f32> = acts.out.iter().map(|v| v.tanh()).collect();
        let xpi = concat_rows(&b.obs, ds, &mu, da);
        let mut aq = Acts::default();
        self.q[0].forward(&xpi, &mut aq);
        let loss = -aq.out.iter().map(|&v| v as f64).sum::<f64>() / bsz as f64;
        let dy = vec![-1.0 / bsz as f32; bsz];
        let gx = self.q[0]
            .backward(&xpi, &aq, &dy, None, true)
            .expect("input gradient");
        let w = ds + da;
        let mut dout = vec![0.0f32; bsz * da];
        for r in 0..bsz {
            for j in 0..da {
                let m = mu[r * da + j];
                dout[r * da + j] = gx[r * w + ds + j] * (1.0 - m * m);
            }
        }
        let mut g = vec![0.0f32; self.actor.params.len()];
        self.actor
            .backward(&b.actor_in, &acts, &dout, Some(&mut g), false);
        (loss, g, mu)
    }

    /// A generation of the body model's imagined rollouts when one is due ([`crate::model::BodyModel::generate`],
    /// under the current policy); nothing without a model.
    pub fn imagine(&mut self) -> Result<(), AgentError> {
        if !self.model.as_ref().is_some_and(|m| m.due(self.transitions)) {
            return Ok(());
        }
        let mut m = self.model.take().expect("model");
        let (da, lim) = (self.act_dim, self.bounds());
        let norm = |raw: &[f32]| self.normalise_f32(raw);
        let policy =
            |x: &[f32], eps: &[f32]| squash(&self.actor.output(x), Some(eps), da, lim).actions;
        let done = m.generate(&self.replay, self.transitions, &norm, &policy);
        self.model = Some(m);
        done
    }

    /// One gradient step on a batch sampled from the replay buffer.
    pub fn update(&mut self) -> Result<StepInfo, AgentError> {
        let bsz = self.cfg.sac.batch_size;
        let b = self.sample_batch();
        if self.cfg.is_ddpg() {
            return self.update_ddpg(&b);
        }
        let da = self.act_dim;
        let eps = self.normals(bsz * da);
        let eps_next = self.normals(bsz * da);
        self.update_on(&b, &eps, &eps_next)
    }

    /// The batch of the next gradient step: `sac.batch_size` rows from the replay, or with a body model whose pool
    /// holds any, `round(model_ratio B)` of them from the pool after the rest from the replay.
    pub fn sample_batch(&mut self) -> Batch {
        let bsz = self.cfg.sac.batch_size;
        // With a body model, round(model_ratio B) rows come from its imagined pool (once it holds any).
        let imagined = match &self.model {
            Some(m) if m.pool.len > 0 => ((m.set.ratio * bsz as f64).round() as usize).min(bsz),
            _ => 0,
        };
        let idx = self.replay.sample(bsz - imagined, &mut self.sample);
        let mut b = self.batch(&idx);
        if let Some(m) = self.model.as_mut().filter(|_| imagined > 0) {
            let idx = m.pool.sample(imagined, &mut m.rng);
            let m = self.model.as_ref().expect("model");
            b.extend(self.batch_from(&m.pool, &idx));
        }
        b
    }

    /// One logged iteration: `sac.log_every` transitions, each followed by `sac.utd` gradient steps once more than
    /// `sac.learning_starts` transitions are stored (SB3's `num_timesteps > learning_starts`).
    pub fn iterate(&mut self) -> Result<SacStats, AgentError> {
        let start = Instant::now();
        let s = self.cfg.sac.clone();
        let per = s.n_envs * s.utd;
        let mut finished = Vec::new();
        let mut infos: Vec<StepInfo> = Vec::new();
        let mut update_seconds = 0.0;
        let steps0 = self.steps;
        let end = self.transitions + s.log_every;
        let total = self.cfg.transitions();
        while self.transitions < end.min(total) {
            self.collect_step(&mut finished)?;
            if self.transitions > s.learning_starts {
                let t = Instant::now();
                self.imagine()?;
                for _ in 0..per {
                    infos.push(self.update()?);
                }
                update_seconds += t.elapsed().as_secs_f64();
            }
        }
        self.iterations += 1;
        let mean = |f: fn(&StepInfo) -> f64| {
            if infos.is_empty() {
                0.0
            } else {
                infos.iter().map(f).sum::<f64>() / infos.len() as f64
            }
        };
        let elapsed = start.elapsed().as_secs_f64();
        let k = finished.len();
        // The body model's last generation's measures, once it has run one.
        let measured = self
            .model
            .as_ref()
            .filter(|m| m.generations > 0)
            .map(|m| m.stats);
        Ok(SacStats {
            update: self.iterations,
            step: self.steps,
            gradient_steps: self.gradient_steps,
            episodic_return: (k > 0).then(|| finished.iter().map(|e| e.0).sum::<f64>() / k as f64),
            episodic_length: (k > 0)
                .then(|| finished.iter().map(|e| e.1 as f64).sum::<f64>() / k as f64),
            episodes: k,
            sps: (self.steps - steps0) as f64 / elapsed,
            critic_loss: mean(|i| i.critic_loss),
            actor_loss: mean(|i| i.actor_loss),
            alpha: if infos.is_empty() {
                self.alpha()
            } else {
                mean(|i| i.alpha)
            },
            alpha_loss: mean(|i| i.alpha_loss),
            q_mean: mean(|i| i.q_mean),
            entropy: mean(|i| i.entropy),
            log_std_mean: mean(|i| i.log_std_mean),
            action_saturation: mean(|i| i.action_saturation),
            actor_grad_norm: mean(|i| i.actor_grad_norm),
            collect_seconds: elapsed - update_seconds,
            update_seconds,
            model_error_ratio: measured.map(|m| m.error_ratio),
            reward_model_mse: measured.map(|m| m.reward_mse),
            model_dpt_loss: measured.map(|m| m.dpt_loss),
            imagined: self.model.as_ref().map(|m| m.pool.len),
        })
    }

    /// Deterministic evaluation (`tanh` of the mean), one episode per eval env, normaliser frozen.
    pub fn evaluate(&mut self) -> Result<EvalResult, AgentError> {
        let k = self.eval_envs.len();
        let (ds, da) = (self.obs_dim, self.act_dim);
        let mut ev = EvalEpisodes::start(&mut self.eval_envs)?;
        let mut history = self
            .history
            .as_ref()
            .map(|h| History::new(k, h.horizon, ds, da));
        while ev.running() {
            let norm = self.normalise(ev.obs());
            let feat = self.features_of(&norm, history.as_ref());
            let out = self.actor.output(&self.actor_input(&feat, &norm));
            let a = self.mean_action(&out);
            let act = self.env_action(&a);
            if let Some(h) = &mut history {
                push_running(h, &ev, &norm, &act, ds, da);
            }
            ev.step(&mut self.eval_envs, &act)?;
        }
        Ok(ev.finish(self.steps))
    }

    /// A finished run (`bsp train --algo sac`) built from its `checkpoints/final/`: configuration, weights and
    /// normaliser.
    pub fn load_run(run: &Path) -> Result<Self, AgentError> {
        let fin = run.join("checkpoints").join("final");
        let cfg_path = fin.join("config.toml");
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| {
            AgentError::RunDir(format!(
                "{}: cannot read ({e}); is {} a finished SAC run (bsp train --algo sac)?",
                cfg_path.display(),
                run.display()
            ))
        })?;
        if !is_sac(&text) {
            return Err(AgentError::RunDir(format!(
                "{}: not a SAC run's configuration",
                cfg_path.display()
            )));
        }
        let mut sac = Self::new(SacRunConfig::parse(&text, &[])?, None)?;
        sac.load_weights(&fin)?;
        Ok(sac)
    }

    /// `episodes` whole episodes of this agent's MLP policy on its task, as a dataset with every transition's
    /// reward inputs: the env's stream is `("record-env", 0)` of `seed` and, with `stochastic`, the actions are
    /// sampled from the squashed Gaussian on the stream `("record-policy", 0)` (else the mean action). Refuses the
    /// DPT actor (its features need the backbone's history, which this recorder does not keep).
    pub fn record(
        &mut self,
        episodes: usize,
        seed: u64,
        stochastic: bool,
    ) -> Result<bsp_data::Dataset, AgentError> {
        if self.features.is_some() {
            return Err(AgentError::Config(
                "recording a policy needs the MLP actor (actor.kind = \"mlp\"); this run's is the DPT actor".into(),
            ));
        }
        let (body, _) = self.cfg.env.tasks()?;
        let mut env = self.cfg.env.build(
            bsp_env::load_model(body, &bsp_env::model_dir())?,
            derive_seed(seed, "record-env", 0),
        )?;
        let mut noise = RandomState::new(derive_seed(seed, "record-policy", 0));
        let spec = env.spec().clone();
        let policy = if stochastic { "sac" } else { "sac-mean" };
        let meta = bsp_data::record::DatasetMeta::new(&self.cfg.env.task, policy, seed, &spec);
        let mut out = Vec::with_capacity(episodes);
        for _ in 0..episodes {
            let r = env.reset(None)?;
            let mut ep = bsp_data::Episode::new(r.info.task, &r.obs, spec.act_dim);
            let mut obs = r.obs;
            loop {
                let x = self.normalise(&obs);
                let o = self.actor.output(&x);
                let a = if stochastic {
                    let eps: Vec<f32> = (0..self.act_dim).map(|_| noise.normal() as f32).collect();
                    squash(&o, Some(&eps), self.act_dim, self.bounds()).actions
                } else {
                    self.mean_action(&o)
                };
                let act = self.env_action(&a);
                let t = env.step(&act)?;
                ep.push(&act, t.reward, &t.obs);
                ep.push_reward_inputs(&t.reward_inputs);
                if t.done() {
                    ep.end = t.info.end;
                    break;
                }
                obs = t.obs;
            }
            out.push(ep);
        }
        Ok(bsp_data::Dataset::of(meta, out))
    }

    /// The networks by name (SAC: `actor`, `q0`, `q1`, `q0_target`, `q1_target`; DDPG: `actor`, `actor_target`,
    /// `q0`, `q0_target`; their tensors are `<net>.<tensor>`).
    fn nets(&self) -> Vec<(String, &dyn FlatNet)> {
        match &self.actor_target {
            None => vec![
                ("actor".into(), &self.actor as &dyn FlatNet),
                ("q0".into(), &self.q[0]),
                ("q1".into(), &self.q[1]),
                ("q0_target".into(), &self.q_target[0]),
                ("q1_target".into(), &self.q_target[1]),
            ],
            Some(t) => vec![
                ("actor".into(), &self.actor as &dyn FlatNet),
                ("actor_target".into(), t),
                ("q0".into(), &self.q[0]),
                ("q0_target".into(), &self.q_target[0]),
            ],
        }
    }

    /// [`Sac::nets`], mutable, in the same order.
    fn nets_mut(&mut self) -> Vec<(String, &mut dyn FlatNet)> {
        let names: Vec<String> = self.nets().into_iter().map(|(n, _)| n).collect();
        let [q0, q1] = &mut self.q;
        let [t0, t1] = &mut self.q_target;
        let nets: Vec<&mut dyn FlatNet> = match &mut self.actor_target {
            None => vec![&mut self.actor, q0, q1, t0, t1],
            Some(at) => vec![&mut self.actor, at, q0, t0],
        };
        names.into_iter().zip(nets).collect()
    }

    /// The optimisers with moments by name (DDPG trains one critic).
    fn optimisers(&self) -> Vec<(&'static str, &BlockAdam)> {
        let mut v = vec![("actor", &self.opt_actor), ("q0", &self.opt_q[0])];
        if !self.cfg.is_ddpg() {
            v.push(("q1", &self.opt_q[1]));
        }
        v
    }

    fn net_tensors(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        crate::flat::named_tensors(&self.nets())
    }

    /// Weights (`model.safetensors`), normaliser and configuration into `dir`: what `checkpoints/final/` holds.
    pub fn save_weights(&self, dir: &Path) -> Result<(), AgentError> {
        std::fs::create_dir_all(dir).map_err(|e| AgentError::file(dir, e))?;
        crate::flat::save(&dir.join("model.safetensors"), &self.nets())?;
        self.normalizer.save(&dir.join("normalizer.json"))?;
        let c = dir.join("config.toml");
        bsp_core::write_atomic(&c, self.cfg.to_toml().as_bytes())
            .map_err(|e| AgentError::file(&c, e))
    }

    /// Loads what [`Sac::save_weights`] wrote (a run's `checkpoints/final/`): the networks and the normaliser.
    pub fn load_weights(&mut self, dir: &Path) -> Result<(), AgentError> {
        crate::flat::load(&dir.join("model.safetensors"), self.nets_mut())?;
        self.normalizer = ObsNormalizer::load(&dir.join("normalizer.json"), self.obs_dim)?;
        Ok(())
    }

    /// The full state into `dir` (a step checkpoint): weights, normaliser, configuration, Adam moments
    /// (`optim.safetensors`), the replay buffer (`replay.safetensors`) and [`SacState`] (`sac_state.json`).
    pub fn save_state(&self, dir: &Path) -> Result<(), AgentError> {
        self.save_weights(dir)?;
        let mut moments: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
        for (name, opt) in self.optimisers() {
            moments.push((format!("{name}.m"), vec![opt.m.len()], &opt.m));
            moments.push((format!("{name}.v"), vec![opt.v.len()], &opt.v));
        }
        bsp_nn::checkpoint::save_f32(&dir.join("optim.safetensors"), &moments)
            .map_err(bsp_nn::NnError::from)?;
        bsp_nn::checkpoint::save_f32(&dir.join("replay.safetensors"), &self.replay.tensors())
            .map_err(bsp_nn::NnError::from)?;
        if let Some(m) = &self.model {
            bsp_nn::checkpoint::save_f32(&dir.join("body_model.safetensors"), &m.tensors())
                .map_err(bsp_nn::NnError::from)?;
        }
        let state = SacState {
            steps: self.steps,
            transitions: self.transitions,
            iterations: self.iterations,
            gradient_steps: self.gradient_steps,
            log_alpha: self.log_alpha,
            alpha_adam: (
                self.opt_alpha.m[0],
                self.opt_alpha.v[0],
                self.opt_alpha.steps,
            ),
            adam_steps: [
                self.opt_actor.steps,
                self.opt_q[0].steps,
                self.opt_q[1].steps,
            ],
            replay: (self.replay.pos, self.replay.len),
            obs: self.obs.clone(),
            ep_return: self.ep_return.clone(),
            ep_len: self.ep_len.clone(),
            explore: self.explore.clone(),
            noise: self.noise.clone(),
            sample: self.sample.clone(),
            history: self.history.as_ref().map(History::pairs),
            model: self.model.as_ref().map(crate::model::BodyModel::state),
            envs: self.envs.snapshot()?,
            eval_envs: self.eval_envs.snapshot()?,
        };
        let p = dir.join("sac_state.json");
        bsp_core::write_atomic(&p, &serde_json::to_vec(&state).expect("serialises"))
            .map_err(|e| AgentError::file(&p, e))
    }

    /// Puts back the state [`Sac::save_state`] wrote into `dir` (this agent built from the run's configuration).
    pub fn load_state(&mut self, dir: &Path) -> Result<(), AgentError> {
        self.load_weights(dir)?;
        let p = dir.join("sac_state.json");
        let text = std::fs::read_to_string(&p)
            .map_err(|e| AgentError::file(&p, format!("cannot read: {e}")))?;
        let st: SacState = serde_json::from_str(&text).map_err(|e| {
            AgentError::file(
                &p,
                format!("corrupt checkpoint file ({e}); resume from the other kept checkpoint"),
            )
        })?;
        let expect: Vec<(String, Vec<usize>)> = self
            .optimisers()
            .into_iter()
            .flat_map(|(n, o)| {
                let s = o.m.len();
                [(format!("{n}.m"), vec![s]), (format!("{n}.v"), vec![s])]
            })
            .collect();
        let m = bsp_nn::checkpoint::load_f32(&dir.join("optim.safetensors"), &expect, true)
            .map_err(bsp_nn::NnError::from)?;
        let mut it = m.into_iter();
        let ddpg = self.cfg.is_ddpg();
        let [oq0, oq1] = &mut self.opt_q;
        let mut opts = vec![&mut self.opt_actor, oq0];
        if !ddpg {
            opts.push(oq1);
        }
        for (opt, steps) in opts.into_iter().zip(st.adam_steps) {
            opt.m = it.next().expect("m");
            opt.v = it.next().expect("v");
            opt.steps = steps;
        }
        // The arrays grow to the capacity, then are overwritten in place: they hold `len` rows.
        if st.replay.1 > self.replay.cap || st.replay.0 >= self.replay.cap {
            return Err(AgentError::file(
                &p,
                "the replay position does not fit sac.buffer_size",
            ));
        }
        let r = bsp_nn::checkpoint::load_f32(
            &dir.join("replay.safetensors"),
            &self.replay.expect(st.replay.1),
            false,
        )
        .map_err(bsp_nn::NnError::from)?;
        let mut it = r.into_iter();
        let rb = &mut self.replay;
        rb.obs = it.next().expect("obs");
        rb.next_obs = it.next().expect("next_obs");
        rb.actions = it.next().expect("actions");
        rb.rewards = it.next().expect("rewards");
        rb.terminal = it.next().expect("terminal");
        if self.feat_dim > 0 {
            rb.feat = it.next().expect("feat");
            rb.next_feat = it.next().expect("next_feat");
        }
        if rb.linked {
            rb.gap = it.next().expect("gap");
        }
        (rb.pos, rb.len) = st.replay;
        self.opt_alpha.m[0] = st.alpha_adam.0;
        self.opt_alpha.v[0] = st.alpha_adam.1;
        self.opt_alpha.steps = st.alpha_adam.2;
        self.log_alpha = st.log_alpha;
        (
            self.steps,
            self.transitions,
            self.iterations,
            self.gradient_steps,
        ) = (st.steps, st.transitions, st.iterations, st.gradient_steps);
        let n = self.cfg.sac.n_envs;
        if !(st.obs.is_empty() || st.obs.len() == n * self.obs_dim)
            || st.ep_return.len() != n
            || st.ep_len.len() != n
        {
            return Err(AgentError::file(
                &p,
                "the state's env count does not match sac.n_envs",
            ));
        }
        self.obs = st.obs;
        self.ep_return = st.ep_return;
        self.ep_len = st.ep_len;
        (self.explore, self.noise, self.sample) = (st.explore, st.noise, st.sample);
        match (&mut self.history, st.history) {
            (Some(h), Some(pairs)) => h.set_pairs(pairs).map_err(|e| {
                AgentError::file(&p, format!("DPT {e} do not match the configuration"))
            })?,
            (None, None) => {}
            _ => {
                return Err(AgentError::file(
                    &p,
                    "the DPT history does not match actor.kind",
                ));
            }
        }
        match (&mut self.model, st.model) {
            (Some(m), Some(ms)) => {
                let file = dir.join("body_model.safetensors");
                let t = bsp_nn::checkpoint::load_f32(&file, &m.expect(ms.pool.1), true)
                    .map_err(bsp_nn::NnError::from)?;
                m.restore(ms, t, &file)?;
            }
            (None, None) => {}
            _ => {
                return Err(AgentError::file(
                    &p,
                    "the checkpoint's body model does not match finetune.model (resume with the run's own \
                     configuration)",
                ));
            }
        }
        self.envs.restore(&st.envs.0, st.envs.1)?;
        self.eval_envs.restore(&st.eval_envs.0, st.eval_envs.1)?;
        Ok(())
    }

    /// Every parameter finite (the divergence guard after an iteration), naming the tensor that is not.
    pub fn check_finite(&self) -> Result<(), AgentError> {
        for (name, shape, v) in self.net_tensors() {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(AgentError::NonFinite(format!(
                    "parameter: tensor `{name}` {shape:?} element {i} is non-finite after gradient step {}",
                    self.gradient_steps
                )));
            }
        }
        if let Some(i) = self.obs.iter().position(|v| !v.is_finite()) {
            return Err(AgentError::NonFinite(format!(
                "observation: env {} observation component {} is non-finite",
                i / self.obs_dim,
                i % self.obs_dim
            )));
        }
        Ok(())
    }
}
