//! The held-out probe: random-policy trajectories of the body with fixed windows and masks, the yardstick of
//! every run of that body.
use super::PretrainConfig;
use crate::error::PipelineError;
use bsp_agents::rollout::{collect_segments, random_actions};
use bsp_core::{ObsNormalizer, RandomState, derive_seed};
use bsp_data::{TrajectoryBuffer, Window};
use bsp_env::{EnvSpec, VecEnv};
use bsp_nn::heldout::{BodyProbe, ProbeErrors};
use bsp_nn::host::dpt::{HostDpt, Workspace};
use bsp_nn::{Dpt, MaskConfig, WindowBatch, masked_reconstruction_loss, sample_token_mask};
use burn::tensor::Device;

/// Held-out random-policy trajectories with fixed windows and masks.
pub(super) struct Probe {
    /// The windows of the next-state errors (1 step and k steps open loop) and the units of every error.
    pub(super) body: BodyProbe,
    /// The masked-reconstruction windows (the same windows) with their fixed masks.
    pub(super) chunks: Vec<(Vec<Window>, Vec<bool>)>,
}

/// What the probe measured of a model.
pub(super) struct ProbeResult {
    pub(super) mlm: f64,
    pub(super) errors: ProbeErrors,
}

impl Probe {
    pub(super) fn new(cfg: &PretrainConfig, spec: &EnvSpec) -> Result<Self, PipelineError> {
        let p = &cfg.probe;
        let mut envs = VecEnv::from_config(&cfg.env, p.episodes, p.seed, 1)?;
        let mut rng = RandomState::new(derive_seed(p.seed, "probe-actions", 0));
        let mut identity = ObsNormalizer::new(spec.obs_dim, None, 1e-8)?;
        let segments =
            collect_segments(&mut envs, bsp_env::TIME_LIMIT_STEPS, &mut identity, |obs| {
                random_actions(spec, obs.len() / spec.obs_dim, &mut rng)
            })?;
        let total: usize = segments.iter().map(|s| s.episode.steps()).sum();
        let mut buffer = TrajectoryBuffer::new(total);
        for s in segments {
            buffer.push(s.episode)?;
        }
        let mut wrng = RandomState::new(derive_seed(p.seed, "probe-windows", 0));
        let body = BodyProbe::new(buffer, p.windows, cfg.dpt_train.windows, p.k, &mut wrng);
        let chunks = body
            .windows
            .chunks(256)
            .map(|c| {
                let l = c.iter().map(|w| w.len).max().unwrap_or(1);
                let valid: Vec<usize> = c.iter().map(|w| w.len).collect();
                let mask =
                    sample_token_mask(&valid, l, cfg.dpt_train.mask.ratio, || wrng.random_sample());
                (c.to_vec(), mask)
            })
            .collect();
        Ok(Self { body, chunks })
    }

    /// The held-out MLM loss (burn) and next-state errors (the host engine, `host`: the model's weights) of
    /// `model`.
    pub(super) fn evaluate(
        &self,
        model: &Dpt,
        host: &HostDpt,
        ws: &mut Workspace,
        normalizer: &ObsNormalizer,
        mask: &MaskConfig,
    ) -> ProbeResult {
        let dev = Device::flex();
        let (mut mlm, mut n) = (0.0, 0usize);
        for (windows, m) in &self.chunks {
            let b = WindowBatch::gather(&self.body.buffer, windows, Some(normalizer));
            let input = b.input(Some(m.clone()), false, &dev);
            mlm += bsp_agents::policy::host(masked_reconstruction_loss(model, &input, mask))[0]
                as f64
                * b.batch as f64;
            n += b.batch;
        }
        ProbeResult {
            mlm: mlm / n.max(1) as f64,
            errors: self.body.evaluate(host, ws, normalizer),
        }
    }
}
