//! Running observation standardisation with Welford's online algorithm (spec 4.1): `(s - mu) / sigma`. The
//! statistics live here, below every crate that uses them (the env wrapper, the DPT's batches, the agents).
use crate::error::CoreError;
use std::path::Path;

/// Numerically stable running mean and variance per dimension (Welford 1962; merge by Chan et al. 1979).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Welford {
    pub count: u64,
    pub mean: Vec<f64>,
    /// Sum of squared deviations from the mean.
    pub m2: Vec<f64>,
}

impl Welford {
    pub fn new(dim: usize) -> Self {
        Self {
            count: 0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
        }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Adds one sample: `delta = x - mean; mean += delta / n; m2 += delta * (x - mean)`.
    pub fn update(&mut self, x: &[f64]) {
        assert_eq!(
            x.len(),
            self.dim(),
            "Welford::update: sample of the wrong dimension"
        );
        self.count += 1;
        let n = self.count as f64;
        for ((m, s), &v) in self.mean.iter_mut().zip(&mut self.m2).zip(x) {
            let delta = v - *m;
            *m += delta / n;
            *s += delta * (v - *m);
        }
    }

    /// Combines the statistics of two disjoint sample sets (e.g. two environments' streams), as if all samples
    /// had gone through one accumulator.
    pub fn merge(&mut self, other: &Welford) {
        assert_eq!(other.dim(), self.dim(), "Welford::merge: dimensions differ");
        if other.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = other.clone();
            return;
        }
        let (na, nb) = (self.count as f64, other.count as f64);
        let n = na + nb;
        for i in 0..self.dim() {
            let delta = other.mean[i] - self.mean[i];
            self.mean[i] += delta * nb / n;
            self.m2[i] += other.m2[i] + delta * delta * na * nb / n;
        }
        self.count += other.count;
    }

    /// Population variance per dimension (0 before any sample).
    pub fn variance(&self) -> Vec<f64> {
        let n = self.count.max(1) as f64;
        self.m2.iter().map(|s| s / n).collect()
    }
}

/// Welford statistics plus how they are applied: `clip((x - mu) / sqrt(var + epsilon), -clip, clip)`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsNormalizer {
    pub stats: Welford,
    /// Bound on the normalised value (None: no clipping).
    pub clip: Option<f64>,
    /// Added to the variance so constant dimensions do not divide by zero.
    pub epsilon: f64,
}

impl ObsNormalizer {
    pub fn new(dim: usize, clip: Option<f64>, epsilon: f64) -> Result<Self, CoreError> {
        if let Some(c) = clip
            && (c.is_nan() || c <= 0.0)
        {
            return Err(CoreError::Config(format!(
                "normaliser clip must be positive, got {c}"
            )));
        }
        if epsilon.is_nan() || epsilon < 0.0 {
            return Err(CoreError::Config(format!(
                "normaliser epsilon must be >= 0, got {epsilon}"
            )));
        }
        Ok(Self {
            stats: Welford::new(dim),
            clip,
            epsilon,
        })
    }

    pub fn update(&mut self, x: &[f64]) {
        self.stats.update(x);
    }

    /// Normalises `x` in place with the current statistics.
    pub fn normalize(&self, x: &mut [f64]) {
        let n = self.stats.count.max(1) as f64;
        for ((v, m), s) in x.iter_mut().zip(&self.stats.mean).zip(&self.stats.m2) {
            let z = (*v - m) / (s / n + self.epsilon).sqrt();
            *v = match self.clip {
                Some(c) => z.clamp(-c, c),
                None => z,
            };
        }
    }

    /// The inverse of [`ObsNormalizer::normalize`] on values inside the clip: `z sqrt(var + epsilon) + mu`, in
    /// place (a body model's predictions back to raw observations).
    pub fn denormalize(&self, z: &mut [f64]) {
        let n = self.stats.count.max(1) as f64;
        for ((v, m), s) in z.iter_mut().zip(&self.stats.mean).zip(&self.stats.m2) {
            *v = *v * (s / n + self.epsilon).sqrt() + m;
        }
    }

    /// Writes the state as JSON, atomically (a temporary file renamed over the target).
    pub fn save(&self, path: &Path) -> Result<(), CoreError> {
        let text = serde_json::to_string_pretty(self).expect("normaliser state serialises");
        crate::fs::write_atomic(path, text.as_bytes()).map_err(|e| CoreError::File {
            path: path.to_path_buf(),
            reason: format!("cannot write: {e}"),
        })
    }

    /// Reads a state written by [`ObsNormalizer::save`], checking its dimension against `dim`.
    pub fn load(path: &Path, dim: usize) -> Result<Self, CoreError> {
        let err = |reason: String| CoreError::File {
            path: path.to_path_buf(),
            reason,
        };
        let text = std::fs::read_to_string(path).map_err(|e| {
            err(format!(
                "cannot read the normaliser state ({e}); was the run directory moved?"
            ))
        })?;
        let n: ObsNormalizer = serde_json::from_str(&text).map_err(|e| {
            err(format!(
                "corrupt normaliser state ({e}); rerun the stage that wrote it"
            ))
        })?;
        if n.stats.dim() != dim || n.stats.m2.len() != dim {
            return Err(err(format!(
                "normaliser state has dimension {}, but the environment's is {dim}",
                n.stats.dim()
            )));
        }
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::RandomState;

    #[test]
    fn denormalize_inverts_normalize_inside_the_clip() {
        let mut n = ObsNormalizer::new(3, Some(5.0), 1e-8).unwrap();
        for x in [[1.0, -2.0, 10.0], [3.0, 0.0, 12.0], [2.5, 4.0, 8.0]] {
            n.update(&x);
        }
        let raw = [2.0, 1.0, 9.0];
        let mut z = raw;
        n.normalize(&mut z);
        assert!(z.iter().all(|v| v.abs() < 5.0), "{z:?}");
        n.denormalize(&mut z);
        for (a, b) in z.iter().zip(raw) {
            assert!((a - b).abs() < 1e-12, "{z:?}");
        }
    }

    fn two_pass(xs: &[Vec<f64>]) -> (Vec<f64>, Vec<f64>) {
        let n = xs.len() as f64;
        let d = xs[0].len();
        let mean: Vec<f64> = (0..d)
            .map(|j| xs.iter().map(|x| x[j]).sum::<f64>() / n)
            .collect();
        let var = (0..d)
            .map(|j| xs.iter().map(|x| (x[j] - mean[j]).powi(2)).sum::<f64>() / n)
            .collect();
        (mean, var)
    }

    fn sample(r: &mut RandomState, n: usize) -> Vec<Vec<f64>> {
        // Large offset and mixed scales: where a naive sum-of-squares variance loses its digits.
        (0..n)
            .map(|_| {
                vec![
                    1e8 + r.random_sample(),
                    1e-3 * r.random_sample(),
                    5.0 * r.random_sample() - 2.0,
                ]
            })
            .collect()
    }

    fn assert_close(a: &[f64], b: &[f64], rel: f64) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= rel * y.abs().max(1e-12), "{x} vs {y}");
        }
    }

    #[test]
    fn welford_matches_two_pass_mean_and_variance() {
        let xs = sample(&mut RandomState::new(3), 5000);
        let mut w = Welford::new(3);
        xs.iter().for_each(|x| w.update(x));
        let (mean, var) = two_pass(&xs);
        assert_close(&w.mean, &mean, 1e-12);
        assert_close(&w.variance(), &var, 1e-6);
    }

    #[test]
    fn merged_welford_matches_two_pass_over_the_union() {
        let a = sample(&mut RandomState::new(4), 1234);
        let b = sample(&mut RandomState::new(5), 777);
        let (mut wa, mut wb) = (Welford::new(3), Welford::new(3));
        a.iter().for_each(|x| wa.update(x));
        b.iter().for_each(|x| wb.update(x));
        wa.merge(&wb);
        let all: Vec<Vec<f64>> = a.into_iter().chain(b).collect();
        let (mean, var) = two_pass(&all);
        assert_eq!(wa.count, 2011);
        assert_close(&wa.mean, &mean, 1e-12);
        assert_close(&wa.variance(), &var, 1e-6);
        let mut empty = Welford::new(3);
        empty.merge(&wa);
        assert_eq!(empty, wa);
    }

    #[test]
    fn normalizer_standardises_clips_and_round_trips() {
        let mut n = ObsNormalizer::new(2, Some(3.0), 1e-8).unwrap();
        for i in 0..100 {
            n.update(&[i as f64, 7.0]);
        }
        let mut x = [49.5, 7.0];
        n.normalize(&mut x);
        assert!(x[0].abs() < 1e-12 && x[1] == 0.0);
        let mut far = [1e6, 7.0];
        n.normalize(&mut far);
        assert_eq!(far[0], 3.0);
        let dir = std::env::temp_dir().join(format!("bsp-norm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("normalizer.json");
        n.save(&path).unwrap();
        assert_eq!(ObsNormalizer::load(&path, 2).unwrap(), n);
        let wrong = ObsNormalizer::load(&path, 3).unwrap_err().to_string();
        assert!(wrong.contains("dimension 2"), "{wrong}");
        std::fs::write(&path, "{\"stats\": ").unwrap();
        let corrupt = ObsNormalizer::load(&path, 2).unwrap_err().to_string();
        assert!(corrupt.contains("corrupt normaliser state"), "{corrupt}");
        assert!(ObsNormalizer::new(2, Some(0.0), 1e-8).is_err());
    }
}
