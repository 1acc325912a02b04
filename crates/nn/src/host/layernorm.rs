//! LayerNorm over the last dimension, `out = (x - mean) / sqrt(var + eps) * weight + bias` with the population
//! variance (burn's and PyTorch's `LayerNorm`), forward and backward as in llm.c: the forward keeps each row's mean
//! and reciprocal std for the backward, which accumulates into the gradient buffers.
use super::kernels::{simd_fn, sum8};

simd_fn! {
    /// `inp`, `out`: `[rows, c]`; `weight`, `bias`: `[c]`; `mean`, `rstd`: `[rows]` (written, for the backward).
    pub fn layernorm_forward(
        out: &mut [f32],
        mean: &mut [f32],
        rstd: &mut [f32],
        inp: &[f32],
        weight: &[f32],
        bias: &[f32],
        c: usize,
        eps: f32,
    ) {
        let rows = inp.len() / c;
        assert!(out.len() == rows * c && mean.len() == rows && rstd.len() == rows);
        assert!(weight.len() == c && bias.len() == c);
        for r in 0..rows {
            let x = &inp[r * c..(r + 1) * c];
            let m = sum8(x) / c as f32;
            // Element i into lane i % 8, in order (as eight-wide chunks, so the loop vectorises).
            let mut acc = [0.0f32; 8];
            let mut chunks = x.chunks_exact(8);
            for ch in &mut chunks {
                for (a, &xi) in acc.iter_mut().zip(ch) {
                    *a += (xi - m) * (xi - m);
                }
            }
            for (a, &xi) in acc.iter_mut().zip(chunks.remainder()) {
                *a += (xi - m) * (xi - m);
            }
            let v = sum8(&acc) / c as f32;
            let s = 1.0 / (v + eps).sqrt();
            for (((o, &xi), &w), &b) in out[r * c..(r + 1) * c]
                .iter_mut()
                .zip(x)
                .zip(weight)
                .zip(bias)
            {
                *o = (xi - m) * s * w + b;
            }
            mean[r] = m;
            rstd[r] = s;
        }
    }
}

simd_fn! {
    /// Adds the gradients of a loss with `dout = dL/d out` to `dinp` (`[rows, c]`), `dweight` and `dbias` (`[c]`),
    /// given the forward's input and its `mean` and `rstd`.
    pub fn layernorm_backward(
        dinp: &mut [f32],
        dweight: &mut [f32],
        dbias: &mut [f32],
        dout: &[f32],
        inp: &[f32],
        weight: &[f32],
        mean: &[f32],
        rstd: &[f32],
        c: usize,
    ) {
        let rows = inp.len() / c;
        assert!(dinp.len() == rows * c && dout.len() == rows * c);
        assert!(dweight.len() == c && dbias.len() == c && mean.len() == rows && rstd.len() == rows);
        for r in 0..rows {
            let (x, dy) = (&inp[r * c..(r + 1) * c], &dout[r * c..(r + 1) * c]);
            let (m, s) = (mean[r], rstd[r]);
            // The two reductions of the backward: mean(dnorm) and mean(dnorm * norm), dnorm = dout * weight.
            let (mut a1, mut a2) = ([0.0f32; 8], [0.0f32; 8]);
            for j in 0..c {
                let norm = (x[j] - m) * s;
                let dnorm = weight[j] * dy[j];
                a1[j % 8] += dnorm;
                a2[j % 8] += dnorm * norm;
            }
            let dnorm_mean = sum8(&a1) / c as f32;
            let dnorm_norm_mean = sum8(&a2) / c as f32;
            let di = &mut dinp[r * c..(r + 1) * c];
            for j in 0..c {
                let norm = (x[j] - m) * s;
                let dnorm = weight[j] * dy[j];
                dbias[j] += dy[j];
                dweight[j] += norm * dy[j];
                di[j] += (dnorm - dnorm_mean - norm * dnorm_norm_mean) * s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::host::testing::{assert_close, floats, leaf, uniform};
    use burn::module::Param;
    use burn::nn::LayerNormConfig;
    use burn::tensor::Device;

    /// The variance loop in eight-wide chunks gives the bits of the per-element `acc[i % 8]` loop it replaced.
    #[test]
    fn the_chunked_variance_keeps_the_bits_of_the_indexed_one() {
        let mut rng = bsp_core::RandomState::new(9);
        for c in [5usize, 8, 24, 37, 384] {
            let rows = 6;
            let x: Vec<f32> = (0..rows * c)
                .map(|_| (rng.normal() * 3.0 + 1.5) as f32)
                .collect();
            let (w, b) = (
                uniform(&mut rng, c, 0.5, 1.5),
                uniform(&mut rng, c, -0.5, 0.5),
            );
            let mut out = vec![0.0f32; rows * c];
            let (mut m, mut r) = (vec![0.0f32; rows], vec![0.0f32; rows]);
            layernorm_forward(&mut out, &mut m, &mut r, &x, &w, &b, c, 1e-5);
            for row in 0..rows {
                let xr = &x[row * c..(row + 1) * c];
                let mean = sum8(xr) / c as f32;
                let mut acc = [0.0f32; 8];
                for (i, &xi) in xr.iter().enumerate() {
                    acc[i % 8] += (xi - mean) * (xi - mean);
                }
                let s = 1.0 / (sum8(&acc) / c as f32 + 1e-5).sqrt();
                assert_eq!(r[row].to_bits(), s.to_bits(), "c = {c}, row {row}");
                for i in 0..c {
                    let want = (xr[i] - mean) * s * w[i] + b[i];
                    assert_eq!(out[row * c + i].to_bits(), want.to_bits());
                }
            }
        }
    }

    #[test]
    fn layernorm_forward_and_backward_match_burn_autodiff() {
        let device = Device::flex().autodiff();
        let (rows, c) = (7, 24);
        let mut rng = bsp_core::RandomState::new(5);
        // Rows with offsets and scales far from 0 and 1, where a careless variance loses digits.
        let inp: Vec<f32> = uniform(&mut rng, rows * c, -3.0, 3.0)
            .iter()
            .enumerate()
            .map(|(i, &v)| v * (1.0 + (i / c) as f32) + 2.0 * (i / c) as f32)
            .collect();
        let weight = uniform(&mut rng, c, 0.5, 1.5);
        let bias = uniform(&mut rng, c, -0.5, 0.5);
        let dout = uniform(&mut rng, rows * c, -1.0, 1.0);

        let mut ln = LayerNormConfig::new(c).init(&device);
        ln.gamma = Param::from_tensor(leaf(&weight, [c], &device));
        ln.beta = Some(Param::from_tensor(leaf(&bias, [c], &device)));
        let x = leaf(&inp, [rows, c], &device);
        let y = ln.forward(x.clone());
        let grads = (y.clone() * leaf(&dout, [rows, c], &device))
            .sum()
            .backward();

        let (mut out, mut mean, mut rstd) = (vec![0.0; rows * c], vec![0.0; rows], vec![0.0; rows]);
        layernorm_forward(
            &mut out, &mut mean, &mut rstd, &inp, &weight, &bias, c, 1e-5,
        );
        assert_close("out", &out, &floats(y), 1e-5);
        let (mut dinp, mut dw, mut db) = (vec![0.0; rows * c], vec![0.0; c], vec![0.0; c]);
        layernorm_backward(
            &mut dinp, &mut dw, &mut db, &dout, &inp, &weight, &mean, &rstd, c,
        );
        assert_close("dinp", &dinp, &floats(x.grad(&grads).unwrap()), 1e-4);
        assert_close(
            "dweight",
            &dw,
            &floats(ln.gamma.val().grad(&grads).unwrap()),
            1e-4,
        );
        let beta = ln.beta.as_ref().unwrap().val();
        assert_close("dbias", &db, &floats(beta.grad(&grads).unwrap()), 1e-4);
    }
}
