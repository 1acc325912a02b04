//! The held-out probe: random-policy trajectories of the body with fixed windows and masks, the yardstick of
//! every run of that body.
use super::PretrainConfig;
use crate::error::PipelineError;
use bsp_agents::rollout::{collect_segments, random_actions};
use bsp_core::{ObsNormalizer, RandomState, Welford, derive_seed};
use bsp_data::{TrajectoryBuffer, Window};
use bsp_env::{EnvSpec, VecEnv};
use bsp_nn::{
    Dpt, MaskConfig, WindowBatch, masked_reconstruction_loss, next_state_prediction,
    sample_token_mask,
};
use burn::tensor::Device;

/// Held-out random-policy trajectories with fixed windows and masks.
pub(super) struct Probe {
    pub(super) buffer: TrajectoryBuffer,
    pub(super) chunks: Vec<(Vec<Window>, Vec<bool>)>,
    pub(super) mean: Vec<f64>,
    pub(super) std: Vec<f64>,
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
        let mut stats = Welford::new(spec.obs_dim);
        for s in segments {
            for t in 0..=s.episode.steps() {
                let o: Vec<f64> = s.episode.obs_at(t).iter().map(|&x| x as f64).collect();
                stats.update(&o);
            }
            buffer.push(s.episode)?;
        }
        let mut wrng = RandomState::new(derive_seed(p.seed, "probe-windows", 0));
        let windows = buffer.sample(p.windows, cfg.dpt_train.windows, &mut wrng);
        let chunks = windows
            .chunks(256)
            .map(|c| {
                let l = c.iter().map(|w| w.len).max().unwrap_or(1);
                let valid: Vec<usize> = c.iter().map(|w| w.len).collect();
                let mask =
                    sample_token_mask(&valid, l, cfg.dpt_train.mask.ratio, || wrng.random_sample());
                (c.to_vec(), mask)
            })
            .collect();
        let std = stats
            .variance()
            .iter()
            .map(|v| v.sqrt().max(1e-6))
            .collect();
        Ok(Self {
            buffer,
            chunks,
            mean: stats.mean.clone(),
            std,
        })
    }

    /// (MLM loss, next-state error, copy-last error) of `model` on the held-out windows.
    pub(super) fn evaluate(
        &self,
        model: &Dpt,
        normalizer: &ObsNormalizer,
        mask: &MaskConfig,
    ) -> (f64, f64, f64) {
        let dev = Device::flex();
        let (mut mlm, mut err, mut copy, mut n) = (0.0, 0.0, 0.0, 0usize);
        let (mu, var): (Vec<f64>, Vec<f64>) =
            (normalizer.stats.mean.clone(), normalizer.stats.variance());
        for (windows, m) in &self.chunks {
            let b = WindowBatch::gather(&self.buffer, windows, Some(normalizer));
            let input = b.input(Some(m.clone()), false, &dev);
            mlm += bsp_agents::policy::host(masked_reconstruction_loss(model, &input, mask))[0]
                as f64
                * b.batch as f64;
            let pred =
                bsp_agents::policy::host(next_state_prediction(model, &b.input(None, true, &dev)));
            let raw = WindowBatch::gather(&self.buffer, windows, None);
            let ds = b.obs_dim;
            for i in 0..b.batch {
                let (l, next) = (raw.len, &raw.next_states[i * ds..(i + 1) * ds]);
                let last = &raw.states[(i * l + l - 1) * ds..(i * l + l) * ds];
                for j in 0..ds {
                    // The prediction back in raw units, then in the probe's std units.
                    let p = pred[i * ds + j] as f64 * (var[j] + normalizer.epsilon).sqrt() + mu[j];
                    err += ((p - next[j] as f64) / self.std[j]).powi(2);
                    copy += ((last[j] as f64 - next[j] as f64) / self.std[j]).powi(2);
                }
            }
            n += b.batch;
        }
        let n = n.max(1) as f64;
        (mlm / n, err / n, copy / n)
    }
}
