//! The DPT side of a round: the buffer, the DPT's training and the intrinsic reward of every new transition.
use super::{IntrinsicConfig, PretrainConfig, Probe, RewardNorm, Score};
use crate::error::PipelineError;
use bsp_agents::ddpg::TransitionBatch;
use bsp_agents::rollout::Segment;
use bsp_core::{ObsNormalizer, RandomState, Welford, derive_seed};
use bsp_data::{TrajectoryBuffer, Window};
use bsp_env::EndReason;
use bsp_nn::intrinsic::{rewards_for_windows, window_for};
use bsp_nn::optim::BurnAdam;
use bsp_nn::train::{UpdateSpec, dpt_update};
use bsp_nn::{Dpt, HostLearner};
use burn::module::Module;
use burn::tensor::Device;
use std::time::Instant;

/// The DPT, its optimiser, the buffer and the intrinsic-reward statistics: everything but the explorer.
pub(super) struct Learner {
    pub(super) cfg: PretrainConfig,
    pub(super) dpt: Dpt,
    pub(super) optim: BurnAdam,
    pub(super) buffer: TrajectoryBuffer,
    pub(super) intrinsic_stats: Welford,
    pub(super) probe: Probe,
    pub(super) updates: usize,
    pub(super) device: Device,
    /// The DPT on the host engine (`dpt_train.engine = "host"`), its AdamW in place of `optim`; `dpt` is brought up
    /// to date after every round's updates.
    pub(super) host: Option<HostLearner>,
}

/// What absorbing one round's episodes measured.
#[derive(Default)]
pub(super) struct Absorbed {
    pub(super) mlm: f64,
    pub(super) loss: f64,
    pub(super) rewards: Vec<Vec<f32>>,
    pub(super) dpt_seconds: f64,
    pub(super) intrinsic_seconds: f64,
}

impl Learner {
    /// The host engine of `dpt` when `dpt_train.engine` asks for it.
    pub(super) fn host_for(
        cfg: &PretrainConfig,
        dpt: &Dpt,
        dpt_config: &bsp_nn::DptConfig,
    ) -> Result<Option<HostLearner>, PipelineError> {
        let t = &cfg.dpt_train;
        Ok(HostLearner::for_engine(
            t.engine,
            dpt,
            dpt_config,
            t.threads,
            t.adam_eps,
            t.weight_decay,
        )?)
    }

    /// Steps (b)-(d) of a round: store the episodes (task reward dropped), train the DPT, and the intrinsic reward
    /// of every new transition (raw, per segment) under the DPT from before those updates
    /// (`intrinsic.score = "before_update"`) or after them.
    pub(super) fn absorb(
        &mut self,
        segments: &[Segment],
        normalizer: &ObsNormalizer,
        round: usize,
    ) -> Result<Absorbed, PipelineError> {
        self.absorb_with(segments, normalizer, round, |_| Ok(()))
            .map(|(a, ())| a)
    }

    /// [`Learner::absorb`] with `agent` run on the learner between scoring and the DPT's updates when the
    /// rewards are scored before them (DDPG's updates, whose sampled rewards then come from the DPT that has
    /// not trained on the round's transitions either), after the updates otherwise.
    pub(super) fn absorb_with<T>(
        &mut self,
        segments: &[Segment],
        normalizer: &ObsNormalizer,
        round: usize,
        agent: impl FnOnce(&mut Self) -> Result<T, PipelineError>,
    ) -> Result<(Absorbed, T), PipelineError> {
        let mut out = Absorbed::default();
        for s in segments {
            let mut e = s.episode.clone();
            e.rewards.iter_mut().for_each(|r| *r = 0.0);
            self.buffer.push(e)?;
        }
        let done = if self.cfg.intrinsic.score == Score::BeforeUpdate {
            self.score(segments, normalizer, &mut out)?;
            let done = agent(self)?;
            self.train_dpt(normalizer, round, &mut out)?;
            done
        } else {
            self.train_dpt(normalizer, round, &mut out)?;
            self.score(segments, normalizer, &mut out)?;
            agent(self)?
        };
        Ok((out, done))
    }

    /// The round's `dpt_train.updates_per_round` DPT updates on the buffer; their mean losses and time into `out`.
    fn train_dpt(
        &mut self,
        normalizer: &ObsNormalizer,
        round: usize,
        out: &mut Absorbed,
    ) -> Result<(), PipelineError> {
        let t0 = Instant::now();
        let tc = self.cfg.dpt_train.clone();
        let mut rng = RandomState::new(derive_seed(self.cfg.seed, "dpt-train", round as u64));
        let spec = UpdateSpec {
            batch: tc.batch,
            windows: tc.windows,
            mask: &tc.mask,
            next_state_weight: tc.next_state_weight,
            query_masked: tc.query_masked,
        };
        for _ in 0..tc.updates_per_round {
            let non_finite = |value: f64| {
                PipelineError::NonFinite(format!(
                    "DPT loss became {value} at update {} (round {}): lower dpt_train.lr or set \
                     dpt_train.max_grad_norm",
                    self.updates + 1,
                    round + 1
                ))
            };
            let lr = self.cfg.dpt_lr(self.updates);
            let (loss, recon) = match &mut self.host {
                Some(h) => h
                    .update(
                        &self.buffer,
                        normalizer,
                        &mut rng,
                        &spec,
                        lr,
                        tc.max_grad_norm,
                    )
                    .map_err(non_finite)?,
                None => {
                    let update = dpt_update(
                        &self.dpt,
                        &self.buffer,
                        normalizer,
                        &mut rng,
                        &spec,
                        &self.device,
                    )
                    .map_err(non_finite)?;
                    let (dpt, _) =
                        self.optim
                            .step(lr, self.dpt.clone(), update.grads, tc.max_grad_norm);
                    self.dpt = dpt;
                    (update.loss, update.recon)
                }
            };
            self.updates += 1;
            out.loss += loss / tc.updates_per_round as f64;
            out.mlm += recon / tc.updates_per_round as f64;
        }
        if let Some(h) = &self.host {
            self.dpt = h.sync(self.dpt.clone())?;
        }
        out.dpt_seconds = t0.elapsed().as_secs_f64();
        Ok(())
    }

    /// The raw intrinsic reward of every transition of the round's `segments` (the buffer's newest episodes) under
    /// the DPT as it is now, into `out`; the normaliser's statistics take them in (`intrinsic.normalize`).
    fn score(
        &mut self,
        segments: &[Segment],
        normalizer: &ObsNormalizer,
        out: &mut Absorbed,
    ) -> Result<(), PipelineError> {
        let t1 = Instant::now();
        let k = segments.len();
        let first = self.buffer.episodes().len() - k;
        for (i, s) in segments.iter().enumerate() {
            let windows: Vec<Window> = (0..s.episode.steps())
                .map(|t| window_for(first + i, t, self.cfg.intrinsic.horizon))
                .collect();
            let r = self.rewards(&windows, normalizer)?;
            observe_rewards(&mut self.intrinsic_stats, &r, &self.cfg.intrinsic);
            out.rewards.push(r);
        }
        out.intrinsic_seconds = t1.elapsed().as_secs_f64();
        Ok(())
    }

    /// The raw intrinsic reward of each window's transition under the current DPT, on its engine.
    fn rewards(
        &mut self,
        windows: &[Window],
        normalizer: &ObsNormalizer,
    ) -> Result<Vec<f32>, PipelineError> {
        let batch = self.cfg.intrinsic.batch;
        Ok(match &mut self.host {
            Some(h) => h.rewards(&self.buffer, windows, Some(normalizer), batch),
            None => rewards_for_windows(
                &self.dpt.valid(),
                &self.buffer,
                windows,
                Some(normalizer),
                batch,
                &Device::flex(),
            )?,
        })
    }

    /// The reward the agent is given for raw intrinsic reward `r`.
    pub(super) fn scale(&self, r: f32) -> f32 {
        scaled_reward(&self.intrinsic_stats, r, self.cfg.intrinsic.normalize)
    }

    /// `b` transitions uniform over the buffer, observations normalised, rewards the intrinsic reward under the
    /// current DPT computed now (spec 3.2: "rewards replaced ... at sampling time").
    pub(super) fn sample_transitions(
        &mut self,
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
        let raw = self.rewards(&windows, normalizer)?;
        let eps = self.buffer.episodes();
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

/// Takes one segment's raw rewards (in order) into the normaliser's running statistics: the rewards themselves
/// (`reward`), or the discounted intrinsic return after each of them, `R_t = gamma R_{t-1} + r_t` from `R = 0` at
/// the segment's start (`return`, RND's `RewardForwardFilter`). `none` keeps the rewards' statistics too (read by
/// nothing, kept so that checkpoints stay what they were).
pub fn observe_rewards(stats: &mut Welford, rewards: &[f32], cfg: &IntrinsicConfig) {
    match cfg.normalize {
        RewardNorm::None | RewardNorm::Reward => {
            rewards.iter().for_each(|&r| stats.update(&[r as f64]))
        }
        RewardNorm::Return => {
            let mut ret = 0.0f64;
            for &r in rewards {
                ret = cfg.gamma * ret + r as f64;
                stats.update(&[ret]);
            }
        }
    }
}

/// `r` as the agent sees it: divided by the running std of `stats` (the population std, plus 1e-8 under the root),
/// or as it is for `none`.
pub fn scaled_reward(stats: &Welford, r: f32, norm: RewardNorm) -> f32 {
    match norm {
        RewardNorm::None => r,
        RewardNorm::Reward | RewardNorm::Return => {
            (r as f64 / (stats.variance()[0] + 1e-8).sqrt()) as f32
        }
    }
}
