//! PPO as in Stable-Baselines3 (clipped surrogate, GAE with truncations bootstrapped, advantage normalisation per
//! minibatch, optional value clipping, global gradient-norm clip, optional target-KL stop, linear LR option) with
//! the method's additions: the tanh soft-clipped log-std (spec 4.5), the entropy and smoothness terms of spec 4.2,
//! Welford observation normalisation (spec 4.1) and a DPT actor over per-env history.
use crate::config::{ActorKind, Engine, RunConfig, Schedule};
use crate::dpt_host::HostDptActor;
use crate::error::AgentError;
use crate::gae::{GaeInput, explained_variance, gae};
use crate::history::{History, WindowBatchHost};
use crate::hostnet::{HostActorCritic, HostNet};
use crate::loss::{LossCoefs, Minibatch, tensor_loss};
use crate::nets::{ActorCritic, ActorInput, ActorNet, DptActor, HostMlp, Mlp};
use crate::policy::{host, randn, saturation_fraction, tensor1, tensor2};
use crate::rollout::{Recorder, Segment};
use bsp_core::{ObsNormalizer, RandomState, Welford, derive_seed};
use bsp_env::wrappers::EnvConfig;
use bsp_env::{TaskId, VecEnv};
use bsp_nn::optim::HostAdam;
use bsp_nn::{Backbone, DptConfig};
use burn::module::{Module, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use std::time::Instant;

/// What one update logged (CleanRL/SB3 names).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct UpdateStats {
    pub update: usize,
    /// Environment steps so far.
    pub step: usize,
    /// Mean task return and length of the episodes that ended during the rollout (None if none did).
    pub episodic_return: Option<f64>,
    pub episodic_length: Option<f64>,
    pub episodes: usize,
    /// Environment steps per second end to end (collection + update) over this iteration.
    pub sps: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy_loss: f64,
    pub smoothness_loss: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub explained_variance: f64,
    pub log_std_mean: f64,
    pub action_saturation: f64,
    pub grad_norm: f64,
    pub learning_rate: f64,
    /// Minibatch updates done (fewer than epochs x minibatches after a target-KL stop).
    pub minibatches: usize,
    /// Wall seconds of this iteration spent collecting the rollout and updating.
    pub collect_seconds: f64,
    pub update_seconds: f64,
}

/// One evaluation: deterministic policy, one episode per eval env.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct EvalResult {
    pub step: usize,
    pub returns: Vec<f64>,
    pub mean: f64,
}

/// One episode in each of a vector of evaluation envs, stepped by the caller (PPO's, SAC's and TD-MPC2's
/// `evaluate`): `start` resets the envs, `step` applies the actions of every env (a finished env's are stepped but
/// not counted) and `finish` gives the mean over the envs. The envs are passed to each call, not held, so that the
/// caller's policy can borrow the rest of the agent between steps.
pub(crate) struct EvalEpisodes {
    obs: Vec<f64>,
    returns: Vec<f64>,
    open: Vec<bool>,
}

impl EvalEpisodes {
    pub(crate) fn start(envs: &mut VecEnv) -> Result<Self, AgentError> {
        let k = envs.len();
        let (obs, _) = envs.reset()?;
        Ok(Self {
            obs,
            returns: vec![0.0; k],
            open: vec![true; k],
        })
    }

    /// Whether an episode is still running.
    pub(crate) fn running(&self) -> bool {
        self.open.iter().any(|&o| o)
    }

    /// Every env's current observation (`[k, obs_dim]`).
    pub(crate) fn obs(&self) -> &[f64] {
        &self.obs
    }

    /// Whether env `e`'s episode is still running.
    pub(crate) fn open(&self, e: usize) -> bool {
        self.open[e]
    }

    /// Steps every env with `actions` (`[k, act_dim]`, environment units).
    pub(crate) fn step(&mut self, envs: &mut VecEnv, actions: &[f64]) -> Result<(), AgentError> {
        let step = envs.step(actions)?;
        for e in 0..self.open.len() {
            if self.open[e] {
                self.returns[e] += step.reward[e];
                if step.terminated[e] || step.truncated[e] {
                    self.open[e] = false;
                }
            }
        }
        self.obs = step.obs;
        Ok(())
    }

    /// The evaluation at training step `step`.
    pub(crate) fn finish(self, step: usize) -> EvalResult {
        let k = self.returns.len();
        EvalResult {
            step,
            mean: self.returns.iter().sum::<f64>() / k as f64,
            returns: self.returns,
        }
    }
}

/// Pushes each running episode's normalised state and applied action (`[k, obs_dim]`, `[k, act_dim]`) onto the
/// actor's history windows during an evaluation.
pub(crate) fn push_running(
    history: &mut History,
    ev: &EvalEpisodes,
    norm: &[f32],
    actions: &[f64],
    ds: usize,
    da: usize,
) {
    for e in 0..norm.len() / ds {
        if ev.open(e) {
            let a: Vec<f32> = actions[e * da..(e + 1) * da]
                .iter()
                .map(|&v| v as f32)
                .collect();
            history.push(e, &norm[e * ds..(e + 1) * ds], &a);
        }
    }
}

/// Rows `rows` of the row-major `[_, width]` array `v`, in that order.
fn gather_rows(v: &[f32], rows: &[usize], width: usize) -> Vec<f32> {
    rows.iter()
        .flat_map(|&i| v[i * width..(i + 1) * width].iter().copied())
        .collect()
}

/// A host copy of an MLP for acting: the row-by-row loop of [`HostMlp`] (the tensor engine's, kept so its runs
/// reproduce) or the host engine's batched gemm forward.
enum HostCopy {
    Loop(HostMlp),
    Gemm(HostNet),
}

impl HostCopy {
    fn new(m: &Mlp, engine: Engine) -> Self {
        match engine {
            Engine::Tensor => HostCopy::Loop(HostMlp::new(m)),
            Engine::Host => HostCopy::Gemm(HostNet::of(m)),
        }
    }

    fn forward(&self, x: &[f32]) -> Vec<f32> {
        match self {
            HostCopy::Loop(m) => m.forward(x),
            HostCopy::Gemm(n) => n.output(x, x.len() / n.layers[0].d_in),
        }
    }
}

/// The networks as used for acting: host copies of MLPs, the tensor model or the DPT host engine for the DPT actor.
struct Acting {
    model: ActorCritic,
    actor: Option<HostCopy>,
    dpt: Option<HostDptActor>,
    critic: HostCopy,
}

impl Acting {
    fn new(model: &ActorCritic, engine: Engine, dpt: Option<HostDptActor>) -> Self {
        let model = model.valid();
        Self {
            actor: match &model.actor {
                ActorNet::Mlp(m) => Some(HostCopy::new(m, engine)),
                ActorNet::Dpt(_) => None,
            },
            dpt,
            critic: HostCopy::new(&model.critic, engine),
            model,
        }
    }

    fn means(
        &mut self,
        norm: &[f32],
        window: Option<&WindowBatchHost>,
        input: impl FnOnce() -> ActorInput,
    ) -> Vec<f32> {
        match (&self.actor, &mut self.dpt) {
            (Some(m), _) => m.forward(norm),
            (None, Some(d)) => d.means(window.expect("DPT windows"), 0),
            (None, None) => host(self.model.actor.forward(&input())),
        }
    }

    fn values(&self, norm: &[f32]) -> Vec<f32> {
        self.critic.forward(norm)
    }
}

/// A minibatch's loss waiting for its optimiser step: the host engine's gradients, or the tensor engine's loss
/// graph (its gradients by autodiff).
enum Step {
    Host(Vec<Vec<f32>>),
    /// The loss, and the DPT host engine's action means (the minibatch's, its successors') where it computed them.
    Tensor(Tensor<1>, [Option<Tensor<2>>; 2]),
}

/// A rollout of `T` steps of `N` envs, time-major.
struct Rollout {
    obs: Vec<f32>,
    windows: Option<WindowBatchHost>,
    actions: Vec<f32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    next_values: Vec<f32>,
    terminated: Vec<bool>,
    done: Vec<bool>,
    env_actions: Vec<f64>,
}

/// SB3 VecNormalize's reward scaling: divide by the running std of the discounted return.
#[derive(Clone, serde::Serialize, serde::Deserialize)]
struct ReturnScaler {
    ret: Vec<f64>,
    stats: Welford,
    gamma: f64,
    clip: f64,
}

impl ReturnScaler {
    fn scale(&mut self, rewards: &[f64], done: &[bool]) -> Vec<f64> {
        for (r, x) in self.ret.iter_mut().zip(rewards) {
            *r = *r * self.gamma + x;
        }
        for r in &self.ret {
            self.stats.update(&[*r]);
        }
        let std = (self.stats.variance()[0] + 1e-8).sqrt();
        let out = rewards
            .iter()
            .map(|r| (r / std).clamp(-self.clip, self.clip))
            .collect();
        for (r, &d) in self.ret.iter_mut().zip(done) {
            if d {
                *r = 0.0;
            }
        }
        out
    }
}

/// A pretrained DPT backbone and the observation normaliser it was trained with, handed in by stage 2
/// (`bsp_pipeline::finetune` reads them from a pretraining run; PPO never reads a pretraining directory).
pub struct Pretrained {
    pub backbone: Backbone,
    /// The architecture it was trained with (checked against `actor.dpt` and the task's dimensions).
    pub config: DptConfig,
    pub normalizer: ObsNormalizer,
    /// Where it came from, for error messages.
    pub source: String,
}

/// Refuses a pretrained backbone that does not fit the actor: another body's (named, with the command that
/// pretrains this one) or another architecture (each differing key named). `want` is the actor's DPT
/// configuration for the task's dimensions.
pub fn check_pretrained(
    p: &Pretrained,
    want: &DptConfig,
    task: &str,
    body: bsp_env::Body,
) -> Result<(), AgentError> {
    let (ds, da) = (want.obs_dim, want.act_dim);
    // The next-state query's parameterisation is not the actor's business (it reads the backbone only).
    let want = DptConfig {
        next_state_residual: p.config.next_state_residual,
        ..want.clone()
    };
    if p.config.act_dim == da && p.config.obs_dim.abs_diff(ds) == 1 {
        let (was, now) = if p.config.obs_dim > ds {
            ("true", "false")
        } else {
            ("false", "true")
        };
        return Err(AgentError::Config(format!(
            "{}: this DPT reads {} observation values and {task} gives {ds}: it was pretrained with \
             env.reward_in_obs = {was} (the full-observation ablation's reward feature) and this run has {now}; \
             fine-tune with the same setting (--set env.reward_in_obs={was})",
            p.source, p.config.obs_dim
        )));
    }
    if (p.config.obs_dim, p.config.act_dim) != (ds, da) {
        let body_of = |o: usize, a: usize| {
            bsp_env::Body::ALL
                .iter()
                .find(|b| b.obs_dim() == o && b.act_dim() == a)
                .map_or("another body".to_string(), |b| format!("the {b} body"))
        };
        return Err(AgentError::Config(format!(
            "{}: this DPT was pretrained on {} ({} observation, {} action values), but {} is a task of \
             {} ({ds}, {da}): a backbone only transfers within its body; pretrain on this task's body \
             (`bsp pretrain --body {}`)",
            p.source,
            body_of(p.config.obs_dim, p.config.act_dim),
            p.config.obs_dim,
            p.config.act_dim,
            task,
            body_of(ds, da),
            body
        )));
    }
    if p.config != want {
        let (a, b) = (
            serde_json::to_value(&p.config).expect("serialises"),
            serde_json::to_value(&want).expect("serialises"),
        );
        let diff: Vec<String> = a
            .as_object()
            .expect("a struct")
            .iter()
            .filter(|(k, v)| b.get(k.as_str()) != Some(v))
            .map(|(k, v)| format!("{k}: pretrained {v}, actor.dpt {}", b[k.as_str()]))
            .collect();
        return Err(AgentError::Config(format!(
            "{}: the pretrained DPT's architecture differs from actor.dpt ({}); set actor.dpt to the \
             pretraining run's [dpt] section",
            p.source,
            diff.join("; ")
        )));
    }
    Ok(())
}

/// Everything of a [`Ppo`] between two iterations that its weights, optimiser moments and normaliser do not hold:
/// counters, the current observations and episode tallies, every random stream, the reward scaler, the DPT actor's
/// histories and both vector envs' full state. With those three files it resumes the run bit for bit.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoState {
    pub steps: usize,
    pub updates: usize,
    obs: Vec<f64>,
    tasks: Vec<TaskId>,
    ep_return: Vec<f64>,
    ep_len: Vec<usize>,
    noise: RandomState,
    shuffle: RandomState,
    scaler: Option<ReturnScaler>,
    history: Option<Vec<Vec<(Vec<f32>, Vec<f32>)>>>,
    envs: (Vec<bsp_env::EnvSnapshot>, bool),
    eval_envs: (Vec<bsp_env::EnvSnapshot>, bool),
}

pub struct Ppo {
    pub cfg: RunConfig,
    pub model: ActorCritic,
    optim: HostAdam,
    device: Device,
    envs: VecEnv,
    eval_envs: VecEnv,
    pub normalizer: ObsNormalizer,
    scaler: Option<ReturnScaler>,
    obs: Vec<f64>,
    history: Option<History>,
    noise: RandomState,
    shuffle: RandomState,
    ep_return: Vec<f64>,
    ep_len: Vec<usize>,
    pub steps: usize,
    pub updates: usize,
    /// Record every env's transitions as [`Segment`]s (for pretraining); off for plain training.
    pub record: bool,
    /// The DPT actor's backbone parameters (frozen for the first `finetune.freeze_backbone_updates` updates).
    backbone_params: Vec<(burn::module::ParamId, usize)>,
    tasks: Vec<TaskId>,
    obs_dim: usize,
    act_dim: usize,
    low: Vec<f64>,
    high: Vec<f64>,
}

impl Ppo {
    /// Builds envs, networks and optimiser from `cfg` (validated) on `device` (an autodiff device); `pretrained`
    /// (stage 2) replaces the DPT actor's fresh backbone and the fresh normaliser.
    pub fn new(
        cfg: RunConfig,
        device: Device,
        pretrained: Option<Pretrained>,
    ) -> Result<Self, AgentError> {
        cfg.validate()?;
        let p = &cfg.ppo;
        let envs = VecEnv::from_config(
            &cfg.env,
            p.n_envs,
            derive_seed(cfg.seed, "train-envs", 0) as u64,
            p.threads,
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
            p.threads,
        )?;
        Self::with_envs(cfg, envs, eval_envs, device, pretrained)
    }

    /// As [`Ppo::new`] on environments built by the caller (`cfg.env` is then only recorded).
    pub fn with_envs(
        cfg: RunConfig,
        envs: VecEnv,
        eval_envs: VecEnv,
        device: Device,
        pretrained: Option<Pretrained>,
    ) -> Result<Self, AgentError> {
        cfg.validate()?;
        let p = &cfg.ppo;
        if envs.len() != p.n_envs || eval_envs.len() != cfg.eval.episodes {
            return Err(AgentError::Config(format!(
                "got {} train and {} eval envs for ppo.n_envs = {} and eval.episodes = {}",
                envs.len(),
                eval_envs.len(),
                p.n_envs,
                cfg.eval.episodes
            )));
        }
        let spec = envs.spec().clone();
        let (ds, da) = (spec.obs_dim, spec.act_dim);
        let mut model = Self::init_model(&cfg, ds, da, &device)?;
        let mut optim = HostAdam::new(p.adam_eps);
        let mut normalizer = ObsNormalizer::new(ds, Some(p.obs_clip), 1e-8)?;
        match (pretrained, cfg.finetune.pretrained()) {
            (Some(p), Some(_)) => {
                // Stage 2 (spec 3.3): the pretrained backbone and the normaliser it was trained with; the action
                // head and the critic stay fresh.
                check_pretrained(&p, &cfg.actor.dpt.config(ds, da), &cfg.env.task, spec.body)?;
                let ActorNet::Dpt(a) = &mut model.actor else {
                    return Err(AgentError::Config(
                        "a pretrained backbone needs actor.kind = \"dpt\"".into(),
                    ));
                };
                a.backbone = p.backbone;
                if cfg.finetune.normalizer.as_deref() != Some("fresh") {
                    normalizer = p.normalizer;
                }
            }
            (None, None) => {}
            (None, Some(run)) => {
                return Err(AgentError::Config(format!(
                    "finetune.init names the pretraining run {run}, but no backbone was handed in: build the agent \
                     through bsp_pipeline::finetune (as `bsp finetune` does)"
                )));
            }
            (Some(_), None) => {
                return Err(AgentError::Config(
                    "a pretrained backbone was handed in, but finetune.init = \"random\"".into(),
                ));
            }
        }
        let backbone_params = match &model.actor {
            ActorNet::Dpt(a) => bsp_nn::optim::param_ids(&a.backbone),
            ActorNet::Mlp(_) => Vec::new(),
        };
        if let Some(lr) = cfg.finetune.backbone_lr {
            for (id, _) in &backbone_params {
                optim.lr_scale.insert(*id, lr / p.lr);
            }
        }
        let scaler = p.reward_norm.then(|| ReturnScaler {
            ret: vec![0.0; p.n_envs],
            stats: Welford::new(1),
            gamma: p.gamma,
            clip: p.reward_clip,
        });
        let history = (cfg.actor.kind == ActorKind::Dpt)
            .then(|| History::new(p.n_envs, cfg.actor.history, ds, da));
        Ok(Self {
            noise: RandomState::new(derive_seed(cfg.seed, "ppo-noise", 0)),
            shuffle: RandomState::new(derive_seed(cfg.seed, "ppo-shuffle", 0)),
            ep_return: vec![0.0; p.n_envs],
            ep_len: vec![0; p.n_envs],
            optim,
            device,
            envs,
            eval_envs,
            normalizer,
            scaler,
            obs: Vec::new(),
            history,
            steps: 0,
            updates: 0,
            record: false,
            backbone_params,
            tasks: Vec::new(),
            obs_dim: ds,
            act_dim: da,
            low: spec.action_low.clone(),
            high: spec.action_high.clone(),
            model,
            cfg,
        })
    }

    /// Replaces the training envs (same spec) and starts fresh episodes on them at the next rollout; the noise and
    /// minibatch streams restart from `stream` (so a run that rebuilds its envs per round is resumable).
    pub fn set_envs(&mut self, envs: VecEnv, stream: u64) -> Result<(), AgentError> {
        if envs.len() != self.cfg.ppo.n_envs
            || envs.spec().obs_dim != self.obs_dim
            || envs.spec().act_dim != self.act_dim
        {
            return Err(AgentError::Config(
                "set_envs: envs of another count or spec".into(),
            ));
        }
        self.envs = envs;
        self.obs.clear();
        self.ep_return.iter_mut().for_each(|r| *r = 0.0);
        self.ep_len.iter_mut().for_each(|l| *l = 0);
        if let Some(h) = &mut self.history {
            for e in 0..self.cfg.ppo.n_envs {
                h.reset(e);
            }
        }
        self.noise = RandomState::new(derive_seed(self.cfg.seed, "ppo-noise", stream));
        self.shuffle = RandomState::new(derive_seed(self.cfg.seed, "ppo-shuffle", stream));
        Ok(())
    }

    /// The observations the next rollout starts from (raw, env-major).
    pub fn current_obs(&self) -> &[f64] {
        &self.obs
    }

    /// The training envs' spec.
    pub fn envs_spec(&self) -> &bsp_env::EnvSpec {
        self.envs.spec()
    }

    /// The (autodiff) device the model lives on.
    pub fn device(&self) -> Device {
        self.device.clone()
    }

    pub fn optimizer(&self) -> &HostAdam {
        &self.optim
    }

    /// Puts back a checkpointed state: weights, optimiser moments, normaliser and counters.
    pub fn restore(
        &mut self,
        model: ActorCritic,
        moments: Vec<Option<bsp_nn::optim::AdamMoments>>,
        normalizer: ObsNormalizer,
        steps: usize,
        updates: usize,
    ) -> Result<(), AgentError> {
        self.optim.import(&model, moments)?;
        self.model = model;
        self.normalizer = normalizer;
        self.steps = steps;
        self.updates = updates;
        Ok(())
    }

    /// The run state besides weights, moments and normaliser (see [`PpoState`]).
    pub fn state(&self) -> Result<PpoState, AgentError> {
        Ok(PpoState {
            steps: self.steps,
            updates: self.updates,
            obs: self.obs.clone(),
            tasks: self.tasks.clone(),
            ep_return: self.ep_return.clone(),
            ep_len: self.ep_len.clone(),
            noise: self.noise.clone(),
            shuffle: self.shuffle.clone(),
            scaler: self.scaler.clone(),
            history: self.history.as_ref().map(|h| h.pairs()),
            envs: self.envs.snapshot()?,
            eval_envs: self.eval_envs.snapshot()?,
        })
    }

    /// Puts back a [`Ppo::state`] (after [`Ppo::restore`] has put back weights, moments and normaliser).
    pub fn set_state(&mut self, s: PpoState) -> Result<(), AgentError> {
        let n = self.cfg.ppo.n_envs;
        let bad = |what: &str| {
            AgentError::RunDir(format!(
                "the checkpoint's {what} does not fit this configuration (ppo.n_envs = {n}); resume with the \
                 run's own config.toml"
            ))
        };
        if s.ep_return.len() != n || s.ep_len.len() != n {
            return Err(bad("episode tallies"));
        }
        if !(s.obs.is_empty() || s.obs.len() == n * self.obs_dim)
            || s.tasks.len() * self.obs_dim != s.obs.len()
        {
            return Err(bad("observations"));
        }
        if s.scaler.is_some() != self.scaler.is_some() {
            return Err(bad("reward scaler"));
        }
        match (&mut self.history, s.history) {
            (Some(h), Some(p)) => h.set_pairs(p).map_err(|e| bad(&e))?,
            (None, None) => {}
            _ => return Err(bad("actor history")),
        }
        self.envs.restore(&s.envs.0, s.envs.1)?;
        self.eval_envs.restore(&s.eval_envs.0, s.eval_envs.1)?;
        self.steps = s.steps;
        self.updates = s.updates;
        self.obs = s.obs;
        self.tasks = s.tasks;
        self.ep_return = s.ep_return;
        self.ep_len = s.ep_len;
        self.noise = s.noise;
        self.shuffle = s.shuffle;
        self.scaler = s.scaler;
        Ok(())
    }

    /// The actor-critic of `cfg` with fresh weights: the actor from seed stream "actor", the critic from "critic".
    pub fn init_model(
        cfg: &RunConfig,
        ds: usize,
        da: usize,
        device: &Device,
    ) -> Result<ActorCritic, AgentError> {
        let actor_seed = derive_seed(cfg.seed, "actor", 0) as u64;
        let actor = match cfg.actor.kind {
            ActorKind::Mlp => bsp_nn::seeded(device, actor_seed, || {
                let m = &cfg.actor.mlp;
                ActorNet::Mlp(Mlp::new(ds, &m.hidden, da, m.activation, 0.01, device))
            }),
            ActorKind::Dpt => {
                let a = DptActor::new(
                    &cfg.actor.dpt.config(ds, da),
                    cfg.actor.pooling,
                    actor_seed,
                    device,
                )?;
                ActorNet::Dpt(match cfg.actor.head_gain {
                    Some(g) => a.scale_head_output(g),
                    None => a,
                })
            }
        };
        let critic = bsp_nn::seeded(device, derive_seed(cfg.seed, "critic", 0) as u64, || {
            Mlp::new(
                ds,
                &cfg.critic.hidden,
                1,
                cfg.critic.activation,
                1.0,
                device,
            )
        });
        let raw = match &cfg.ppo.log_std_bounds {
            Some(b) => b.inverse(cfg.ppo.log_std_init)?,
            None => cfg.ppo.log_std_init,
        };
        let log_std =
            Param::from_tensor(tensor1(vec![raw as f32; da], device)).set_require_grad(true);
        Ok(ActorCritic {
            actor,
            log_std,
            critic,
        })
    }

    /// The log-std in use (soft-clipped when bounds are set).
    fn log_std(&self, model: &ActorCritic) -> Tensor<1> {
        crate::loss::log_std(model, self.cfg.ppo.log_std_bounds)
    }

    fn normalise(&self, raw: &[f64]) -> Vec<f32> {
        let mut x = raw.to_vec();
        if self.cfg.ppo.obs_norm {
            for row in x.chunks_mut(self.obs_dim) {
                self.normalizer.normalize(row);
            }
        }
        x.into_iter().map(|v| v as f32).collect()
    }

    fn observe(&mut self, raw: &[f64]) {
        if self.cfg.ppo.obs_norm && !self.cfg.finetune.freeze_normalizer {
            for row in raw.chunks(self.obs_dim) {
                self.normalizer.update(row);
            }
        }
    }

    /// The history windows of every env ending in `norm` (None for the MLP actor).
    fn windows(&self, norm: &[f32], history: Option<&History>) -> Option<WindowBatchHost> {
        history.map(|h| {
            let mut w = WindowBatchHost::new(h.horizon, self.obs_dim, self.act_dim);
            for (e, row) in norm.chunks(self.obs_dim).enumerate() {
                h.write(e, row, &mut w);
            }
            w
        })
    }

    fn collect(
        &mut self,
        finished: &mut Vec<(f64, usize)>,
        segments: &mut Vec<Segment>,
    ) -> Result<Rollout, AgentError> {
        let (n, t_len, ds, da) = (
            self.cfg.ppo.n_envs,
            self.cfg.ppo.n_steps,
            self.obs_dim,
            self.act_dim,
        );
        if self.obs.is_empty() {
            let (obs, tasks) = self.envs.reset()?;
            self.observe(&obs);
            self.obs = obs;
            self.tasks = tasks;
        }
        let mut recorder = self
            .record
            .then(|| Recorder::start(&self.obs, &self.tasks, ds, da));
        let mut infer = Acting::new(&self.model, self.cfg.ppo.engine, self.host_dpt()?);
        let dev = Device::flex();
        let log_std: Vec<f64> = host(self.log_std(&infer.model))
            .iter()
            .map(|&v| v as f64)
            .collect();
        let std: Vec<f64> = log_std.iter().map(|l| l.exp()).collect();
        let logp_const: f64 =
            log_std.iter().sum::<f64>() + 0.5 * da as f64 * (std::f64::consts::TAU).ln();
        let total = n * t_len;
        let mut r = Rollout {
            obs: Vec::with_capacity(total * ds),
            windows: self
                .history
                .as_ref()
                .map(|h| WindowBatchHost::new(h.horizon, ds, da)),
            actions: Vec::with_capacity(total * da),
            logp: Vec::with_capacity(total),
            values: Vec::with_capacity(total),
            rewards: Vec::with_capacity(total),
            next_values: vec![0.0; total],
            terminated: Vec::with_capacity(total),
            done: Vec::with_capacity(total),
            env_actions: Vec::with_capacity(total * da),
        };
        for t in 0..t_len {
            let norm = self.normalise(&self.obs);
            let window = self.windows(&norm, self.history.as_ref());
            let mean = infer.means(&norm, window.as_ref(), || {
                ActorInput::Window(window.as_ref().expect("DPT windows").input(&dev))
            });
            let value = infer.values(&norm);
            if let Some(i) = mean.iter().position(|m| !m.is_finite()) {
                return Err(AgentError::NonFinite(format!(
                    "the policy's action mean is non-finite (env {}, component {}) at step {}: the actor's weights \
                     or the observation diverged",
                    i / da,
                    i % da,
                    self.steps + t * n * self.cfg.env.action_repeat
                )));
            }
            let mut env_action = vec![0.0f64; n * da];
            for e in 0..n {
                let mut sq = 0.0;
                for j in 0..da {
                    let z = randn(&mut self.noise);
                    let a = mean[e * da + j] as f64 + std[j] * z;
                    sq += z * z;
                    r.actions.push(a as f32);
                    env_action[e * da + j] = a.clamp(self.low[j], self.high[j]);
                }
                r.logp.push((-0.5 * sq - logp_const) as f32);
            }
            let step = self.envs.step(&env_action)?;
            let done: Vec<bool> = (0..n)
                .map(|e| step.terminated[e] || step.truncated[e])
                .collect();
            let rewards = match &mut self.scaler {
                Some(s) => s.scale(&step.reward, &done),
                None => step.reward.clone(),
            };
            // Bootstrap truncated episodes from the value of their final observation.
            let trunc: Vec<usize> = (0..n)
                .filter(|&e| step.truncated[e] && !step.terminated[e])
                .collect();
            if !trunc.is_empty() {
                let finals: Vec<f64> = trunc
                    .iter()
                    .flat_map(|&e| {
                        step.final_obs[e]
                            .clone()
                            .expect("final obs of an ended episode")
                    })
                    .collect();
                let fv = infer.values(&self.normalise(&finals));
                for (k, &e) in trunc.iter().enumerate() {
                    r.next_values[t * n + e] = fv[k];
                }
            }
            if let Some(rec) = &mut recorder {
                rec.push(t, &env_action, &step, segments);
            }
            for e in 0..n {
                self.ep_return[e] += step.reward[e];
                self.ep_len[e] += 1;
                if let Some(h) = &mut self.history {
                    let a: Vec<f32> = env_action[e * da..(e + 1) * da]
                        .iter()
                        .map(|&v| v as f32)
                        .collect();
                    h.push(e, &norm[e * ds..(e + 1) * ds], &a);
                    if done[e] {
                        h.reset(e);
                    }
                }
                if done[e] {
                    finished.push((self.ep_return[e], self.ep_len[e]));
                    self.ep_return[e] = 0.0;
                    self.ep_len[e] = 0;
                }
            }
            r.obs.extend_from_slice(&norm);
            if let (Some(all), Some(w)) = (&mut r.windows, window) {
                all.states.extend(w.states);
                all.actions.extend(w.actions);
                all.pad.extend(w.pad);
                all.batch += w.batch;
            }
            r.values.extend(value);
            r.rewards.extend(rewards.iter().map(|&v| v as f32));
            r.terminated.extend_from_slice(&step.terminated);
            r.done.extend_from_slice(&done);
            r.env_actions.extend(env_action);
            self.observe(&step.obs);
            self.obs = step.obs;
            self.tasks = step.task;
        }
        if let Some(rec) = recorder {
            rec.finish(segments);
        }
        let last = infer.values(&self.normalise(&self.obs));
        for i in 0..total {
            if !r.done[i] {
                r.next_values[i] = if i + n < total {
                    r.values[i + n]
                } else {
                    last[i - (total - n)]
                };
            }
        }
        // Control steps: each decision is applied env.action_repeat times.
        self.steps += total * self.cfg.env.action_repeat;
        Ok(r)
    }

    fn learning_rate(&self) -> f64 {
        match self.cfg.ppo.lr_schedule {
            Schedule::Constant => self.cfg.ppo.lr,
            Schedule::Linear => {
                let progress = self.steps as f64 / self.cfg.total_steps as f64;
                self.cfg.ppo.lr * (1.0 - progress).max(0.0)
            }
        }
    }

    /// The actor's input for rollout rows `rows`, whose normalised observations are `obs` (gathered by the
    /// caller): the observations themselves for the MLP actor, the history windows for the DPT actor.
    /// With the DPT host engine (`dpt`), the means it computes for those windows (kept in workspace `slot`) as a
    /// leaf tensor, returned beside the input so the update can read its gradient.
    fn actor_input(
        &self,
        r: &Rollout,
        rows: &[usize],
        obs: &[f32],
        device: &Device,
        dpt: Option<(&mut HostDptActor, usize)>,
    ) -> (ActorInput, Option<Tensor<2>>) {
        match &r.windows {
            None => (
                ActorInput::Obs(tensor2(obs.to_vec(), rows.len(), self.obs_dim, device)),
                None,
            ),
            Some(w) => {
                let mut b = WindowBatchHost::new(w.horizon, w.obs_dim, w.act_dim);
                for &i in rows {
                    b.push_from(w, i);
                }
                match dpt {
                    Some((d, slot)) => {
                        let means = d.means(&b, slot);
                        let leaf = tensor2(means, rows.len(), self.act_dim, device).require_grad();
                        (ActorInput::Means(leaf.clone()), Some(leaf))
                    }
                    None => (ActorInput::Window(b.input(device)), None),
                }
            }
        }
    }

    /// The DPT actor's host engine copy when `actor.engine = "host"`.
    fn host_dpt(&self) -> Result<Option<HostDptActor>, AgentError> {
        match (&self.model.actor, self.cfg.actor.engine) {
            (ActorNet::Dpt(a), bsp_nn::Engine::Host) => Ok(Some(HostDptActor::of(
                a,
                &self.cfg.actor.dpt.config(self.obs_dim, self.act_dim),
                self.cfg.ppo.threads,
            )?)),
            _ => Ok(None),
        }
    }

    /// One PPO iteration: collect a rollout, then epochs x minibatches of updates.
    pub fn iterate(&mut self) -> Result<UpdateStats, AgentError> {
        self.iterate_with(|_, _| Ok::<_, AgentError>(None))
    }

    /// One iteration whose rewards `relabel` may replace: it receives the rollout's [`Segment`]s (empty unless
    /// `record` is on) and the observation normaliser (updated with the rollout), and returns either `None` (keep the env rewards) or one reward per rollout row
    /// (`row = t * n_envs + env`). Time spent in `relabel` counts as neither collection nor update.
    pub fn iterate_with<E: From<AgentError>>(
        &mut self,
        relabel: impl FnOnce(Vec<Segment>, &ObsNormalizer) -> Result<Option<Vec<f32>>, E>,
    ) -> Result<UpdateStats, E> {
        let start = Instant::now();
        let mut finished = Vec::new();
        let mut segments = Vec::new();
        let lr = self.learning_rate();
        let mut r = self.collect(&mut finished, &mut segments)?;
        let collect_seconds = start.elapsed().as_secs_f64();
        let t_relabel = Instant::now();
        if let Some(rewards) = relabel(segments, &self.normalizer)? {
            if rewards.len() != r.rewards.len() {
                return Err(AgentError::Config(format!(
                    "relabelled {} rewards for a rollout of {}",
                    rewards.len(),
                    r.rewards.len()
                ))
                .into());
            }
            r.rewards = rewards;
        }
        let relabel_seconds = t_relabel.elapsed().as_secs_f64();
        let start = start + std::time::Duration::from_secs_f64(relabel_seconds);
        let p = self.cfg.ppo.clone();
        let (n, da) = (p.n_envs, self.act_dim);
        let (adv, ret) = gae(&GaeInput {
            rewards: &r.rewards,
            values: &r.values,
            next_values: &r.next_values,
            terminated: &r.terminated,
            done: &r.done,
            n_envs: n,
            gamma: p.gamma as f32,
            lambda: p.gae_lambda as f32,
        });
        let total = r.rewards.len();
        let next_of: Vec<Option<usize>> = {
            let mut v = vec![None; total];
            for (i, j) in crate::policy::consecutive_pairs(&r.done, n) {
                v[i] = Some(j);
            }
            v
        };
        let dev = self.device.clone();
        let mut sums = [0.0f64; 6];
        let (mut count, mut grad_norm) = (0usize, 0.0);
        // The host engine trains a host copy of the networks, written back after the epochs.
        let mut host_ac = match p.engine {
            Engine::Host => Some(HostActorCritic::of(&self.model).ok_or(AgentError::Config(
                "ppo.engine = \"host\" needs the MLP actor".into(),
            ))?),
            Engine::Tensor => None,
        };
        let mut dpt_host = self.host_dpt()?;
        let coefs = LossCoefs::of(&p);
        let updates = self.updates;
        // Non-finite statistics are an error; Ok(true): the target-KL stop.
        let check = |stats: &[f32]| -> Result<bool, AgentError> {
            if !stats.iter().all(|v| v.is_finite()) {
                return Err(AgentError::NonFinite(format!(
                    "PPO update {} produced a non-finite loss ({stats:?}): lower ppo.lr or raise ppo.max_grad_norm's strictness",
                    updates + 1
                )));
            }
            Ok(matches!(p.target_kl, Some(target) if stats[4] as f64 > 1.5 * target))
        };
        let ds = self.obs_dim;
        'epochs: for _ in 0..p.epochs {
            let mut perm: Vec<usize> = (0..total).collect();
            for i in (1..total).rev() {
                perm.swap(i, self.shuffle.below(i + 1));
            }
            for rows in perm.chunks(p.minibatch_size) {
                // the minibatch
                let m = rows.len();
                let mut a: Vec<f32> = rows.iter().map(|&i| adv[i]).collect();
                if p.normalize_advantage && m > 1 {
                    let mean = a.iter().map(|&v| v as f64).sum::<f64>() / m as f64;
                    let var =
                        a.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / (m - 1) as f64;
                    let sd = var.sqrt() + 1e-8;
                    a.iter_mut()
                        .for_each(|v| *v = ((*v as f64 - mean) / sd) as f32);
                }
                // Smoothness pairs: (row k of the minibatch, rollout row of the step after it in its episode).
                let pairs: Vec<(usize, usize)> = if p.smooth_coef > 0.0 {
                    rows.iter()
                        .enumerate()
                        .filter_map(|(k, &i)| next_of[i].map(|j| (k, j)))
                        .collect()
                } else {
                    Vec::new()
                };
                let successors: Vec<(usize, Vec<f32>)> = match &host_ac {
                    Some(_) => pairs
                        .iter()
                        .map(|&(k, j)| (k, r.obs[j * ds..(j + 1) * ds].to_vec()))
                        .collect(),
                    None => Vec::new(),
                };
                let (obs, actions) = (
                    gather_rows(&r.obs, rows, ds),
                    gather_rows(&r.actions, rows, da),
                );
                let (old_logp, old_values, returns) = (
                    gather_rows(&r.logp, rows, 1),
                    gather_rows(&r.values, rows, 1),
                    gather_rows(&ret, rows, 1),
                );
                let mb = Minibatch {
                    obs: &obs,
                    actions: &actions,
                    old_logp: &old_logp,
                    adv: &a,
                    old_values: &old_values,
                    returns: &returns,
                    successors: &successors,
                };
                // the loss, by the engine
                let (stats, step) = match &host_ac {
                    Some(h) => {
                        let (stats, grads) = h.loss(&mb, &coefs, p.threads);
                        (stats, Step::Host(grads))
                    }
                    None => {
                        let (input, leaf) = self.actor_input(
                            &r,
                            rows,
                            &obs,
                            &dev,
                            dpt_host.as_mut().map(|d| (d, 0)),
                        );
                        let next = (!pairs.is_empty()).then(|| {
                            let js: Vec<usize> = pairs.iter().map(|&(_, j)| j).collect();
                            self.actor_input(
                                &r,
                                &js,
                                &gather_rows(&r.obs, &js, ds),
                                &dev,
                                dpt_host.as_mut().map(|d| (d, 1)),
                            )
                        });
                        let next_leaf = next.as_ref().and_then(|(_, l)| l.clone());
                        let ks: Vec<usize> = pairs.iter().map(|&(k, _)| k).collect();
                        let (loss, stats) = tensor_loss(
                            &self.model,
                            &mb,
                            &input,
                            next.map(|(n, _)| (ks.as_slice(), n)),
                            &coefs,
                            &dev,
                        );
                        (stats, Step::Tensor(loss, [leaf, next_leaf]))
                    }
                };
                if check(&stats)? {
                    break 'epochs;
                }
                // the optimiser step (global gradient-norm clip, Adam)
                grad_norm = match step {
                    Step::Host(grads) => {
                        let h = host_ac.as_mut().expect("host engine");
                        self.optim
                            .step_host(lr, h.params_mut(), &grads, Some(p.max_grad_norm))
                    }
                    Step::Tensor(loss, leaves) => {
                        let g = loss.backward();
                        // The host engine's means: their gradient, carried through the DPT on the host.
                        let [a, b] = leaves.map(|t| t.and_then(|t| t.grad(&g)).map(host));
                        let mut grads = GradientsParams::from_grads(g, &self.model);
                        if let Some(d) = dpt_host.as_mut() {
                            d.register(&mut grads, [a.as_deref(), b.as_deref()]);
                        }
                        if self.updates < self.cfg.finetune.freeze_backbone_updates {
                            bsp_nn::optim::drop_grads(&mut grads, &self.backbone_params);
                        }
                        let (model, norm) =
                            self.optim
                                .step(lr, self.model.clone(), grads, Some(p.max_grad_norm));
                        self.model = model;
                        if let (Some(d), ActorNet::Dpt(a)) = (dpt_host.as_mut(), &self.model.actor)
                        {
                            d.refresh(a)?;
                        }
                        norm
                    }
                };
                for (s, v) in sums.iter_mut().zip(&stats) {
                    *s += *v as f64;
                }
                count += 1;
            }
        }
        if let Some(h) = host_ac {
            self.model = h.write_back(self.model.clone());
        }
        self.updates += 1;
        let c = count.max(1) as f64;
        let log_std: Vec<f64> = host(self.log_std(&self.model))
            .iter()
            .map(|&v| v as f64)
            .collect();
        let ep = finished.len();
        Ok(UpdateStats {
            update: self.updates,
            step: self.steps,
            episodic_return: (ep > 0)
                .then(|| finished.iter().map(|f| f.0).sum::<f64>() / ep as f64),
            episodic_length: (ep > 0)
                .then(|| finished.iter().map(|f| f.1 as f64).sum::<f64>() / ep as f64),
            episodes: ep,
            sps: (total * self.cfg.env.action_repeat) as f64 / start.elapsed().as_secs_f64(),
            policy_loss: sums[0] / c,
            value_loss: sums[1] / c,
            entropy_loss: sums[2] / c,
            smoothness_loss: sums[3] / c,
            approx_kl: sums[4] / c,
            clip_fraction: sums[5] / c,
            explained_variance: explained_variance(&r.values, &ret),
            log_std_mean: log_std.iter().sum::<f64>() / log_std.len() as f64,
            action_saturation: saturation_fraction(&r.env_actions),
            grad_norm,
            learning_rate: lr,
            minibatches: count,
            collect_seconds,
            update_seconds: start.elapsed().as_secs_f64() - collect_seconds,
        })
    }

    /// Deterministic evaluation: one episode on each eval env (their streams continue from the last evaluation),
    /// observations normalised with the current statistics, frozen.
    pub fn evaluate(&mut self) -> Result<EvalResult, AgentError> {
        let k = self.eval_envs.len();
        let (ds, da) = (self.obs_dim, self.act_dim);
        let mut infer = Acting::new(&self.model, self.cfg.ppo.engine, self.host_dpt()?);
        let dev = Device::flex();
        let mut ev = EvalEpisodes::start(&mut self.eval_envs)?;
        let mut history = self
            .history
            .as_ref()
            .map(|h| History::new(k, h.horizon, ds, da));
        while ev.running() {
            let norm = self.normalise(ev.obs());
            let window = self.windows(&norm, history.as_ref());
            let mean = infer.means(&norm, window.as_ref(), || {
                ActorInput::Window(window.as_ref().expect("DPT windows").input(&dev))
            });
            let act: Vec<f64> = mean
                .iter()
                .enumerate()
                .map(|(i, &m)| (m as f64).clamp(self.low[i % da], self.high[i % da]))
                .collect();
            if let Some(h) = &mut history {
                push_running(h, &ev, &norm, &act, ds, da);
            }
            ev.step(&mut self.eval_envs, &act)?;
        }
        Ok(ev.finish(self.steps))
    }
}
