//! Multi-head self-attention of one window, forward and backward, on [`matmul_strided`]: each head's columns of the
//! packed `q`, `k`, `v` rows (`d` apart) are addressed by strides, so nothing is transposed or copied. The key
//! padding mask of the burn model is the window's extent itself: the host engine packs each window's valid tokens
//! together, so a query only ever sees its own window's valid keys (burn fills padded scores with -1e4, whose
//! softmax weight is exactly 0 in f32).
use super::kernels::{exp, matmul_strided, max8, simd_fn, sum8};

/// One window's attention geometry: `rq` query rows attending over `n` key rows, `heads` heads of `dh` columns in
/// rows of `d = heads * dh`.
#[derive(Clone, Copy, Debug)]
pub struct Shape {
    pub rq: usize,
    pub n: usize,
    pub heads: usize,
    pub dh: usize,
}

impl Shape {
    fn d(&self) -> usize {
        self.heads * self.dh
    }

    /// The score scale, `1 / sqrt(dh)` (burn divides the scores by `sqrt(d_k)`).
    fn scale(&self) -> f32 {
        1.0 / (self.dh as f32).sqrt()
    }

    /// Length of the window's attention weights, `[heads, rq, n]`.
    pub fn probs(&self) -> usize {
        self.heads * self.rq * self.n
    }
}

/// `sum(a * b)` in the fixed eight-lane order of [`sum8`].
#[inline]
fn dot8(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    for (i, (x, y)) in ra.iter().zip(rb).enumerate() {
        acc[i] += x * y;
    }
    sum8(&acc)
}

simd_fn! {
    /// Softmax of each row of `n` values in place (max subtracted first, the fast [`exp`]).
    fn softmax_rows(x: &mut [f32], n: usize) {
        for row in x.chunks_exact_mut(n) {
            let max = max8(row);
            row.iter_mut().for_each(|v| *v = exp(*v - max));
            let inv = 1.0 / sum8(row);
            row.iter_mut().for_each(|v| *v *= inv);
        }
    }
}

simd_fn! {
    /// The softmax backward of each row in place, with the score scale folded in: `ds = scale * p * (dp - sum(dp * p))`.
    fn softmax_rows_backward(ds: &mut [f32], p: &[f32], n: usize, scale: f32) {
        for (dsr, pr) in ds.chunks_exact_mut(n).zip(p.chunks_exact(n)) {
            let dot = dot8(dsr, pr);
            for (x, &pi) in dsr.iter_mut().zip(pr) {
                *x = scale * pi * (*x - dot);
            }
        }
    }
}

/// `ctx[rq, d] = softmax(q k^T / sqrt(dh)) v` per head; `q: [rq, d]`, `k`, `v: [n, d]` (row-major, `d` wide);
/// writes the weights to `probs` (`[heads, rq, n]`, kept for the backward).
pub fn attention_forward(
    ctx: &mut [f32],
    probs: &mut [f32],
    q: &[f32],
    k: &[f32],
    v: &[f32],
    s: Shape,
) {
    let (d, dh, n, rq) = (s.d(), s.dh, s.n, s.rq);
    let scale = s.scale();
    for h in 0..s.heads {
        let p = &mut probs[h * rq * n..(h + 1) * rq * n];
        // p = scale * q_h k_h^T: [rq, dh] x [dh, n].
        matmul_strided(
            rq,
            n,
            dh,
            p,
            n,
            false,
            scale,
            &q[h * dh..],
            (d, 1),
            &k[h * dh..],
            (1, d),
        );
        softmax_rows(p, n);
        // ctx_h = p v_h: [rq, n] x [n, dh].
        matmul_strided(
            rq,
            dh,
            n,
            &mut ctx[h * dh..],
            d,
            false,
            1.0,
            p,
            (n, 1),
            &v[h * dh..],
            (d, 1),
        );
    }
}

/// Writes `dq`, `dk`, `dv` (same shapes as `q`, `k`, `v`) given `dctx` and the forward's `probs`; `scratch` holds
/// at least `rq * n` values.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    scratch: &mut [f32],
    dctx: &[f32],
    probs: &[f32],
    q: &[f32],
    k: &[f32],
    v: &[f32],
    s: Shape,
) {
    let (d, dh, n, rq) = (s.d(), s.dh, s.n, s.rq);
    let scale = s.scale();
    let ds = &mut scratch[..rq * n];
    for h in 0..s.heads {
        let p = &probs[h * rq * n..(h + 1) * rq * n];
        let col = h * dh;
        // dp = dctx_h v_h^T: [rq, dh] x [dh, n].
        matmul_strided(
            rq,
            n,
            dh,
            ds,
            n,
            false,
            1.0,
            &dctx[col..],
            (d, 1),
            &v[col..],
            (1, d),
        );
        // dv_h = p^T dctx_h: [n, rq] x [rq, dh].
        matmul_strided(
            n,
            dh,
            rq,
            &mut dv[col..],
            d,
            false,
            1.0,
            p,
            (1, n),
            &dctx[col..],
            (d, 1),
        );
        softmax_rows_backward(ds, p, n, scale);
        // dq_h = ds k_h: [rq, n] x [n, dh];  dk_h = ds^T q_h: [n, rq] x [rq, dh].
        matmul_strided(
            rq,
            dh,
            n,
            &mut dq[col..],
            d,
            false,
            1.0,
            ds,
            (n, 1),
            &k[col..],
            (d, 1),
        );
        matmul_strided(
            n,
            dh,
            rq,
            &mut dk[col..],
            d,
            false,
            1.0,
            ds,
            (1, n),
            &q[col..],
            (d, 1),
        );
    }
}
