//! Explicit dead-end truncation (spec 4.3): ends an episode once it has sat still, earning nothing, for K steps.
use crate::control::{EndReason, Env, EnvSnapshot, EnvSpec, Reset, Transition};
use crate::error::EnvError;

/// When an episode counts as a dead end.
///
/// A step is *dead* when the observation norm changed by less than `obs_norm_delta` since the previous step.
/// Dead steps in a row form a run; the run is broken by a live step, or (when `cumulative_reward` is set) as soon
/// as the reward summed over the run reaches `cumulative_reward`. The episode is truncated on the `patience`-th
/// step of a run.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeadEndConfig {
    /// Apply the rule at all.
    pub enabled: bool,
    /// Largest change `| ||o_t|| - ||o_{t-1}|| |` that still counts as "no state change".
    pub obs_norm_delta: f64,
    /// Reward summed over a dead run that makes it live again; omit to ignore rewards (pretraining must not look
    /// at the task reward). Omitted in a configuration file it is unset, whatever `Default` says.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cumulative_reward: Option<f64>,
    /// K: consecutive dead steps that end the episode.
    pub patience: usize,
}

impl Default for DeadEndConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            obs_norm_delta: 1e-3,
            cumulative_reward: Some(1e-2),
            patience: 50,
        }
    }
}

impl DeadEndConfig {
    pub fn validate(&self) -> Result<(), EnvError> {
        if !(self.obs_norm_delta >= 0.0 && self.obs_norm_delta.is_finite()) {
            return Err(EnvError::Config(format!(
                "env.dead_end.obs_norm_delta must be a finite number >= 0, got {}",
                self.obs_norm_delta
            )));
        }
        if let Some(r) = self.cumulative_reward
            && (r.is_nan() || r < 0.0)
        {
            return Err(EnvError::Config(format!(
                "env.dead_end.cumulative_reward must be >= 0, got {r}"
            )));
        }
        if self.patience == 0 {
            return Err(EnvError::Config(
                "env.dead_end.patience (K) must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

pub struct DeadEndTruncation<E: Env> {
    env: E,
    cfg: DeadEndConfig,
    last_norm: f64,
    run_len: usize,
    run_reward: f64,
    ended: bool,
}

impl<E: Env> DeadEndTruncation<E> {
    pub fn new(env: E, cfg: DeadEndConfig) -> Result<Self, EnvError> {
        cfg.validate()?;
        Ok(Self {
            env,
            cfg,
            last_norm: 0.0,
            run_len: 0,
            run_reward: 0.0,
            ended: true,
        })
    }

    fn norm(obs: &[f64]) -> f64 {
        obs.iter().map(|x| x * x).sum::<f64>().sqrt()
    }
}

impl<E: Env> Env for DeadEndTruncation<E> {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }

    fn reset(&mut self, seed: Option<u32>) -> Result<Reset, EnvError> {
        let r = self.env.reset(seed)?;
        self.last_norm = Self::norm(&r.obs);
        self.run_len = 0;
        self.run_reward = 0.0;
        self.ended = false;
        Ok(r)
    }

    fn step(&mut self, action: &[f64]) -> Result<Transition, EnvError> {
        if self.ended {
            return Err(EnvError::NeedsReset);
        }
        let mut t = self.env.step(action)?;
        if t.done() {
            self.ended = true;
            return Ok(t);
        }
        if !self.cfg.enabled {
            // Switched off: a pass-through (the env builder leaves the wrapper out instead; this keeps a wrapper
            // built directly from a disabled configuration from applying the rule anyway).
            return Ok(t);
        }
        let norm = Self::norm(&t.obs);
        let mut dead = (norm - self.last_norm).abs() < self.cfg.obs_norm_delta;
        self.last_norm = norm;
        if dead {
            self.run_reward += t.reward;
            if let Some(limit) = self.cfg.cumulative_reward {
                dead = self.run_reward < limit;
            }
        }
        if dead {
            self.run_len += 1;
        } else {
            self.run_len = 0;
            self.run_reward = 0.0;
        }
        if self.run_len >= self.cfg.patience {
            t.truncated = true;
            t.info.end = Some(EndReason::DeadEnd);
            self.ended = true;
        }
        Ok(t)
    }

    fn snapshot(&self) -> Result<EnvSnapshot, EnvError> {
        Ok(EnvSnapshot {
            dead_end: Some((self.last_norm, self.run_len, self.run_reward, self.ended)),
            ..self.env.snapshot()?
        })
    }

    fn restore(&mut self, s: &EnvSnapshot) -> Result<(), EnvError> {
        let (last_norm, run_len, run_reward, ended) = s.dead_end.ok_or_else(|| {
            EnvError::Config(
                "the checkpointed environment had no dead-end truncation, this one has".into(),
            )
        })?;
        self.env.restore(&EnvSnapshot {
            dead_end: None,
            ..s.clone()
        })?;
        (self.last_norm, self.run_len, self.run_reward, self.ended) =
            (last_norm, run_len, run_reward, ended);
        Ok(())
    }
}
