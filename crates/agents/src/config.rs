//! The configuration of a PPO run (`bsp train`): TOML with every section optional, unknown keys refused, and
//! `--set section.key=value` overrides applied before validation.
use crate::burn_nets::Activation;
use crate::error::AgentError;
use crate::policy::LogStdBounds;
use bsp_env::wrappers::EnvConfig;
use bsp_nn::{DptConfig, Pooling};

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// The root seed: every random stream of the run derives from it.
    #[serde(default)]
    pub seed: u64,
    /// Environment control steps (summed over the parallel envs).
    pub total_steps: usize,
    #[serde(default)]
    pub env: EnvConfig,
    #[serde(default)]
    pub ppo: PpoConfig,
    #[serde(default)]
    pub actor: ActorConfig,
    #[serde(default)]
    pub critic: MlpConfig,
    #[serde(default)]
    pub eval: EvalConfig,
    /// Stage 2: where the DPT actor's backbone comes from and how it is trained (spec 3.3).
    #[serde(default)]
    pub finetune: FinetuneConfig,
}

/// The `[finetune]` section: only for the DPT actor.
#[derive(Clone, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FinetuneConfig {
    /// A pretraining run directory whose `dpt/` (backbone and observation normaliser) is loaded, or "random" for
    /// a fresh backbone from the run's seed stream; unset: plain training (`bsp train`).
    pub init: Option<String>,
    /// PPO updates at the start during which the backbone gets no gradient step (its Adam moments untouched).
    pub freeze_backbone_updates: usize,
    /// Learning rate of the backbone (None: `ppo.lr`, like the heads).
    pub backbone_lr: Option<f64>,
    /// Keep the observation normaliser at its loaded statistics instead of updating it with the task's
    /// observations.
    pub freeze_normalizer: bool,
    /// Where the observation normaliser starts: unset, from the pretraining run `init` names (a fresh one for
    /// `init = "random"`); "fresh" for fresh statistics whatever the init; or a pretraining run directory whose
    /// `dpt/normalizer.json` to start from (the random-init arm with a pretraining's normaliser).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub normalizer: Option<String>,
    /// SAC only: the replay buffer starts filled with a pretraining run's stage-1 transitions, relabelled by this
    /// run's task reward (from the reward inputs stage 1 keeps): "pretraining" for the run `init` names, or a
    /// pretraining run directory (any explorer's, e.g. random actions; the MLP actor too). Unset: empty.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replay_init: Option<String>,
    /// SAC only, with `replay_init`: gradient steps on the filled replay before the first environment step
    /// (offline RL on stage 1's relabelled transitions, as ExORL trains on its exploration data), in SAC's own
    /// update (`sac.batch_size`, its target and temperature updates). Unset: none, learning starts with the
    /// collection as without it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replay_updates: Option<usize>,
    /// SAC only: a pretraining run whose DPT is the body model that imagines part of every batch (model reuse,
    /// [`crate::model`]): "pretraining" for the run `init` names, or a pretraining run directory. Unset: no model.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// The model's weights: "pretrained" (the default, the run's `dpt/`) or "random" (the same architecture and
    /// normaliser, weights fresh from this run's seed: the random-init twin).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_init: Option<String>,
    /// Share of each SAC batch drawn from the imagined transitions (default 0.5).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_ratio: Option<f64>,
    /// Steps of each imagined rollout from a real replay state (k; default 1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_horizon: Option<usize>,
    /// Collected transitions between two generations of imagined rollouts (default 250).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_every: Option<usize>,
    /// Rollouts started per generation (default 5000).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_rollouts: Option<usize>,
    /// Generations the imagined pool keeps (default 4; the oldest is overwritten).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_keep: Option<usize>,
    /// Steps of real history in the model's windows (default 16, stage 1's intrinsic-reward window).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_history: Option<usize>,
    /// Learning rate of the body model's next-state loss on the run's real transitions (AdamW, stage 1's weight
    /// decay); unset: the model stays frozen.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_lr: Option<f64>,
    /// With `model_lr`: DPT updates (64 windows each) per generation (default 25).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_updates: Option<usize>,
}

/// The body model's settings (`finetune.model*`) with their defaults filled in.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelSettings {
    /// The pretraining run directory of the model.
    pub run: String,
    pub random: bool,
    pub ratio: f64,
    pub horizon: usize,
    pub every: usize,
    pub rollouts: usize,
    pub keep: usize,
    pub history: usize,
    pub lr: Option<f64>,
    pub updates: usize,
}

impl FinetuneConfig {
    /// The pretraining run whose transitions fill the replay buffer (`replay_init`), None when it starts empty.
    pub fn replay_run(&self) -> Result<Option<&str>, AgentError> {
        match self.replay_init.as_deref() {
            None => Ok(None),
            Some("pretraining") => self.pretrained().map(Some).ok_or_else(|| {
                AgentError::Config(
                    "finetune.replay_init = \"pretraining\" takes the transitions of the run finetune.init names; \
                     with no pretrained init, name a pretraining run directory instead"
                        .into(),
                )
            }),
            Some(run) => Ok(Some(run)),
        }
    }

    /// The body model's settings (None without `finetune.model`); refuses a `model_*` key without `model` and
    /// out-of-range values, each by name.
    pub fn model_settings(&self) -> Result<Option<ModelSettings>, AgentError> {
        let given = self.model_init.is_some()
            || self.model_ratio.is_some()
            || self.model_horizon.is_some()
            || self.model_every.is_some()
            || self.model_rollouts.is_some()
            || self.model_keep.is_some()
            || self.model_history.is_some()
            || self.model_lr.is_some()
            || self.model_updates.is_some();
        let Some(model) = self.model.as_deref() else {
            if given {
                return Err(AgentError::Config(
                    "finetune.model_* settings need finetune.model (the pretraining run whose DPT is the body model)"
                        .into(),
                ));
            }
            return Ok(None);
        };
        let run = match model {
            "pretraining" => self.pretrained().ok_or_else(|| {
                AgentError::Config(
                    "finetune.model = \"pretraining\" takes the DPT of the run finetune.init names; with no pretrained \
                     init, name a pretraining run directory instead"
                        .into(),
                )
            })?,
            "random" => {
                return Err(AgentError::Config(
                    "finetune.model names the pretraining run of the model's architecture and normaliser; for random \
                     weights add finetune.model_init = \"random\""
                        .into(),
                ));
            }
            run => run,
        };
        let random = match self.model_init.as_deref() {
            None | Some("pretrained") => false,
            Some("random") => true,
            Some(x) => {
                return Err(AgentError::Config(format!(
                    "finetune.model_init must be \"pretrained\" or \"random\", got {x:?}"
                )));
            }
        };
        let ratio = self.model_ratio.unwrap_or(0.5);
        if !(ratio > 0.0 && ratio < 1.0) {
            return Err(AgentError::Config(format!(
                "finetune.model_ratio must be in (0, 1) (the imagined share of each batch), got {ratio}"
            )));
        }
        let set = ModelSettings {
            run: run.to_string(),
            random,
            ratio,
            horizon: self.model_horizon.unwrap_or(1),
            every: self.model_every.unwrap_or(250),
            rollouts: self.model_rollouts.unwrap_or(5000),
            keep: self.model_keep.unwrap_or(4),
            history: self.model_history.unwrap_or(16),
            lr: self.model_lr,
            updates: self.model_updates.unwrap_or(25),
        };
        require_counts(&[
            ("finetune.model_horizon", set.horizon),
            ("finetune.model_every", set.every),
            ("finetune.model_rollouts", set.rollouts),
            ("finetune.model_keep", set.keep),
            ("finetune.model_history", set.history),
            ("finetune.model_updates", set.updates),
        ])?;
        if let Some(lr) = set.lr {
            require_positive(&[("finetune.model_lr", lr)])?;
        } else if self.model_updates.is_some() {
            return Err(AgentError::Config(
                "finetune.model_updates counts the model's training updates: it needs finetune.model_lr".into(),
            ));
        }
        Ok(Some(set))
    }

    /// The pretraining run to load from (None for random or plain training).
    pub fn pretrained(&self) -> Option<&str> {
        self.init.as_deref().filter(|i| *i != "random")
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    Constant,
    /// From `lr` at the start to 0 at `total_steps` (SB3's linear schedule).
    Linear,
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    pub n_envs: usize,
    /// Steps per env per rollout.
    pub n_steps: usize,
    pub epochs: usize,
    pub minibatch_size: usize,
    pub lr: f64,
    pub lr_schedule: Schedule,
    pub gamma: f64,
    pub gae_lambda: f64,
    pub clip_range: f64,
    /// Clip the value prediction around the old one (None: no value clipping, SB3's default).
    pub clip_range_vf: Option<f64>,
    pub vf_coef: f64,
    /// Entropy bonus beta (spec 4.2).
    pub ent_coef: f64,
    /// Smoothness (jerk) penalty lambda (spec 4.2) on consecutive policy means of one episode.
    pub smooth_coef: f64,
    /// Global gradient-norm clip over all parameters.
    pub max_grad_norm: f64,
    /// Stop an update's epochs early once the approximate KL exceeds 1.5 x this (None: never).
    pub target_kl: Option<f64>,
    /// Adam epsilon (SB3's PPO uses 1e-5).
    pub adam_eps: f64,
    pub normalize_advantage: bool,
    /// Welford observation normalisation shared by all envs (spec 4.1), clipped to +-obs_clip.
    pub obs_norm: bool,
    pub obs_clip: f64,
    /// Scale rewards by the running std of the discounted return (SB3's VecNormalize), clipped to +-reward_clip.
    pub reward_norm: bool,
    pub reward_clip: f64,
    /// Initial (clipped) log-std of the policy.
    pub log_std_init: f64,
    /// The tanh soft clip of spec 4.5; None: an unbounded log-std as in SB3.
    pub log_std_bounds: Option<LogStdBounds>,
    /// Worker threads stepping the envs (and, with the host engine, computing each minibatch's two halves).
    pub threads: usize,
    /// How minibatch updates are differentiated: "tensor" (burn's autodiff through the networks; any actor) or
    /// "host" (the MLP actor-critic's forward and backward by hand on gemm kernels: `bsp_agents::ppo_host`). One
    /// loss, `bsp_agents::loss`, computed on the networks' outputs for both; they act alike (batched host copies of
    /// the MLPs). Other summation order in the networks' gradients: runs differ in the last bits, then diverge as RL
    /// runs do. Until issue 41's item 5 the tensor engine had a loss graph and a row-by-row acting loop of its own:
    /// its runs from before it reproduce at the revision they record.
    pub engine: Engine,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Engine {
    #[default]
    Tensor,
    Host,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            n_envs: 16,
            n_steps: 256,
            epochs: 10,
            minibatch_size: 256,
            lr: 3e-4,
            lr_schedule: Schedule::Constant,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            clip_range_vf: None,
            vf_coef: 0.5,
            ent_coef: 0.0,
            smooth_coef: 0.0,
            max_grad_norm: 0.5,
            target_kl: None,
            adam_eps: 1e-5,
            normalize_advantage: true,
            obs_norm: true,
            obs_clip: 10.0,
            reward_norm: true,
            reward_clip: 10.0,
            log_std_init: 0.0,
            log_std_bounds: Some(LogStdBounds {
                min: -5.0,
                max: 2.0,
                clip: crate::policy::Clip::Soft,
            }),
            threads: 2,
            engine: Engine::Tensor,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActorKind {
    Mlp,
    Dpt,
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MlpConfig {
    pub hidden: Vec<usize>,
    pub activation: Activation,
}

impl Default for MlpConfig {
    fn default() -> Self {
        Self {
            hidden: vec![64, 64],
            activation: Activation::Tanh,
        }
    }
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    pub kind: ActorKind,
    /// The MLP actor.
    pub mlp: MlpConfig,
    /// The DPT actor.
    pub dpt: DptConfig,
    /// Steps of history the DPT actor sees (H, current step included).
    pub history: usize,
    pub pooling: Pooling,
    /// Scale of the DPT actor's fresh action-head output layer at init (unset: burn's default init); 0.01 starts
    /// the policy means near zero as the MLP actor's orthogonal init with gain 0.01 does.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub head_gain: Option<f64>,
    /// The DPT actor's engine: `burn` (the reference; what a configuration that does not name it gets, so recorded
    /// configurations keep meaning what ran) or `host` (the DPT host engine for acting and for the actor's part of
    /// each update; `ppo.threads` threads). The MLP actor ignores it (`ppo.engine` is its engine).
    pub engine: bsp_nn::Engine,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            kind: ActorKind::Mlp,
            mlp: MlpConfig::default(),
            dpt: DptConfig::default(),
            history: 16,
            pooling: Pooling::Last,
            head_gain: None,
            engine: bsp_nn::Engine::Burn,
        }
    }
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Environment steps between evaluations (0: only at the end).
    pub every: usize,
    /// Deterministic episodes per evaluation, each on its own seeded env.
    pub episodes: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            every: 10_000,
            episodes: 10,
        }
    }
}

crate::config::run_config_file!(RunConfig);

impl RunConfig {
    /// The biggest buffers this configuration allocates (bytes), for [`bsp_core::memory::check_fits`]: the
    /// rollout, and with the DPT actor the rollout's history windows and the attention scores of a training
    /// minibatch (every layer's kept for the backward pass) and of a rollout step.
    pub fn memory_needs(&self) -> Result<Vec<bsp_core::memory::Need>, AgentError> {
        use bsp_core::memory::Need;
        let (body, _) = self.env.tasks()?;
        let ds = self.env.obs_dim()? as f64;
        let da = body.act_dim() as f64;
        let p = &self.ppo;
        let rows = (p.n_envs * p.n_steps) as f64;
        let mut needs = vec![Need {
            what: "the rollout",
            keys: "ppo.n_envs x ppo.n_steps",
            bytes: rows * (ds + 2.0 * da + 8.0) * 4.0,
        }];
        if self.actor.kind == ActorKind::Dpt {
            let h = self.actor.history as f64;
            let (heads, layers) = (self.actor.dpt.heads as f64, self.actor.dpt.layers as f64);
            let tokens = 2.0 * h;
            needs.push(Need {
                what: "the rollout's history windows",
                keys: "actor.history x ppo.n_envs x ppo.n_steps",
                bytes: rows * h * (ds + da + 1.0) * 4.0,
            });
            needs.push(Need {
                what: "the attention scores of a training minibatch",
                keys: "actor.history (squared) x ppo.minibatch_size x actor.dpt.heads x actor.dpt.layers",
                bytes: p.minibatch_size as f64 * heads * layers * tokens * tokens * 4.0 * 2.0,
            });
            needs.push(Need {
                what: "the attention scores of a rollout step",
                keys: "actor.history (squared) x ppo.n_envs x actor.dpt.heads",
                bytes: p.n_envs as f64 * heads * tokens * tokens * 4.0,
            });
        }
        Ok(needs)
    }

    fn check_memory(&self) -> Result<(), AgentError> {
        Ok(bsp_core::memory::check_fits(&self.memory_needs()?, None)?)
    }

    pub fn validate(&self) -> Result<(), AgentError> {
        self.env.validate()?;
        self.check_memory()?;
        let p = &self.ppo;
        require_counts(&[("total_steps", self.total_steps)])?;
        require_counts(&keyed!(
            p,
            "ppo",
            [n_envs, n_steps, epochs, minibatch_size, threads]
        ))?;
        require_counts(&[
            ("eval.episodes", self.eval.episodes),
            ("actor.history", self.actor.history),
        ])?;
        if p.minibatch_size > p.n_envs * p.n_steps {
            return Err(AgentError::Config(format!(
                "ppo.minibatch_size ({}) exceeds the rollout (n_envs x n_steps = {})",
                p.minibatch_size,
                p.n_envs * p.n_steps
            )));
        }
        require_unit(&keyed!(p, "ppo", [gamma, gae_lambda]))?;
        require_positive(&keyed!(
            p,
            "ppo",
            [
                lr,
                clip_range,
                max_grad_norm,
                adam_eps,
                obs_clip,
                reward_clip
            ]
        ))?;
        require_nonnegative(&keyed!(p, "ppo", [vf_coef, ent_coef, smooth_coef]))?;
        for (k, v) in [
            ("ppo.clip_range_vf", p.clip_range_vf),
            ("ppo.target_kl", p.target_kl),
        ] {
            if let Some(v) = v
                && !(v > 0.0 && v.is_finite())
            {
                return Err(AgentError::Config(format!(
                    "{k} must be a positive number when set, got {v}"
                )));
            }
        }
        if let Some(b) = &p.log_std_bounds {
            b.validate()
                .map_err(|e| AgentError::Config(format!("ppo.log_std_bounds: {e}")))?;
            b.inverse(p.log_std_init)
                .map_err(|e| AgentError::Config(format!("ppo.log_std_init: {e}")))?;
        }
        if p.engine == Engine::Host && self.actor.kind != ActorKind::Mlp {
            return Err(AgentError::Config(
                "ppo.engine = \"host\" trains the MLP actor only; the DPT actor needs ppo.engine = \"tensor\" \
                 (--set ppo.engine='\"tensor\"'; the PPO presets use the host engine)"
                    .into(),
            ));
        }
        let f = &self.finetune;
        if (f.init.is_some() || f.freeze_backbone_updates > 0 || f.backbone_lr.is_some())
            && self.actor.kind != ActorKind::Dpt
        {
            return Err(AgentError::Config(
                "the [finetune] section needs the DPT actor (actor.kind = \"dpt\")".into(),
            ));
        }
        if let Some(lr) = f.backbone_lr
            && !(lr >= 0.0 && lr.is_finite())
        {
            return Err(AgentError::Config(format!(
                "finetune.backbone_lr must be >= 0, got {lr}"
            )));
        }
        if f.normalizer.is_some() && !(self.actor.kind == ActorKind::Dpt && p.obs_norm) {
            return Err(AgentError::Config(
                "finetune.normalizer needs the DPT actor and ppo.obs_norm = true".into(),
            ));
        }
        if f.replay_init.is_some() || f.replay_updates.is_some() {
            return Err(AgentError::Config(
                "finetune.replay_init and replay_updates fill and train on an off-policy replay buffer: they are \
                 SAC's (algo = \"sac\"); PPO has none"
                    .into(),
            ));
        }
        if f.model.is_some() || f.model_settings().is_err() {
            return Err(AgentError::Config(
                "finetune.model and finetune.model_* imagine transitions for an off-policy replay: they are SAC's \
                 (algo = \"sac\"); PPO has none"
                    .into(),
            ));
        }
        if let Some(g) = self.actor.head_gain
            && !(g > 0.0 && g.is_finite())
        {
            return Err(AgentError::Config(format!(
                "actor.head_gain must be a positive number, got {g}"
            )));
        }
        if f.freeze_normalizer && !p.obs_norm {
            return Err(AgentError::Config(
                "finetune.freeze_normalizer needs ppo.obs_norm = true".into(),
            ));
        }
        for (k, m) in [("actor.mlp", &self.actor.mlp), ("critic", &self.critic)] {
            if m.hidden.contains(&0) {
                return Err(AgentError::Config(format!(
                    "{k}.hidden: every layer needs at least 1 unit"
                )));
            }
        }
        self.actor
            .dpt
            .validate_arch()
            .map_err(|e| AgentError::Config(e.to_string().replace("model.", "actor.dpt.")))
    }
}

/// `[("prefix.field", value.field), ...]`: the named fields of `value` beside their configuration keys, for the
/// `require_*` checks.
macro_rules! keyed {
    ($v:expr, $prefix:literal, [$($f:ident),* $(,)?]) => {
        [$((concat!($prefix, ".", stringify!($f)), $v.$f)),*]
    };
}
pub(crate) use keyed;

/// A run configuration type's `parse` (TOML text with `key=value` overrides, values parsed as TOML, else taken as
/// strings, `none` unsetting an optional key; then its `validate`) and `to_toml` (the TOML a run directory records).
macro_rules! run_config_file {
    ($cfg:ty) => {
        impl $cfg {
            /// Parses TOML text, applies `key=value` overrides (values parsed as TOML, else taken as strings;
            /// `none` unsets an optional key) and validates the result.
            pub fn parse(text: &str, sets: &[String]) -> Result<Self, AgentError> {
                crate::config::parse_run(text, sets, Self::validate)
            }

            pub fn to_toml(&self) -> String {
                crate::config::run_toml(self)
            }
        }
    };
}
pub(crate) use run_config_file;

/// A run configuration (PPO's, SAC's and DDPG's, TD-MPC2's) from TOML text with `key=value` overrides: parsed,
/// required keys not unset, `validate`d.
pub(crate) fn parse_run<T: serde::de::DeserializeOwned + serde::Serialize>(
    text: &str,
    sets: &[String],
    validate: impl Fn(&T) -> Result<(), AgentError>,
) -> Result<T, AgentError> {
    let cfg: T = parse_with_sets(text, sets)?;
    refuse_required_unsets(&cfg, sets)?;
    validate(&cfg)?;
    Ok(cfg)
}

/// A run configuration as the TOML a run directory records.
pub(crate) fn run_toml(cfg: &impl serde::Serialize) -> String {
    toml::to_string_pretty(cfg).expect("config serialises")
}

/// Parses TOML `text` into `T` after applying `key=value` overrides (values parsed as TOML, else taken as
/// strings; `none` unsets an optional key). Unknown keys are refused by `T`'s `deny_unknown_fields`.
pub fn parse_with_sets<T: serde::de::DeserializeOwned>(
    text: &str,
    sets: &[String],
) -> Result<T, AgentError> {
    let mut root: toml::Table = toml::from_str(text)
        .map_err(|e| AgentError::Config(format!("config is not valid TOML: {e}")))?;
    for set in sets {
        let (key, value) = set
            .split_once('=')
            .ok_or_else(|| AgentError::Config(format!("--set {set:?}: expected key=value")))?;
        let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        let parts: Vec<&str> = key.trim().split('.').collect();
        let mut table = &mut root;
        for part in &parts[..parts.len() - 1] {
            table = table
                .entry(part.to_string())
                .or_insert_with(|| toml::Value::Table(Default::default()))
                .as_table_mut()
                .ok_or_else(|| {
                    AgentError::Config(format!("--set {key}: {part} is not a section"))
                })?;
        }
        // `none` unsets an optional key (e.g. --set ppo.target_kl=none).
        if value.as_str() == Some("none") {
            table.remove(parts[parts.len() - 1]);
        } else {
            table.insert(parts[parts.len() - 1].to_string(), value);
        }
    }
    toml::Value::Table(root)
        .try_into()
        .map_err(|e| AgentError::Config(format!("config: {e}")))
}

/// Refuses `--set KEY=none` for a key that is not optional: `none` removed it and the parsed `cfg` still has it,
/// so it silently fell back to its default (an optional key set to none is absent from the serialised config).
pub fn refuse_required_unsets(
    cfg: &impl serde::Serialize,
    sets: &[String],
) -> Result<(), AgentError> {
    let table = toml::Table::try_from(cfg).expect("config serialises");
    for set in sets {
        let Some((key, value)) = set.split_once('=') else {
            continue;
        };
        if value.trim() != "none" {
            continue;
        }
        let mut at: Option<&toml::Value> = None;
        let mut tab = Some(&table);
        for part in key.trim().split('.') {
            at = tab.and_then(|t| t.get(part));
            tab = at.and_then(|v| v.as_table());
        }
        if at.is_some() {
            return Err(AgentError::Config(format!(
                "--set {set}: {key} is not optional, so `none` cannot unset it (it would silently take its \
                 default); give it a value"
            )));
        }
    }
    Ok(())
}

/// The `algo` key of TOML text (None when the text does not parse or has none): what tells a run's
/// configuration file's algorithm apart ([`crate::sac::is_sac`], [`crate::tdmpc2::is_tdmpc2`]).
pub fn algo_of(text: &str) -> Option<String> {
    toml::from_str::<toml::Table>(text)
        .ok()?
        .get("algo")?
        .as_str()
        .map(str::to_string)
}

/// The first of `counts` that is 0, as a configuration error ("`k` must be at least 1"): the check every
/// algorithm's `validate` makes of its counts.
pub(crate) fn require_counts(counts: &[(&str, usize)]) -> Result<(), AgentError> {
    match counts.iter().find(|(_, v)| *v == 0) {
        Some((k, _)) => Err(AgentError::Config(format!("{k} must be at least 1"))),
        None => Ok(()),
    }
}

/// The first of `values` outside [0, 1].
pub(crate) fn require_unit(values: &[(&str, f64)]) -> Result<(), AgentError> {
    match values.iter().find(|(_, v)| !(0.0..=1.0).contains(v)) {
        Some((k, v)) => Err(AgentError::Config(format!(
            "{k} must be in [0, 1], got {v}"
        ))),
        None => Ok(()),
    }
}

/// The first of `values` that is not a finite positive number.
pub(crate) fn require_positive(values: &[(&str, f64)]) -> Result<(), AgentError> {
    match values.iter().find(|(_, v)| !(*v > 0.0 && v.is_finite())) {
        Some((k, v)) => Err(AgentError::Config(format!(
            "{k} must be a positive number, got {v}"
        ))),
        None => Ok(()),
    }
}

/// The first of `values` that is not a finite number >= 0.
pub(crate) fn require_nonnegative(values: &[(&str, f64)]) -> Result<(), AgentError> {
    match values.iter().find(|(_, v)| !(*v >= 0.0 && v.is_finite())) {
        Some((k, v)) => Err(AgentError::Config(format!("{k} must be >= 0, got {v}"))),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_checks_name_the_first_bad_key_with_its_value() {
        assert!(require_counts(&[("a", 1), ("b", 2)]).is_ok());
        let e = require_counts(&[("a", 1), ("b", 0), ("c", 0)]).unwrap_err();
        assert_eq!(
            e.to_string(),
            AgentError::Config("b must be at least 1".into()).to_string()
        );
        assert!(require_unit(&[("g", 0.0), ("h", 1.0)]).is_ok());
        let e = require_unit(&[("g", 0.5), ("h", 1.5)]).unwrap_err();
        assert!(
            e.to_string().contains("h must be in [0, 1], got 1.5"),
            "{e}"
        );
        assert!(require_unit(&[("g", f64::NAN)]).is_err());
        let e = require_positive(&[("lr", 0.0)]).unwrap_err();
        assert!(
            e.to_string()
                .contains("lr must be a positive number, got 0"),
            "{e}"
        );
        assert!(require_positive(&[("lr", f64::INFINITY)]).is_err());
        assert!(require_nonnegative(&[("c", 0.0)]).is_ok());
        let e = require_nonnegative(&[("c", -1.0)]).unwrap_err();
        assert!(e.to_string().contains("c must be >= 0, got -1"), "{e}");
    }

    #[test]
    fn sets_override_and_unknown_keys_are_refused() {
        let c = RunConfig::parse(
            "total_steps = 100\n[ppo]\nn_envs = 4\n",
            &[
                "ppo.lr=0.001".into(),
                "env.task=walker-walk".into(),
                "ppo.target_kl=0.02".into(),
            ],
        )
        .unwrap();
        assert_eq!(
            (c.ppo.n_envs, c.ppo.lr, c.env.task.as_str()),
            (4, 0.001, "walker-walk")
        );
        assert_eq!(c.ppo.target_kl, Some(0.02));
        let c = RunConfig::parse(
            "total_steps = 100\n[ppo]\ntarget_kl = 0.1\n",
            &["ppo.target_kl=none".into()],
        )
        .unwrap();
        assert_eq!(c.ppo.target_kl, None);
        for set in ["seed=none", "ppo.lr=none"] {
            let e = RunConfig::parse("total_steps = 100\n", &[set.into()]).unwrap_err();
            assert!(e.to_string().contains("not optional"), "{set}: {e}");
        }
        let e =
            RunConfig::parse("total_steps = 100\n", &["ppo.learning_rate=1".into()]).unwrap_err();
        assert!(e.to_string().contains("learning_rate"), "{e}");
        let e = RunConfig::parse("total_steps = 100\n", &["ppo.gamma=1.5".into()]).unwrap_err();
        assert!(e.to_string().contains("ppo.gamma"), "{e}");
        let e =
            RunConfig::parse("total_steps = 100\n", &["env.task=walker-fly".into()]).unwrap_err();
        assert!(e.to_string().contains("walker-fly"), "{e}");
        for task in ["walker-stand", "walker-walk", "walker-run"] {
            RunConfig::parse(crate::presets::preset("ppo", task).unwrap(), &[]).unwrap();
        }
    }

    /// The DPT actor's architecture is bsp-nn's `DptConfig` without its input sizes: they are the environment's,
    /// refused when given, and left out of the recorded configuration.
    #[test]
    fn the_dpt_architecture_leaves_its_input_sizes_to_the_environment() {
        let dpt = [
            "actor.kind=\"dpt\"".to_string(),
            "actor.dpt.d_model=32".into(),
        ];
        let c = RunConfig::parse("total_steps = 100\n", &dpt).unwrap();
        assert_eq!((c.actor.dpt.d_model, c.actor.dpt.obs_dim), (32, 0));
        assert_eq!(c.actor.dpt.with_dims(24, 6).obs_dim, 24);
        assert!(!c.to_toml().contains("obs_dim"), "{}", c.to_toml());
        let e = RunConfig::parse(
            "total_steps = 100\n",
            &[dpt[0].clone(), "actor.dpt.obs_dim=24".into()],
        )
        .unwrap_err();
        assert!(
            e.to_string()
                .contains("actor.dpt.obs_dim is the environment's"),
            "{e}"
        );
    }
}
