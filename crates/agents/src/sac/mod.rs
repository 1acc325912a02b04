//! Soft Actor-Critic (Haarnoja et al. 2018) as Stable-Baselines3 2.x has it: a tanh-squashed Gaussian actor whose
//! log-prob carries the tanh correction (`log(1 - tanh(u)^2 + 1e-6)`), twin Q critics with Polyak-averaged targets,
//! the minimum of the two target critics minus the current temperature times the next log-prob as the bootstrap,
//! the temperature learnt towards a target entropy of -|A|, a uniform replay buffer, uniform random actions for the
//! first `learning_starts` transitions, and `utd` gradient steps per transition. One update runs in SB3's order:
//! the actor samples on the batch, the temperature steps, the critics step on the target, the actor steps on the
//! updated critics (the minimum of the two), the targets move by `tau`.
//!
//! Networks are host MLPs ([`crate::host_mlp::Net`], PyTorch's default initialisation) with an optional LayerNorm in
//! the critic's hidden layers (`sac.critic_layer_norm`, the critic blocks of BRO and CrossQ). The two critics are
//! computed on two threads; everything else is deterministic single-threaded code, so a run is a function of its
//! seed and configuration.
//!
//! The DPT actor (`actor.kind = "dpt"`) reads a frozen DPT: the backbone's output at the current state's token and
//! at the masked action's token of the history window ([`HostDpt::features`]), computed once per transition when
//! it is collected and stored in the replay buffer beside the observation, concatenated with the normalised
//! observation (a skip from the state) as the actor MLP's input. The backbone is the pretrained one handed in
//! (stage 2) or a random one from the run's seed; it is never trained here.
//!
//! Layout: `config` (the run configuration and presets), `replay` (the buffer), `update` (SAC's gradient
//! step), `ddpg` (DDPG's, `algo = "ddpg"`), `state` (weights, checkpoints, resume); collection, imagination,
//! the iteration and evaluation here.
mod config;
mod ddpg;
mod replay;
mod state;
mod update;

use crate::burn_nets::{Activation, DptActor};
use crate::checkpoint::FlatNet;
use crate::config::{
    ActorConfig, ActorKind, EvalConfig, FinetuneConfig, MlpConfig, keyed, require_counts,
    require_positive, require_unit,
};
use crate::error::AgentError;
use crate::eval::{EvalEpisodes, EvalResult, push_running};
use crate::history::{History, WindowBatchHost};
use crate::host_mlp::{Acts, Net};
use crate::policy::{Clip, LogStdBounds};
use crate::pretrained::Pretrained;
use bsp_core::{ObsNormalizer, RandomState, derive_seed};
use bsp_env::VecEnv;
use bsp_env::wrappers::EnvConfig;
use bsp_nn::host::adam::BlockAdam;
use bsp_nn::host::dpt::{HostDpt, Windows, Workspace};
pub use config::*;
pub use replay::Replay;
pub use state::SacState;
use std::path::Path;
use std::time::Instant;
pub use update::{Squashed, squash};
use update::{l2_norm, saturation};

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
    /// The means over the iteration's gradient steps (`alpha`: the current one before the first step).
    #[serde(flatten)]
    pub info: StepInfo,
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

per_update! {
    /// One gradient step's numbers.
    pub struct StepInfo {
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
    }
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
        let envs = crate::eval::train_envs(&cfg.env, s.n_envs, cfg.seed, s.threads.min(s.n_envs))?;
        let eval_envs =
            crate::eval::eval_envs(&cfg.env, cfg.eval.episodes, cfg.seed, s.threads, true)?;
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
                let dcfg = cfg.actor.dpt.with_dims(ds, da);
                let device = burn::tensor::Device::flex();
                let mut actor = DptActor::new(
                    &dcfg,
                    cfg.actor.pooling,
                    derive_seed(cfg.seed, "sac-dpt", 0) as u64,
                    &device,
                )?;
                let dcfg = match (pretrained, cfg.finetune.pretrained()) {
                    (Some(p), Some(_)) => {
                        crate::pretrained::check_pretrained(&p, &dcfg, &cfg.env.task, spec.body)?;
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
        // `finetune.replay_updates`: the offline phase on the prefilled replay, once, before the first step (a
        // resumed run's checkpoint comes after it: it has transitions).
        if let Some(n) = self.cfg.finetune.replay_updates
            && self.transitions == 0
            && self.gradient_steps == 0
        {
            if self.replay.len == 0 {
                return Err(AgentError::Config(
                    "finetune.replay_updates: the replay holds no transitions before the first step (is \
                     finetune.replay_init's data empty?)"
                        .into(),
                ));
            }
            let t = Instant::now();
            for _ in 0..n {
                self.update()?;
            }
            update_seconds += t.elapsed().as_secs_f64();
        }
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
        let mut info = StepInfo::mean(&infos);
        if infos.is_empty() {
            info.alpha = self.alpha();
        }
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
            info,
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
}
