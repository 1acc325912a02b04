//! TD-MPC2's element functions (Hansen et al. 2024): Mish, `x tanh(softplus(x))`, after each LayerNorm of its
//! MLPs, and SimNorm, a softmax over consecutive groups of the latent. Forward and backward on the branch-free
//! `exp` of [`super::kernels`], so the loops vectorise.
use super::kernels::{exp, simd_fn};

/// Inputs above this give Mish's identity tail (`tanh(softplus(20)) = 1` in f32); clamping there keeps `e^x`
/// finite in the rational form below.
const MISH_CLAMP: f32 = 20.0;

simd_fn! {
    /// `out = x tanh(softplus(x))`, computed as `x n / (n + 2)` with `n = e^x (e^x + 2)` (one exponential).
    pub fn mish_forward(out: &mut [f32], inp: &[f32]) {
        assert_eq!(out.len(), inp.len(), "mish_forward: lengths");
        for (o, &x) in out.iter_mut().zip(inp) {
            let e = exp(x.min(MISH_CLAMP));
            let n = e * (e + 2.0);
            *o = x * (n / (n + 2.0));
        }
    }
}

simd_fn! {
    /// `dinp = dout * mish'(x)`, `mish'(x) = t + x (1 - t^2) sigmoid(x)` with `t = tanh(softplus(x))`.
    pub fn mish_backward(dinp: &mut [f32], dout: &[f32], inp: &[f32]) {
        assert!(dinp.len() == inp.len() && dout.len() == inp.len(), "mish_backward: lengths");
        for ((d, &g), &x) in dinp.iter_mut().zip(dout).zip(inp) {
            let e = exp(x.min(MISH_CLAMP));
            let n = e * (e + 2.0);
            let t = n / (n + 2.0);
            let sig = e / (1.0 + e);
            *d = g * (t + x * (1.0 - t * t) * sig);
        }
    }
}

simd_fn! {
    /// Softmax over each run of `group` consecutive values (`inp.len()` a multiple of `group`).
    pub fn simnorm_forward(out: &mut [f32], inp: &[f32], group: usize) {
        assert!(out.len() == inp.len() && group > 0 && inp.len().is_multiple_of(group), "simnorm_forward: lengths");
        if group == 8 {
            // The authors' group size, on fixed-size arrays so each group is one vector.
            for (o, x) in out.chunks_exact_mut(8).zip(inp.chunks_exact(8)) {
                let x: &[f32; 8] = x.try_into().expect("8");
                let o: &mut [f32; 8] = o.try_into().expect("8");
                let m = x.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
                let mut e = [0.0f32; 8];
                for (ei, &xi) in e.iter_mut().zip(x) {
                    *ei = exp(xi - m);
                }
                let s = ((e[0] + e[4]) + (e[2] + e[6])) + ((e[1] + e[5]) + (e[3] + e[7]));
                let inv = 1.0 / s;
                for (oi, &ei) in o.iter_mut().zip(&e) {
                    *oi = ei * inv;
                }
            }
            return;
        }
        for (o, x) in out.chunks_exact_mut(group).zip(inp.chunks_exact(group)) {
            let m = x.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
            let mut s = 0.0f32;
            for (oi, &xi) in o.iter_mut().zip(x) {
                *oi = exp(xi - m);
                s += *oi;
            }
            let inv = 1.0 / s;
            o.iter_mut().for_each(|v| *v *= inv);
        }
    }
}

simd_fn! {
    /// `dinp = s (dout - sum(dout s))` per group, from the forward's output `out` (= s).
    pub fn simnorm_backward(dinp: &mut [f32], dout: &[f32], out: &[f32], group: usize) {
        assert!(dinp.len() == out.len() && dout.len() == out.len() && out.len().is_multiple_of(group), "simnorm_backward: lengths");
        for ((d, g), s) in dinp.chunks_exact_mut(group).zip(dout.chunks_exact(group)).zip(out.chunks_exact(group)) {
            let dot: f32 = g.iter().zip(s).map(|(a, b)| a * b).sum();
            for ((di, &gi), &si) in d.iter_mut().zip(g).zip(s) {
                *di = si * (gi - dot);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mish_exact(x: f64) -> f64 {
        x * (x.exp().ln_1p()).tanh()
    }

    #[test]
    fn mish_and_its_gradient_match_the_definition() {
        let xs: Vec<f32> = (-300..=300).map(|i| i as f32 * 0.1).collect();
        let mut y = vec![0.0; xs.len()];
        mish_forward(&mut y, &xs);
        let mut d = vec![0.0; xs.len()];
        mish_backward(&mut d, &vec![1.0; xs.len()], &xs);
        for (i, &x) in xs.iter().enumerate() {
            let x = x as f64;
            assert!(
                (y[i] as f64 - mish_exact(x)).abs() < 1e-5 * (1.0 + x.abs()),
                "mish({x})"
            );
            let h = 1e-4;
            let num = (mish_exact(x + h) - mish_exact(x - h)) / (2.0 * h);
            assert!(
                (d[i] as f64 - num).abs() < 1e-4,
                "mish'({x}): {} vs {num}",
                d[i]
            );
        }
    }

    #[test]
    fn simnorm_sums_to_one_per_group_and_its_backward_is_the_softmax_jacobian() {
        let x: Vec<f32> = (0..16).map(|i| ((i * 7) % 11) as f32 * 0.3 - 1.0).collect();
        let mut s = vec![0.0; 16];
        simnorm_forward(&mut s, &x, 8);
        for g in s.chunks(8) {
            assert!((g.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
        let dy: Vec<f32> = (0..16).map(|i| (i as f32 * 0.37).sin()).collect();
        let mut dx = vec![0.0; 16];
        simnorm_backward(&mut dx, &dy, &s, 8);
        let loss = |x: &[f32]| -> f64 {
            let mut o = vec![0.0; 16];
            simnorm_forward(&mut o, x, 8);
            o.iter()
                .zip(&dy)
                .map(|(a, b)| (*a as f64) * (*b as f64))
                .sum()
        };
        for i in 0..16 {
            let (mut p, mut m) = (x.clone(), x.clone());
            p[i] += 1e-3;
            m[i] -= 1e-3;
            let num = (loss(&p) - loss(&m)) / 2e-3;
            assert!(
                (dx[i] as f64 - num).abs() < 1e-3,
                "d{i}: {} vs {num}",
                dx[i]
            );
        }
    }
}
