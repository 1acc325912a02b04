//! Softmax over contiguous groups of `n` values (each row of attention scores; each SimNorm group, spec 4.4),
//! forward and backward. The maximum is subtracted before [`exp`](super::kernels::exp), so its argument is <= 0.
use super::kernels::{exp, max8, simd_fn, sum8};

simd_fn! {
    /// `out[g] = softmax(inp[g])` for every group `g` of `n` consecutive values (`inp.len()` a multiple of `n`).
    pub fn softmax_forward(out: &mut [f32], inp: &[f32], n: usize) {
        assert!(n > 0 && inp.len().is_multiple_of(n) && out.len() == inp.len());
        for (o, x) in out.chunks_exact_mut(n).zip(inp.chunks_exact(n)) {
            let max = max8(x);
            for (oi, &xi) in o.iter_mut().zip(x) {
                *oi = exp(xi - max);
            }
            let inv = 1.0 / sum8(o);
            o.iter_mut().for_each(|v| *v *= inv);
        }
    }
}

simd_fn! {
    /// Adds `dL/d inp` to `dinp` given `dout = dL/d out` and the forward's `out`: `out * (dout - sum(dout * out))`
    /// per group.
    pub fn softmax_backward(dinp: &mut [f32], dout: &[f32], out: &[f32], n: usize) {
        assert!(
            n > 0 && out.len().is_multiple_of(n) && dout.len() == out.len() && dinp.len() == out.len()
        );
        for ((d, dy), y) in dinp
            .chunks_exact_mut(n)
            .zip(dout.chunks_exact(n))
            .zip(out.chunks_exact(n))
        {
            let mut acc = [0.0f32; 8];
            for (i, (a, b)) in dy.iter().zip(y).enumerate() {
                acc[i % 8] += a * b;
            }
            let dot = sum8(&acc);
            for ((di, &dyi), &yi) in d.iter_mut().zip(dy).zip(y) {
                *di += yi * (dyi - dot);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::host::testing::{assert_close, floats, leaf, uniform};
    use burn::tensor::Device;

    #[test]
    fn simnorm_forward_and_backward_match_burn_autodiff() {
        let device = Device::flex().autodiff();
        let (b, t, d, group) = (3, 5, 32, 8);
        let mut rng = bsp_core::RandomState::new(9);
        let inp = uniform(&mut rng, b * t * d, -6.0, 6.0);
        let dout = uniform(&mut rng, b * t * d, -1.0, 1.0);
        let x = leaf(&inp, [b, t, d], &device);
        let y = crate::simnorm::simnorm(x.clone(), group);
        let grads = (y.clone() * leaf(&dout, [b, t, d], &device))
            .sum()
            .backward();
        let mut out = vec![0.0; inp.len()];
        softmax_forward(&mut out, &inp, group);
        let mut dinp = vec![0.0; inp.len()];
        softmax_backward(&mut dinp, &dout, &out, group);
        assert_close("out", &out, &floats(y), 1e-6);
        assert_close("dinp", &dinp, &floats(x.grad(&grads).unwrap()), 1e-5);
        // Every group sums to one.
        for grp in out.chunks(group) {
            assert!((grp.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn masked_scores_get_a_vanishing_weight_and_equal_scores_an_equal_one() {
        // A key masked with -inf (padding) gets e^-87.3 relative weight: ~1e-38, never NaN.
        let mut out = [0.0f32; 4];
        softmax_forward(
            &mut out,
            &[0.0, f32::NEG_INFINITY, -1e4, f32::NEG_INFINITY],
            4,
        );
        assert_eq!(out[0], 1.0);
        assert!(out[1..].iter().all(|&w| w > 0.0 && w < 1e-37), "{out:?}");
        softmax_forward(&mut out, &[3.0; 4], 4);
        assert_eq!(out, [0.25; 4]);
    }
}
