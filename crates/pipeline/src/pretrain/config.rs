//! The configuration of a pretraining run (`bsp pretrain`), its presets and their resolution.
use crate::error::PipelineError;
use bsp_agents::burn_nets::Activation;
use bsp_agents::config::{
    ActorConfig, ActorKind, EvalConfig, MlpConfig, PpoConfig, RunConfig, parse_with_sets,
};
use bsp_agents::ddpg::DdpgConfig;
use bsp_data::WindowLengths;
use bsp_env::Body;
use bsp_env::wrappers::EnvConfig;
use bsp_nn::MaskConfig;
use std::path::Path;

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
    /// The engine of the DPT's updates and intrinsic rewards: `host` (hand-written, the presets' choice) or `burn`
    /// (burn autodiff, the reference). A configuration that does not name it is `burn`, what every run before the
    /// host engine used, so recorded configurations keep meaning what they ran.
    #[serde(default = "burn_engine")]
    pub engine: bsp_nn::Engine,
    /// Host engine worker threads (results depend on this number, never on scheduling).
    pub threads: usize,
    /// The next-state pass trains on the reconstruction pass's masked windows, while the query is used on
    /// unmasked ones (what every run before issue 15 did, and so what a configuration that does not name it
    /// gets); the presets say false: the query trained as it is used.
    #[serde(default = "yes")]
    pub query_masked: bool,
    /// The learning rate over the run's `rounds x updates_per_round` updates: `constant` or `cosine` (to
    /// `lr_final` after `warmup` linear warm-up updates).
    pub lr_schedule: bsp_nn::LrSchedule,
    pub lr_final: f64,
    pub warmup: usize,
}

fn yes() -> bool {
    true
}

fn burn_engine() -> bsp_nn::Engine {
    bsp_nn::Engine::Burn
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
            engine: bsp_nn::Engine::Burn,
            threads: 2,
            query_masked: true,
            lr_schedule: bsp_nn::LrSchedule::Constant,
            lr_final: 0.0,
            warmup: 0,
        }
    }
}

/// Which model scores a round's new transitions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Score {
    /// The DPT as it was before the round's updates, which have not seen these transitions (ICM's order; the
    /// presets).
    BeforeUpdate,
    /// The DPT after the round's updates, trained on these transitions already (every run before issue 15, and
    /// so what a configuration that does not name it gets).
    AfterUpdate,
}

/// How the intrinsic reward is scaled before the agent sees it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardNorm {
    /// The spec's reward as it is.
    None,
    /// Divided by the running std of all raw rewards so far.
    Reward,
    /// Divided by the running std of the discounted intrinsic return (`gamma`), RND's normaliser (Burda et al.
    /// 2018, `RewardForwardFilter` + `RunningMeanStd`): the value targets stay O(1) whatever the error's scale.
    Return,
}

impl<'de> serde::Deserialize<'de> for RewardNorm {
    /// `"none" | "reward" | "return"`, or the boolean of older configurations (false = none, true = reward).
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(serde::Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Flag(bool),
            Name(String),
        }
        match Raw::deserialize(d)? {
            Raw::Flag(false) => Ok(RewardNorm::None),
            Raw::Flag(true) => Ok(RewardNorm::Reward),
            Raw::Name(n) => match n.as_str() {
                "none" => Ok(RewardNorm::None),
                "reward" => Ok(RewardNorm::Reward),
                "return" => Ok(RewardNorm::Return),
                _ => Err(serde::de::Error::custom(format!(
                    "intrinsic.normalize must be \"none\", \"reward\" or \"return\", got {n:?}"
                ))),
            },
        }
    }
}

/// The random-action control's actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RandomActions {
    /// Uniform in the action bounds.
    Uniform,
    /// The PPO explorer's initial action distribution: N(0, exp(ppo.log_std_init)) per component, clipped to the
    /// bounds (the initial policy's mean is within 0.01 of zero: its output layer is initialised with gain 0.01).
    Gaussian,
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomConfig {
    pub actions: RandomActions,
}

impl Default for RandomConfig {
    fn default() -> Self {
        Self {
            actions: RandomActions::Uniform,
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
    /// The scale the agent sees (`none`: the spec's reward as it is; the older boolean still reads).
    pub normalize: RewardNorm,
    /// Discount of the return whose running std `normalize = "return"` divides by.
    pub gamma: f64,
    /// Which model scores each round's new transitions.
    #[serde(default = "after_update")]
    pub score: Score,
    /// The full-observation ablation (spec 6.4a): the PPO explorer's reward is the intrinsic reward (as scaled)
    /// plus this weight times the step's task reward. 0, the method (reward-free), by default and left out of a
    /// written configuration; above 0 it needs `env.reward_in_obs = true`, so that the DPT sees the reward too.
    #[serde(skip_serializing_if = "is_zero")]
    pub task_reward_weight: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn after_update() -> Score {
    Score::AfterUpdate
}

impl Default for IntrinsicConfig {
    fn default() -> Self {
        Self {
            horizon: 16,
            batch: 256,
            normalize: RewardNorm::None,
            gamma: 0.99,
            score: Score::AfterUpdate,
            task_reward_weight: 0.0,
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
    /// Steps of the open-loop next-state probe (`heldout_k_*`).
    pub k: usize,
}

impl Default for ProbeConfig {
    fn default() -> Self {
        Self {
            seed: 777,
            episodes: 4,
            windows: 512,
            coverage_states: 1000,
            knn: 5,
            k: 10,
        }
    }
}

/// The smallest DPT and held-out probe a pretraining round runs in well under a second (width 16, one layer, 2
/// updates of 8 windows per round): the tests' configuration, before their explorer and round settings.
pub const TINY: [&str; 10] = [
    "dpt.d_model=16",
    "dpt.layers=1",
    "dpt.heads=2",
    "dpt_train.updates_per_round=2",
    "dpt_train.batch=8",
    "dpt_train.windows={ h_max = 8, k = 4.0 }",
    "intrinsic.horizon=4",
    "probe.episodes=1",
    "probe.windows=16",
    "probe.coverage_states=40",
];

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
    pub dpt: bsp_nn::DptConfig,
    #[serde(default)]
    pub dpt_train: DptTrainConfig,
    #[serde(default)]
    pub intrinsic: IntrinsicConfig,
    #[serde(default)]
    pub probe: ProbeConfig,
    /// The random-action control (`algo = "random"`).
    #[serde(default)]
    pub random: RandomConfig,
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
            reward_in_obs: false,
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
        bsp_agents::config::refuse_required_unsets(&cfg, sets)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    pub fn body(&self) -> Result<Body, PipelineError> {
        self.env.task.parse::<Body>().map_err(|_| {
            PipelineError::Config(format!(
                "env.task must be a body ({}) whose tasks pretraining cycles, got {:?}",
                Body::names(),
                self.env.task
            ))
        })
    }

    /// Environment control steps per round.
    pub fn steps_per_round(&self) -> usize {
        self.collect.n_envs * self.collect.n_steps * self.env.action_repeat
    }

    /// The learning rate of the DPT's update `step` (0-based over the whole run).
    pub fn dpt_lr(&self, step: usize) -> f64 {
        let t = &self.dpt_train;
        bsp_nn::scheduled_lr(
            t.lr_schedule,
            t.lr,
            t.lr_final,
            t.warmup,
            step,
            self.rounds * t.updates_per_round,
        )
    }

    /// The biggest buffers of a pretraining run (bytes): the trajectory buffer, and the attention scores of a DPT
    /// training batch (every layer's kept for the backward pass) and of an intrinsic-scoring batch.
    pub fn memory_needs(&self) -> Result<Vec<bsp_core::memory::Need>, PipelineError> {
        use bsp_core::memory::Need;
        let body = self.body()?;
        let ds = self.env.obs_dim()? as f64;
        let da = body.act_dim() as f64;
        let (heads, layers) = (self.dpt.heads as f64, self.dpt.layers as f64);
        let train_tokens = 2.0 * self.dpt_train.windows.h_max as f64;
        let score_tokens = 2.0 * self.intrinsic.horizon as f64;
        Ok(vec![
            Need {
                what: "the trajectory buffer",
                keys: "buffer_capacity",
                bytes: self.buffer_capacity as f64 * (ds + da + 2.0) * 4.0,
            },
            Need {
                what: "the attention scores of a DPT training batch",
                keys: "dpt_train.windows.h_max (squared) x dpt_train.batch x dpt.heads x dpt.layers",
                bytes: self.dpt_train.batch as f64
                    * heads
                    * layers
                    * train_tokens
                    * train_tokens
                    * 4.0
                    * 2.0,
            },
            Need {
                what: "the attention scores of an intrinsic-scoring batch",
                keys: "intrinsic.horizon (squared) x intrinsic.batch x dpt.heads",
                bytes: self.intrinsic.batch as f64 * heads * score_tokens * score_tokens * 4.0,
            },
        ])
    }

    fn check_memory(&self) -> Result<(), PipelineError> {
        let mut needs = self.memory_needs()?;
        needs.extend(self.run_config().memory_needs()?);
        Ok(bsp_core::memory::check_fits(&needs, None).map_err(bsp_agents::AgentError::from)?)
    }

    pub fn validate(&self) -> Result<(), PipelineError> {
        self.body()?;
        self.env.validate()?;
        if self.env.dead_end.enabled && self.env.dead_end.cumulative_reward.is_some() {
            return Err(PipelineError::Config("env.dead_end.cumulative_reward reads the task reward, which pretraining must never see: \
                        remove it (the rule then looks at observation changes only)"
                .into()));
        }
        let w = self.intrinsic.task_reward_weight;
        if !(w.is_finite() && w >= 0.0) {
            return Err(PipelineError::Config(format!(
                "intrinsic.task_reward_weight must be a number >= 0, got {w}"
            )));
        }
        if w > 0.0 && !(self.algo == Algo::Ppo && self.env.reward_in_obs) {
            return Err(PipelineError::Config(
                "intrinsic.task_reward_weight > 0 is the full-observation ablation: it needs the PPO explorer \
                 (algo ppo) and env.reward_in_obs = true (the DPT sees the reward it is optimised for)"
                    .into(),
            ));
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
            ("dpt_train.threads", self.dpt_train.threads),
            ("intrinsic.horizon", self.intrinsic.horizon),
            ("intrinsic.batch", self.intrinsic.batch),
            ("probe.episodes", self.probe.episodes),
            ("probe.windows", self.probe.windows),
            ("probe.knn", self.probe.knn),
            ("probe.k", self.probe.k),
        ];
        if let Some((k, _)) = counts.iter().find(|(_, v)| *v == 0) {
            return Err(PipelineError::Config(format!("{k} must be at least 1")));
        }
        if self.probe.coverage_states <= self.probe.knn {
            return Err(PipelineError::Config(
                "probe.coverage_states must exceed probe.knn".into(),
            ));
        }
        self.check_memory()?;
        if self.collect.n_steps > self.buffer_capacity {
            return Err(PipelineError::Config(
                "buffer_capacity must hold at least one round's episode (collect.n_steps)".into(),
            ));
        }
        let t = &self.dpt_train;
        bsp_nn::train::validate_schedule("dpt_train", t.lr, t.lr_final)
            .map_err(|e| PipelineError::Config(e.to_string()))?;
        if !(self.intrinsic.gamma >= 0.0 && self.intrinsic.gamma < 1.0) {
            return Err(PipelineError::Config(format!(
                "intrinsic.gamma must be in [0, 1), got {}",
                self.intrinsic.gamma
            )));
        }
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
            .validate_arch()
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
    let text = crate::config_text(
        config,
        bsp_agents::presets::preset("pretrain", body),
        || {
            format!(
                "no preset for body {body:?} (presets: walker, humanoid, cheetah); pass --config FILE"
            )
        },
    )?;
    let mut all = vec![
        format!("env.task={body:?}"),
        format!("algo={:?}", algo.name()),
    ];
    all.extend(sets.iter().cloned());
    PretrainConfig::parse(&text, &all)
}
