//! Stage 1 (spec 3.2, 3.2.3, 4.1-4.3, 5.1): reward-free curiosity pretraining of the DPT on one body.
//!
//! Rounds of: (a) collect `collect.n_envs x collect.n_steps` steps with the exploration agent on the body's tasks
//! (cycled uniformly per episode, dead-end truncation on, Welford-normalised observations); (b) store the episodes
//! whole in the trajectory buffer; (c) train the DPT by masked reconstruction on variable-length windows; (d)
//! compute the intrinsic reward `||DPT(tau_{t-h+1:t})_{s_{t+1}} - s_{t+1}||^2` with the current DPT; (e) update the
//! agent on those rewards. The task reward the envs return is dropped where it is received: it is never stored,
//! never given to the agent or to the DPT, and never read by the dead-end rule (validated). The one exception is
//! the full-observation ablation of spec 6.4a, which must be asked for by name: `env.reward_in_obs = true` puts the
//! reward into the state the DPT reads, and `intrinsic.task_reward_weight > 0` adds it to the PPO explorer's.
//!
//! Every round builds fresh envs from the seed stream `("pretrain-envs", round)` and restarts the agent's noise
//! streams from the round index; episodes still running when a round's collection ends are cut there (stored with
//! no end reason, bootstrapped by PPO). So the state at a round boundary is fully in the checkpoint (weights,
//! optimiser moments, normalisers, buffer, counters) and a resumed run is bit-identical to an uninterrupted one.
mod checkpoint;
mod config;
mod coverage;
mod heldout;
mod learner;
mod run;

pub use checkpoint::{load_module, save_module};
pub use config::{
    Algo, CollectConfig, DptTrainConfig, IntrinsicConfig, PretrainConfig, ProbeConfig,
    RandomActions, RandomConfig, RewardNorm, Score, TINY, resolve,
};
pub use coverage::knn_entropy;
pub use learner::{observe_rewards, scaled_reward};
pub use run::{Event, run};

use crate::error::PipelineError;
use bsp_agents::ddpg::{Ddpg, DdpgStats};
use bsp_agents::policy::saturation_fraction;
use bsp_agents::ppo::Ppo;
use bsp_agents::rollout::{collect_segments, random_actions};
use bsp_core::{ObsNormalizer, RandomState, Welford, derive_seed};
use bsp_data::TrajectoryBuffer;
use bsp_env::{EndReason, EnvSpec, VecEnv};
use bsp_nn::host::dpt::{HostDpt, Workspace};
use bsp_nn::optim::BurnAdam;
use bsp_nn::{Dpt, DptConfig};
use burn::module::Module;
use burn::tensor::Device;
use heldout::Probe;
use learner::{Absorbed, Learner};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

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
    /// The same `probe.k` steps ahead open loop ([`bsp_nn::heldout`]), on the held-out windows with k steps after
    /// them, and copy-last at k.
    #[serde(default)]
    pub next_state_k_heldout: f64,
    #[serde(default)]
    pub copy_last_k_heldout: f64,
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

impl RoundMetrics {
    /// The held-out 1-step error in units of copy-last's (stage 1's headline number: below 1, the DPT predicts the
    /// next state better than "no change" does).
    pub fn vs_copy_last(&self) -> f64 {
        self.next_state_error_heldout / self.copy_last_error_heldout
    }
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
        let dpt_config = cfg.dpt.with_dims(ds, da);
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
        let host = Learner::host_for(&cfg, &dpt, &dpt_config)?;
        let learner = Learner {
            host,
            optim: BurnAdam::new(cfg.dpt_train.adam_eps)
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
                let w = self.cfg.intrinsic.task_reward_weight as f32;
                let stats = ppo.iterate_with(|segments, normalizer| {
                    let a = learner.absorb(&segments, normalizer, r)?;
                    let mut rewards = vec![0.0f32; total_rows];
                    for (s, rs) in segments.iter().zip(&a.rewards) {
                        for (k, (&row, &x)) in s.rows.iter().zip(rs).enumerate() {
                            rewards[row] = if w > 0.0 {
                                // The full-observation ablation: the task reward the segment kept, weighted.
                                learner.scale(x) + w * s.episode.rewards[k]
                            } else {
                                learner.scale(x)
                            };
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
                let cfg = &self.cfg;
                let (a, (st, secs)) = learner.absorb_with(&segments, normalizer, r, |learner| {
                    let ta = Instant::now();
                    let mut rng = RandomState::new(derive_seed(cfg.seed, "ddpg-sample", r as u64));
                    let mut st = DdpgStats::default();
                    let n = cfg.ddpg.updates_per_round;
                    for _ in 0..n {
                        let b = learner.sample_transitions(
                            cfg.ddpg.batch_size,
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
                    Ok((st, ta.elapsed().as_secs_f64()))
                })?;
                absorbed = a;
                segments_seen = segments;
                seconds.agent = secs;
                serde_json::to_value(&st).expect("stats serialise")
            }
            Explorer::Random { normalizer } => {
                let tc = Instant::now();
                let mut rng =
                    RandomState::new(derive_seed(self.cfg.seed, "random-actions", r as u64));
                let spec = &self.spec;
                let (kind, std) = (self.cfg.random.actions, self.cfg.ppo.log_std_init.exp());
                let segments =
                    collect_segments(&mut envs, self.cfg.collect.n_steps, normalizer, |obs| {
                        let rows = obs.len() / spec.obs_dim;
                        match kind {
                            RandomActions::Uniform => random_actions(spec, rows, &mut rng),
                            RandomActions::Gaussian => gaussian_actions(spec, rows, std, &mut rng),
                        }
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
        let probed = {
            let l = &mut self.learner;
            let valid = l.dpt.valid();
            match &mut l.host {
                Some(h) => l.probe.evaluate(
                    &valid,
                    &h.net,
                    &mut h.ws,
                    normalizer,
                    &self.cfg.dpt_train.mask,
                ),
                None => {
                    let host = HostDpt::from_burn(&valid, &self.dpt_config, true)?;
                    let mut ws = Workspace::new(self.cfg.dpt_train.threads);
                    l.probe
                        .evaluate(&valid, &host, &mut ws, normalizer, &self.cfg.dpt_train.mask)
                }
            }
        };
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
                let units = &self.learner.probe.body;
                pts.push((o[j] as f64 - units.mean[j]) / units.std[j]);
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
            mlm_loss_heldout: probed.mlm,
            next_state_error_heldout: probed.errors.next_state,
            copy_last_error_heldout: probed.errors.copy_last,
            next_state_k_heldout: *probed.errors.k_step.last().expect("k >= 1"),
            copy_last_k_heldout: *probed.errors.k_copy_last.last().expect("k >= 1"),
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
}

/// `rows` actions with every component N(0, std^2) clipped to its bounds: the PPO explorer's initial action
/// distribution (`random.actions = "gaussian"`).
pub fn gaussian_actions(spec: &EnvSpec, rows: usize, std: f64, rng: &mut RandomState) -> Vec<f64> {
    (0..rows * spec.act_dim)
        .map(|i| {
            let j = i % spec.act_dim;
            (std * rng.normal()).clamp(spec.action_low[j], spec.action_high[j])
        })
        .collect()
}

fn io(path: &Path, e: impl std::fmt::Display) -> PipelineError {
    PipelineError::file(path, e)
}
