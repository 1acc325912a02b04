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
//!
//! Layout: `config` (the run configuration, sizes, presets), [`world_model`] (the networks, the losses and
//! their gradients), `update` (the optimisers' steps on them), `state` (weights, checkpoints, resume), [`mppi`]
//! (planning), [`buffer`], [`math`]; the agent (acting, the loop, evaluation) here.
pub mod buffer;
mod config;
pub mod math;
pub mod mppi;
mod state;
mod update;
pub mod world_model;

pub use config::*;
pub use state::TdState;
pub use world_model::WorldModelGrads;

use crate::checkpoint::FlatNet;
use crate::config::{EvalConfig, keyed, require_counts, require_nonnegative, require_positive};
use crate::error::AgentError;
use crate::eval::{EvalEpisodes, EvalResult};
use crate::host_mlp::{Acts, Net};
use crate::sac::concat_rows;
use bsp_core::{RandomState, derive_seed};
use bsp_env::VecEnv;
use bsp_env::wrappers::EnvConfig;
use bsp_nn::host::adam::BlockAdam;
use buffer::{Episode, EpisodeBuffer, Slices};
use math::{RunningScale, Support, two_of};
use mppi::MppiConfig;
use std::path::Path;
use std::time::Instant;
pub use world_model::{PiGrads, WorldModel};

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
    /// The means over the iteration's updates.
    #[serde(flatten)]
    pub info: UpdateInfo,
    pub pi_scale: f64,
    pub plan_seconds: f64,
    pub update_seconds: f64,
}

per_update! {
    /// One update's numbers.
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

/// The random streams of a run, each from the root seed.
#[derive(Clone, Debug)]
pub struct Streams {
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
    /// The networks and what they compute.
    pub model: WorldModel,
    /// Encoder, dynamics, reward, then one per Q function.
    opt: Vec<BlockAdam>,
    opt_pi: BlockAdam,
    pub scale: RunningScale,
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
    low: Vec<f64>,
    high: Vec<f64>,
}

/// `0.5 ln(2 pi)`, the authors' constant in the Gaussian log-prob.
const HALF_LOG_2PI: f32 = 0.918_938_5;

impl TdMpc2 {
    pub fn new(cfg: TdRunConfig) -> Result<Self, AgentError> {
        cfg.validate()?;
        let envs = crate::eval::train_envs(&cfg.env, 1, cfg.seed, 1)?;
        let eval_envs = crate::eval::eval_envs(&cfg.env, cfg.eval.episodes, cfg.seed, 1, false)?;
        let spec = envs.spec().clone();
        let (ds, da) = (spec.obs_dim, spec.act_dim);
        let t = &cfg.tdmpc2;
        let mut init = RandomState::new(derive_seed(cfg.seed, "tdmpc2-init", 0));
        let episode_len = spec.time_limit;
        let model = WorldModel::new(&cfg, ds, da, episode_len, &mut init);
        let opt = [&model.enc, &model.dynamics, &model.reward]
            .into_iter()
            .chain(model.qs.iter())
            .map(|n| BlockAdam::new(n.params.len(), 1e-8, 0.0))
            .collect();
        let opt_pi = BlockAdam::new(model.pi.params.len(), 1e-5, 0.0);
        let seed_steps = t.seed_steps.unwrap_or((5 * episode_len).max(1000));
        Ok(Self {
            model,
            opt,
            opt_pi,
            scale: RunningScale::default(),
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
            low: spec.action_low.clone(),
            high: spec.action_high.clone(),
            cfg,
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.model.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.model.act_dim
    }

    fn env_action(&self, a: &[f32]) -> Vec<f64> {
        crate::policy::to_bounds(a, &self.low, &self.high)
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
        let z = self.model.enc.output(&x);
        let mut acts = Acts::default();
        if !self.cfg.tdmpc2.plan {
            let o = self
                .model
                .pi_forward(&z, &mut acts, (!eval_mode).then_some(&mut *rng));
            return if eval_mode { o.mean } else { o.action };
        }
        let c = self.cfg.mppi();
        let (h, p, da, l) = (
            c.horizon,
            c.pi_trajs,
            self.model.act_dim,
            self.model.dims.latent_dim,
        );
        let mut pi_actions = vec![0.0f32; h * p * da];
        if p > 0 {
            let mut zz = z.repeat(p);
            for t in 0..h {
                let a = self.model.pi_forward(&zz, &mut acts, Some(rng)).action;
                if t + 1 < h {
                    zz = self.model.dynamics.output(&concat_rows(&zz, l, &a, da));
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
            |a| self.model.estimate_value(&z, a, &mut vr),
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
        Ok(self.plan_training())
    }

    /// The training action for the current observation: the planner (or the policy prior) with the warm start of
    /// the previous decision and the planning stream.
    fn plan_training(&mut self) -> Vec<f32> {
        let mut pm = self.prev_mean.take();
        let mut rng = std::mem::replace(&mut self.rng.plan, RandomState::new(0));
        let obs = self.obs.clone();
        let a = self.act(&obs, &mut pm, &mut rng, false);
        self.rng.plan = rng;
        self.prev_mean = pm;
        a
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
        let (ds, da) = (self.model.obs_dim, self.model.act_dim);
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
            self.plan_training()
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
        let k = finished.len();
        Ok(TdStats {
            update: self.iterations,
            step: self.steps,
            gradient_steps: self.gradient_steps,
            episodic_return: (k > 0).then(|| finished.iter().sum::<f64>() / k as f64),
            episodes: k,
            sps: (self.steps - steps0) as f64 / start.elapsed().as_secs_f64(),
            info: UpdateInfo::mean(&infos),
            pi_scale: self.scale.value as f64,
            plan_seconds: plan_s,
            update_seconds: upd_s,
        })
    }

    /// Evaluation as the authors': one episode per eval env, acting with `eval_mode` (the planner's mean elite
    /// without the final noise, or the policy prior's mean).
    pub fn evaluate(&mut self) -> Result<EvalResult, AgentError> {
        let k = self.eval_envs.len();
        let da = self.model.act_dim;
        let ds = self.model.obs_dim;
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
}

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
