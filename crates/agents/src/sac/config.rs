//! SAC's and DDPG's run configuration (`SacRunConfig`, the `[sac]` section), its validation and the presets.
use super::*;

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

/// Whether TOML text is an off-policy configuration of this module (its `algo` key says "sac" or "ddpg").
pub fn is_sac(text: &str) -> bool {
    matches!(
        crate::config::algo_of(text).as_deref(),
        Some("sac" | "ddpg")
    )
}

crate::config::run_config_file!(SacRunConfig);

impl SacRunConfig {
    /// Whether this is a DDPG run (`algo = "ddpg"`).
    pub fn is_ddpg(&self) -> bool {
        self.algo == SacAlgo::Ddpg
    }

    /// Decisions (vector steps x envs) the run makes.
    pub(super) fn transitions(&self) -> usize {
        self.total_steps.div_ceil(self.env.action_repeat.max(1))
    }

    /// The DPT features' width (0 for the MLP actor).
    pub fn feat_width(&self) -> usize {
        self.feat_dim()
    }

    pub(super) fn feat_dim(&self) -> usize {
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
        require_counts(&[("total_steps", self.total_steps)])?;
        require_counts(&keyed!(
            s,
            "sac",
            [n_envs, buffer_size, batch_size, utd, log_every, threads]
        ))?;
        require_counts(&[
            ("eval.episodes", self.eval.episodes),
            ("actor.history", self.actor.history),
        ])?;
        require_unit(&keyed!(s, "sac", [gamma, tau]))?;
        require_positive(&keyed!(
            s,
            "sac",
            [
                actor_lr, critic_lr, alpha_lr, init_alpha, adam_eps, obs_clip
            ]
        ))?;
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
                .validate_arch()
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
        if let Some(n) = f.replay_updates {
            if f.replay_init.is_none() {
                return Err(AgentError::Config(
                    "finetune.replay_updates trains on the replay that finetune.replay_init fills before the first \
                     step: set replay_init too, or leave replay_updates out"
                        .into(),
                ));
            }
            if n == 0 {
                return Err(AgentError::Config(
                    "finetune.replay_updates must be at least 1 (leave it out for none)".into(),
                ));
            }
        }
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
