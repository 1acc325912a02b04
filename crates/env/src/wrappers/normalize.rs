//! The observation-normalising wrapper (spec 4.1); the statistics are [`bsp_core::normalize`]'s.
use crate::control::{Env, EnvSpec, Reset, Transition};
use crate::error::EnvError;
pub use bsp_core::normalize::{ObsNormalizer, Welford};

/// Normalises the observations of one environment, updating the statistics with every observation seen unless
/// frozen.
pub struct NormalizeObservation<E: Env> {
    env: E,
    normalizer: ObsNormalizer,
    pub frozen: bool,
}

impl<E: Env> NormalizeObservation<E> {
    pub fn new(env: E, normalizer: ObsNormalizer) -> Result<Self, EnvError> {
        if normalizer.stats.dim() != env.spec().obs_dim {
            return Err(EnvError::Config(format!(
                "normaliser dimension {} does not match observation dimension {}",
                normalizer.stats.dim(),
                env.spec().obs_dim
            )));
        }
        Ok(Self {
            env,
            normalizer,
            frozen: false,
        })
    }

    pub fn normalizer(&self) -> &ObsNormalizer {
        &self.normalizer
    }

    fn apply(&mut self, obs: &mut [f64]) {
        if !self.frozen {
            self.normalizer.update(obs);
        }
        self.normalizer.normalize(obs);
    }
}

impl<E: Env> Env for NormalizeObservation<E> {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }
    fn reset(&mut self, seed: Option<u32>) -> Result<Reset, EnvError> {
        let mut r = self.env.reset(seed)?;
        self.apply(&mut r.obs);
        Ok(r)
    }
    fn step(&mut self, action: &[f64]) -> Result<Transition, EnvError> {
        let mut t = self.env.step(action)?;
        self.apply(&mut t.obs);
        Ok(t)
    }
}
