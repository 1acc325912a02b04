//! PPO as in Stable-Baselines3 (clipped surrogate, GAE with truncations bootstrapped, advantage normalisation per
//! minibatch, optional value clipping, global gradient-norm clip, optional target-KL stop, linear LR option) with
//! the method's additions: the tanh soft-clipped log-std (spec 4.5), the entropy and smoothness terms of spec 4.2,
//! Welford observation normalisation (spec 4.1) and a DPT actor over per-env history.
//!
//! Layout: `update` (the actor's input, one iteration: collection, then epochs x minibatches of updates);
//! construction, state, collection and evaluation here.
mod update;

use crate::burn_nets::{ActorCritic, ActorInput, ActorNet, DptActor, Mlp};
use crate::config::{ActorKind, Engine, RunConfig, Schedule};
use crate::dpt_host::HostDptActor;
use crate::error::AgentError;
use crate::eval::{EvalEpisodes, EvalResult, push_running};
use crate::gae::{GaeInput, explained_variance, gae};
use crate::history::{History, WindowBatchHost};
use crate::host_mlp::Net;
use crate::loss::{LossCoefs, Means, Minibatch, tensor_step};
use crate::policy::{host, randn, saturation_fraction, tensor1, tensor2};
use crate::ppo_host::HostActorCritic;
use crate::pretrained::{Pretrained, check_pretrained};
use crate::rollout::{Recorder, Segment};
use bsp_core::{ObsNormalizer, RandomState, Welford, derive_seed};
use bsp_env::{TaskId, VecEnv};
use bsp_nn::optim::BurnAdam;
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

/// Rows `rows` of the row-major `[_, width]` array `v`, in that order.
fn gather_rows(v: &[f32], rows: &[usize], width: usize) -> Vec<f32> {
    rows.iter()
        .flat_map(|&i| v[i * width..(i + 1) * width].iter().copied())
        .collect()
}

/// The networks as used for acting: host copies of the MLPs (batched gemm forward passes, for either engine), the
/// tensor model or the DPT host engine for the DPT actor.
struct Acting {
    model: ActorCritic,
    actor: Option<Net>,
    dpt: Option<HostDptActor>,
    critic: Net,
}

impl Acting {
    fn new(model: &ActorCritic, dpt: Option<HostDptActor>) -> Self {
        let model = model.valid();
        Self {
            actor: match &model.actor {
                ActorNet::Mlp(m) => Some(m.host()),
                ActorNet::Dpt(_) => None,
            },
            dpt,
            critic: model.critic.host(),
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
            (Some(m), _) => m.output(norm),
            (None, Some(d)) => d.means(window.expect("DPT windows"), 0),
            (None, None) => host(self.model.actor.forward(&input())),
        }
    }

    fn values(&self, norm: &[f32]) -> Vec<f32> {
        self.critic.output(norm)
    }
}

/// A minibatch's loss waiting for its optimiser step: the host engine's gradients, or the tensor engine's surrogate
/// (its gradients by autodiff) and the loss's gradient with respect to the means the DPT host engine computed (the
/// minibatch's, its successors').
enum Step {
    Host(Vec<Vec<f32>>),
    Tensor(Tensor<1>, [Option<Vec<f32>>; 2]),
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
    optim: BurnAdam,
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
        let envs = crate::eval::train_envs(&cfg.env, p.n_envs, cfg.seed, p.threads)?;
        let eval_envs =
            crate::eval::eval_envs(&cfg.env, cfg.eval.episodes, cfg.seed, p.threads, true)?;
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
        let mut optim = BurnAdam::new(p.adam_eps);
        let mut normalizer = ObsNormalizer::new(ds, Some(p.obs_clip), 1e-8)?;
        match (pretrained, cfg.finetune.pretrained()) {
            (Some(p), Some(_)) => {
                // Stage 2 (spec 3.3): the pretrained backbone and the normaliser it was trained with; the action
                // head and the critic stay fresh.
                check_pretrained(
                    &p,
                    &cfg.actor.dpt.with_dims(ds, da),
                    &cfg.env.task,
                    spec.body,
                )?;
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

    pub fn optimizer(&self) -> &BurnAdam {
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
                    &cfg.actor.dpt.with_dims(ds, da),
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
        let mut infer = Acting::new(&self.model, self.host_dpt()?);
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

    /// Deterministic evaluation: one episode on each eval env (their streams continue from the last evaluation),
    /// observations normalised with the current statistics, frozen.
    pub fn evaluate(&mut self) -> Result<EvalResult, AgentError> {
        let k = self.eval_envs.len();
        let (ds, da) = (self.obs_dim, self.act_dim);
        let mut infer = Acting::new(&self.model, self.host_dpt()?);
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
