//! The Gaussian policy's pieces: the tanh soft clip of the log-std (spec 4.5), log-probabilities and entropy of a
//! diagonal Gaussian, the smoothness (jerk) penalty of spec 4.2 and the action-saturation fraction of spec 5.2.
use crate::error::AgentError;
use burn::tensor::{Tensor, TensorData};

const LOG_2PI: f64 = 1.837_877_066_409_345_5;

/// How the log-std is kept inside its bounds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Clip {
    /// The tanh soft clip of spec 4.5: differentiable everywhere, the gradient shrinking near the bounds.
    #[default]
    Soft,
    /// A hard clamp (the ablation of spec 6.3): the log-std is the raw parameter clamped into the bounds, and its
    /// gradient is zero outside them.
    Hard,
}

impl Clip {
    fn is_soft(&self) -> bool {
        *self == Clip::Soft
    }
}

/// Bounds of the clipped log-std.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogStdBounds {
    pub min: f64,
    pub max: f64,
    /// `soft` (default; left out of a written configuration) or `hard`.
    #[serde(default, skip_serializing_if = "Clip::is_soft")]
    pub clip: Clip,
}

impl LogStdBounds {
    pub fn validate(&self) -> Result<(), AgentError> {
        if !(self.min.is_finite() && self.max.is_finite() && self.min < self.max) {
            return Err(AgentError::Config(format!(
                "log-std bounds need min < max, both finite; got [{}, {}]",
                self.min, self.max
            )));
        }
        Ok(())
    }

    /// `log sigma_min + (log sigma_max - log sigma_min) (tanh(x) + 1) / 2` on a scalar.
    pub fn soft_clip(&self, x: f64) -> f64 {
        self.min + 0.5 * (self.max - self.min) * (x.tanh() + 1.0)
    }

    /// The clip in use on a scalar: [`LogStdBounds::soft_clip`], or the clamp.
    pub fn apply(&self, x: f64) -> f64 {
        match self.clip {
            Clip::Soft => self.soft_clip(x),
            Clip::Hard => x.clamp(self.min, self.max),
        }
    }

    /// The raw parameter whose clip is `target`: inside the bounds (strictly, for the soft clip).
    pub fn inverse(&self, target: f64) -> Result<f64, AgentError> {
        if self.clip == Clip::Hard {
            if !(target >= self.min && target <= self.max) {
                return Err(AgentError::Config(format!(
                    "initial log-std {target} must lie inside the clamp bounds [{}, {}]",
                    self.min, self.max
                )));
            }
            return Ok(target);
        }
        if !(target > self.min && target < self.max) {
            return Err(AgentError::Config(format!(
                "initial log-std {target} must lie strictly inside the soft-clip bounds [{}, {}]",
                self.min, self.max
            )));
        }
        Ok((2.0 * (target - self.min) / (self.max - self.min) - 1.0).atanh())
    }

    /// The soft clip on a tensor; differentiable everywhere.
    pub fn soft_clip_tensor<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        (x.tanh() + 1.0) * (0.5 * (self.max - self.min)) + self.min
    }

    /// The clip in use on a tensor: the soft clip, or a clamp whose gradient is zero outside the bounds.
    pub fn apply_tensor<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        match self.clip {
            Clip::Soft => self.soft_clip_tensor(x),
            Clip::Hard => {
                // The mask, not burn's clamp: its gradient at and beyond the bounds is not documented.
                let inside = x
                    .clone()
                    .greater_equal_elem(self.min)
                    .bool_and(x.clone().lower_equal_elem(self.max))
                    .float();
                let clamped = x.clone().clamp(self.min, self.max).detach();
                // Value: the clamp exactly (x - x.detach() is 0); gradient: 1 inside, 0 outside.
                clamped + (x.clone() - x.detach()) * inside
            }
        }
    }
}

/// `[B]`: log-density of `actions [B, A]` under N(mean, exp(log_std)^2), summed over components.
/// `log_std` is `[A]` (state-independent). The tests' oracle (`crate::loss::tests::tensor_loss`).
#[cfg(test)]
pub fn gaussian_log_prob(mean: Tensor<2>, log_std: Tensor<1>, actions: Tensor<2>) -> Tensor<1> {
    let [b, a] = mean.dims();
    let ls = log_std.reshape([1, a]);
    let z = (actions - mean) * ls.clone().neg().exp();
    let per = z.powi_scalar(2) * (-0.5) - ls - 0.5 * LOG_2PI;
    per.sum_dim(1).reshape([b])
}

/// Entropy of the diagonal Gaussian, summed over components (the same for every state). The tests' oracle.
#[cfg(test)]
pub fn gaussian_entropy(log_std: Tensor<1>) -> Tensor<1> {
    (log_std + 0.5 * (1.0 + LOG_2PI)).sum()
}

/// The same on the host: `sum_j log_std_j + A (1 + log 2 pi) / 2`.
pub fn gaussian_entropy_host(log_std: &[f64]) -> f64 {
    log_std.iter().sum::<f64>() + 0.5 * (1.0 + LOG_2PI) * log_std.len() as f64
}

/// Squashed actions in [-1, 1] (rows of `low.len()` components, any number of rows) mapped affinely onto the
/// environment's bounds and clamped to them, as SB3 and the TD-MPC2 authors' wrappers rescale: SAC's and TD-MPC2's
/// actions on their way to the environment.
pub fn to_bounds(a: &[f32], low: &[f64], high: &[f64]) -> Vec<f64> {
    a.iter()
        .enumerate()
        .map(|(i, &v)| {
            let j = i % low.len();
            let (lo, hi) = (low[j], high[j]);
            (lo + (v as f64 + 1.0) * 0.5 * (hi - lo)).clamp(lo, hi)
        })
        .collect()
}

/// The inverse of [`to_bounds`]: environment actions (rows of `low.len()` components) mapped back into [-1, 1]
/// and clamped there; where the bounds are [-1, 1] the values are kept as they are (only clamped).
pub fn from_bounds(x: &[f32], low: &[f64], high: &[f64]) -> Vec<f32> {
    if low.iter().zip(high).all(|(&l, &h)| l == -1.0 && h == 1.0) {
        return x.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
    }
    x.iter()
        .enumerate()
        .map(|(i, &v)| {
            let j = i % low.len();
            let (lo, hi) = (low[j], high[j]);
            ((2.0 * (v as f64 - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0)) as f32
        })
        .collect()
}

/// Share of action components with `|a| >= 0.99` (spec 5.2's divergence signal: a policy pinned at the bounds).
pub fn saturation_fraction(actions: &[f64]) -> f64 {
    if actions.is_empty() {
        return 0.0;
    }
    actions.iter().filter(|a| a.abs() >= 0.99).count() as f64 / actions.len() as f64
}

/// The smoothness penalty `mean_t ||a_{t+1} - a_t||^2` over the pairs given: `means_now[i]` and `means_next[i]`
/// are the policy means at consecutive steps of one episode (`[P, A]`). Zero when there are no pairs.
pub fn smoothness_penalty(means_now: Tensor<2>, means_next: Tensor<2>) -> Tensor<1> {
    let [p, _] = means_now.dims();
    (means_next - means_now)
        .powi_scalar(2)
        .sum_dim(1)
        .reshape([p])
        .mean()
}

/// The pairs `(i, j)` of rollout indices (time-major, `[T, N]`) whose steps are consecutive in the same episode
/// (`j = i + N`, and step `i` did not end its episode). Pairs never join two episodes, nor cross the rollout's end.
pub fn consecutive_pairs(done: &[bool], n_envs: usize) -> Vec<(usize, usize)> {
    (0..done.len().saturating_sub(n_envs))
        .filter(|&i| !done[i])
        .map(|i| (i, i + n_envs))
        .collect()
}

/// A float tensor from host values.
pub fn tensor2(
    values: Vec<f32>,
    rows: usize,
    cols: usize,
    device: &burn::tensor::Device,
) -> Tensor<2> {
    Tensor::from_data(TensorData::new(values, [rows, cols]), device)
}

pub fn tensor1(values: Vec<f32>, device: &burn::tensor::Device) -> Tensor<1> {
    let n = values.len();
    Tensor::from_data(TensorData::new(values, [n]), device)
}

/// The values of a tensor on the host.
pub fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().expect("f32 tensor")
}

#[cfg(test)]
mod tests {

    #[test]
    fn the_hard_clamp_passes_no_gradient_outside_its_bounds() {
        let device = burn::tensor::Device::flex().autodiff();
        let raw = [-1.2f32, -0.4, 0.3];
        for clip in [Clip::Hard, Clip::Soft] {
            let b = LogStdBounds {
                min: -1.0,
                max: 0.0,
                clip,
            };
            let x =
                Tensor::<1>::from_data(TensorData::new(raw.to_vec(), [3]), &device).require_grad();
            let y = b.apply_tensor(x.clone());
            let value = host(y.clone());
            let grads = y.sum().backward();
            let g = host(x.grad(&grads).expect("grad"));
            for i in 0..3 {
                let want = b.apply(raw[i] as f64);
                assert!(
                    (value[i] as f64 - want).abs() < 1e-6,
                    "{clip:?} value {i}: {} vs {want}",
                    value[i]
                );
            }
            match clip {
                Clip::Hard => {
                    assert_eq!(value, vec![-1.0, -0.4, 0.0]);
                    assert_eq!(g, vec![0.0, 1.0, 0.0]);
                }
                Clip::Soft => assert!(g.iter().all(|&v| v > 0.0), "{g:?}"),
            }
        }
        // The initial log-std of a hard clamp is the raw parameter itself, inside the bounds.
        let hard = LogStdBounds {
            min: -1.0,
            max: 0.0,
            clip: Clip::Hard,
        };
        assert_eq!(hard.inverse(-0.5).unwrap(), -0.5);
        assert!(hard.inverse(0.5).is_err());
        // Written configurations keep the soft clip implicit and name the hard one.
        let soft = LogStdBounds {
            min: -5.0,
            max: 2.0,
            clip: Clip::Soft,
        };
        assert_eq!(toml::to_string(&soft).unwrap(), "min = -5.0\nmax = 2.0\n");
        assert!(toml::to_string(&hard).unwrap().contains("clip = \"hard\""));
        let parsed: LogStdBounds = toml::from_str("min = -5.0\nmax = 2.0\n").unwrap();
        assert_eq!(parsed, soft);
    }

    use super::*;
    use burn::tensor::Device;

    #[test]
    fn soft_clip_maps_every_real_into_the_bounds_with_gradient_at_the_bounds() {
        let b = LogStdBounds {
            min: -5.0,
            max: 2.0,
            clip: Clip::Soft,
        };
        for x in [-1e9, -40.0, -3.0, -0.1, 0.0, 0.7, 5.0, 40.0, 1e9] {
            let y = b.soft_clip(x);
            assert!((-5.0..=2.0).contains(&y), "{x} -> {y}");
        }
        assert!((b.soft_clip(b.inverse(-0.5).unwrap()) + 0.5).abs() < 1e-12);
        assert!(b.inverse(2.0).is_err() && b.inverse(-7.0).is_err());
        // Gradient near and at the bounds (|x| = 3 puts the output within 0.9% of the bound): non-zero, unlike a
        // hard clamp, whose gradient there is exactly zero.
        let device = Device::flex().autodiff();
        let x = Tensor::<1>::from_data(TensorData::new(vec![-3.0f32, 3.0, 8.0], [3]), &device)
            .require_grad();
        let y = b.soft_clip_tensor(x.clone()).sum();
        let g = host(x.grad(&y.backward()).expect("gradient"));
        assert!(g.iter().all(|&v| v > 0.0), "{g:?}");
    }

    #[test]
    fn log_prob_and_entropy_match_the_closed_form() {
        let device = Device::flex();
        let mean = tensor2(vec![0.0, 1.0], 1, 2, &device);
        let log_std = tensor1(vec![0.0, (2.0f32).ln()], &device);
        let a = tensor2(vec![1.0, 0.0], 1, 2, &device);
        let lp = host(gaussian_log_prob(mean, log_std.clone(), a))[0] as f64;
        let expect = -0.5 - 0.5 * LOG_2PI + (-0.5 * 0.25 - 2f64.ln() - 0.5 * LOG_2PI);
        assert!((lp - expect).abs() < 1e-5, "{lp} vs {expect}");
        let h = host(gaussian_entropy(log_std))[0] as f64;
        let he = gaussian_entropy_host(&[0.0, 2f64.ln()]);
        assert!((h - he).abs() < 1e-5 && (he - (1.0 + LOG_2PI + 2f64.ln())).abs() < 1e-12);
    }

    #[test]
    fn smoothness_is_zero_for_constant_actions_and_never_couples_episodes() {
        let device = Device::flex();
        let c = tensor2(vec![0.3, -0.2, 0.3, -0.2], 2, 2, &device);
        assert_eq!(host(smoothness_penalty(c.clone(), c))[0], 0.0);
        let now = tensor2(vec![0.0, 0.0], 1, 2, &device);
        let next = tensor2(vec![1.0, 2.0], 1, 2, &device);
        assert!((host(smoothness_penalty(now, next))[0] - 5.0).abs() < 1e-6);
        // 2 envs x 3 steps, env 0's episode ends at t=0: no pair (0, 2); env 1 runs on: (1,3), (3,5).
        let done = [true, false, false, false, false, false];
        assert_eq!(consecutive_pairs(&done, 2), vec![(1, 3), (2, 4), (3, 5)]);
        let done = [false, false, false, true, false, false];
        assert_eq!(consecutive_pairs(&done, 2), vec![(0, 2), (1, 3), (2, 4)]);
    }

    #[test]
    fn saturation_fraction_on_known_arrays() {
        assert_eq!(saturation_fraction(&[]), 0.0);
        assert_eq!(saturation_fraction(&[0.0, 0.5, -0.98, 0.989]), 0.0);
        assert_eq!(saturation_fraction(&[1.0, -1.0, 0.99, -0.99]), 1.0);
        assert_eq!(saturation_fraction(&[1.0, 0.2, -0.995, 0.0]), 0.5);
    }
}

/// A standard normal draw (Box-Muller on the given stream).
pub fn randn(rng: &mut bsp_core::RandomState) -> f64 {
    let u1 = 1.0 - rng.random_sample();
    let u2 = rng.random_sample();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}
