//! TD-MPC2's numerics (`common/math.py`, `common/scale.py` of the authors' code): symlog/symexp, discrete
//! regression by a two-hot encoding over `num_bins` evenly spaced bins of symlog space in [vmin, vmax], its soft
//! cross-entropy, the running 5-95 percentile scale of the policy's Q values, and MPPI's helpers.
use bsp_core::RandomState;

pub fn symlog(x: f32) -> f32 {
    x.signum() * x.abs().ln_1p()
}

pub fn symexp(x: f32) -> f32 {
    x.signum() * x.abs().exp_m1()
}

/// The bins of discrete regression: `num_bins` values evenly spaced on [vmin, vmax] (symlog space).
#[derive(Clone, Debug, PartialEq)]
pub struct Support {
    pub vmin: f32,
    pub vmax: f32,
    pub bins: Vec<f32>,
}

impl Support {
    pub fn new(num_bins: usize, vmin: f32, vmax: f32) -> Self {
        assert!(
            num_bins >= 2 && vmax > vmin,
            "support: at least two bins on a range"
        );
        let size = (vmax - vmin) / (num_bins - 1) as f32;
        Self {
            vmin,
            vmax,
            bins: (0..num_bins).map(|i| vmin + i as f32 * size).collect(),
        }
    }

    pub fn len(&self) -> usize {
        self.bins.len()
    }

    pub fn is_empty(&self) -> bool {
        self.bins.is_empty()
    }

    fn size(&self) -> f32 {
        (self.vmax - self.vmin) / (self.len() - 1) as f32
    }

    /// The two-hot target of `x` into `out` (`len()` values): `symlog(x)` clamped to the range splits its mass
    /// between the two neighbouring bins by distance (the authors' `two_hot`, whose upper index wraps at the top
    /// bin with weight 0).
    pub fn two_hot(&self, x: f32, out: &mut [f32]) {
        let n = self.len();
        out.fill(0.0);
        let s = symlog(x).clamp(self.vmin, self.vmax);
        let pos = (s - self.vmin) / self.size();
        let idx = pos.floor();
        let off = pos - idx;
        let i = (idx as usize).min(n - 1);
        out[i] += 1.0 - off;
        out[(i + 1) % n] += off;
    }

    /// The scalar of logits `l`: `symexp(sum softmax(l) bins)`, with the softmax (for the backward).
    pub fn decode(&self, l: &[f32], p: &mut [f32]) -> f32 {
        softmax(l, p);
        symexp(p.iter().zip(&self.bins).map(|(a, b)| a * b).sum())
    }

    /// `dL/dl` of [`Support::decode`] for `dL/d value = g`: `g exp(|m|) p (bins - m)` with `m` the expected bin.
    pub fn decode_grad(&self, p: &[f32], g: f32, dl: &mut [f32]) {
        let m: f32 = p.iter().zip(&self.bins).map(|(a, b)| a * b).sum();
        let k = g * m.abs().exp();
        for ((d, &pi), &b) in dl.iter_mut().zip(p).zip(&self.bins) {
            *d = k * pi * (b - m);
        }
    }

    /// Soft cross-entropy of logits `l` against the two-hot target of `x`, and `dL/dl = softmax(l) - target`.
    pub fn soft_ce(&self, l: &[f32], x: f32, dl: &mut [f32]) -> f32 {
        let mut t = vec![0.0f32; self.len()];
        self.two_hot(x, &mut t);
        softmax(l, dl);
        let m = l.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        let lse = m + l.iter().map(|&v| (v - m).exp()).sum::<f32>().ln();
        let mut loss = 0.0;
        for ((d, &ti), &li) in dl.iter_mut().zip(&t).zip(l) {
            loss -= ti * (li - lse);
            *d -= ti;
        }
        loss
    }
}

/// Softmax of `l` into `p`.
pub fn softmax(l: &[f32], p: &mut [f32]) {
    let m = l.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    let mut s = 0.0;
    for (pi, &li) in p.iter_mut().zip(l) {
        *pi = (li - m).exp();
        s += *pi;
    }
    p.iter_mut().for_each(|v| *v /= s);
}

/// The running scale of the policy loss's Q values: the 5th-to-95th percentile range of each batch (at least 1),
/// averaged with weight `tau`; Q values are divided by it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunningScale {
    pub value: f32,
}

impl Default for RunningScale {
    fn default() -> Self {
        Self { value: 1.0 }
    }
}

impl RunningScale {
    /// Linear-interpolated percentile `q` (0-100) of sorted values, as the authors' `_percentile`.
    pub fn percentile(sorted: &[f32], q: f32) -> f32 {
        let n = sorted.len();
        let pos = q * (n - 1) as f32 / 100.0;
        let lo = pos.floor();
        let hi = (lo as usize + 1).min(n - 1);
        let w = pos - lo;
        sorted[lo as usize] * (1.0 - w) + sorted[hi] * w
    }

    pub fn update(&mut self, x: &[f32], tau: f32) {
        let mut s = x.to_vec();
        s.sort_by(f32::total_cmp);
        let v = (Self::percentile(&s, 95.0) - Self::percentile(&s, 5.0)).max(1.0);
        self.value += tau * (v - self.value);
    }
}

/// Two distinct members of an ensemble of `n` (the authors' `randperm(n)[:2]`).
pub fn two_of(n: usize, rng: &mut RandomState) -> [usize; 2] {
    if n == 2 {
        return [0, 1];
    }
    let a = rng.below(n);
    let mut b = rng.below(n - 1);
    if b >= a {
        b += 1;
    }
    [a, b]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn symlog_and_symexp_are_inverses() {
        for &x in &[-1e4f32, -37.5, -1.0, -1e-3, 0.0, 2e-3, 0.7, 12.0, 980.0] {
            let back = symexp(symlog(x));
            assert!((back - x).abs() <= 1e-5 * (1.0 + x.abs()), "{x} -> {back}");
        }
    }

    #[test]
    fn two_hot_round_trips_on_the_support() {
        let s = Support::new(101, -10.0, 10.0);
        let mut t = vec![0.0; 101];
        for &x in &[-500.0f32, -3.3, -0.01, 0.0, 0.25, 1.0, 7.9, 123.4, 9000.0] {
            s.two_hot(x, &mut t);
            assert!((t.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            assert!(t.iter().filter(|&&v| v > 0.0).count() <= 2);
            // The expectation of the target in symlog space is symlog(x): decoding a distribution equal to the
            // target gives x back.
            let m: f32 = t.iter().zip(&s.bins).map(|(a, b)| a * b).sum();
            assert!(
                (symexp(m) - x).abs() <= 1e-4 * (1.0 + x.abs()),
                "{x} -> {}",
                symexp(m)
            );
        }
        // Beyond the range: clamped to its end.
        s.two_hot(1e9, &mut t);
        assert_eq!(t[100], 1.0);
    }

    #[test]
    fn soft_ce_gradient_and_decode_gradient_match_finite_differences() {
        let s = Support::new(11, -2.0, 2.0);
        let l: Vec<f32> = (0..11).map(|i| ((i * 5) % 7) as f32 * 0.4 - 1.0).collect();
        let mut d = vec![0.0; 11];
        s.soft_ce(&l, 1.7, &mut d);
        let mut p = vec![0.0; 11];
        let mut dd = vec![0.0; 11];
        s.decode(&l, &mut p);
        s.decode_grad(&p, 1.0, &mut dd);
        let mut scratch = vec![0.0; 11];
        for i in 0..11 {
            let (mut a, mut b) = (l.clone(), l.clone());
            a[i] += 1e-2;
            b[i] -= 1e-2;
            let num = (s.soft_ce(&a, 1.7, &mut scratch) - s.soft_ce(&b, 1.7, &mut scratch)) / 2e-2;
            assert!((d[i] - num).abs() < 1e-3, "ce {i}: {} vs {num}", d[i]);
            let num = (s.decode(&a, &mut scratch) - s.decode(&b, &mut scratch)) / 2e-2;
            assert!((dd[i] - num).abs() < 2e-3, "decode {i}: {} vs {num}", dd[i]);
        }
    }

    #[test]
    fn running_scale_tracks_the_percentile_range_and_never_drops_below_one() {
        let x: Vec<f32> = (0..101).map(|i| i as f32).collect();
        assert_eq!(RunningScale::percentile(&x, 5.0), 5.0);
        assert_eq!(RunningScale::percentile(&x, 95.0), 95.0);
        let mut s = RunningScale::default();
        s.update(&x, 1.0);
        assert_eq!(s.value, 90.0);
        s.update(&[0.1, 0.2, 0.3], 0.5);
        assert_eq!(s.value, 45.5);
    }

    #[test]
    fn two_of_draws_distinct_members() {
        let mut r = RandomState::new(0);
        for _ in 0..200 {
            let [a, b] = two_of(5, &mut r);
            assert!(a != b && a < 5 && b < 5);
        }
        assert_eq!(two_of(2, &mut r), [0, 1]);
    }
}
