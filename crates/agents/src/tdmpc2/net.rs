//! TD-MPC2's MLP (`layers.mlp` of the authors' code): hidden layers `Linear -> [Dropout] -> LayerNorm -> Mish`
//! (dropout on the first layer only, for the Q functions), then a plain `Linear` output, or `Linear -> LayerNorm
//! -> SimNorm` for the encoder and the latent dynamics. Parameters are one flat block (Adam, Polyak averaging and
//! checkpoints work on one slice); forward and backward by hand on `gemm`.
use bsp_core::RandomState;
use bsp_nn::host::act::{mish_backward, mish_forward, simnorm_backward, simnorm_forward};
use bsp_nn::host::kernels::matmul;
use bsp_nn::host::layernorm::{layernorm_backward, layernorm_forward};
use bsp_nn::host::linear::{linear_backward, linear_forward};

const LN_EPS: f32 = 1e-5;

#[derive(Clone, Debug, PartialEq)]
struct Layer {
    d_in: usize,
    d_out: usize,
    w: usize,
    b: usize,
    /// The LayerNorm's gain offset (its shift follows): every layer but a plain output.
    ln: Option<usize>,
}

/// An MLP `d_in -> hidden... -> d_out` in TD-MPC2's form.
#[derive(Clone, Debug, PartialEq)]
pub struct TdNet {
    pub params: Vec<f32>,
    layers: Vec<Layer>,
    /// Dropout probability of the first layer (0: none).
    dropout: f32,
    /// The output is `LayerNorm -> SimNorm` over groups of this size (None: a plain linear output).
    simnorm: Option<usize>,
}

/// What a forward keeps for the backward, per layer: the LayerNorm's input (the affine output after dropout), its
/// row statistics, its output (the activation's input) and the activation; the dropout scales of the first layer.
#[derive(Clone, Debug, Default)]
pub struct TdActs {
    pub rows: usize,
    y: Vec<Vec<f32>>,
    mean: Vec<Vec<f32>>,
    rstd: Vec<Vec<f32>>,
    n: Vec<Vec<f32>>,
    h: Vec<Vec<f32>>,
    drop: Vec<f32>,
    pub out: Vec<f32>,
}

impl TdNet {
    /// The authors' initialisation (`init.weight_init`): weights from a normal of std 0.02 truncated to [-2, 2],
    /// biases 0, LayerNorm gains 1 and shifts 0; `zero_out` zeroes the output layer's weights (the reward and Q
    /// heads). Drawn from `rng` layer by layer.
    pub fn new(
        d_in: usize,
        hidden: &[usize],
        d_out: usize,
        simnorm: Option<usize>,
        dropout: f32,
        zero_out: bool,
        rng: &mut RandomState,
    ) -> Self {
        let dims: Vec<usize> = std::iter::once(d_in)
            .chain(hidden.iter().copied())
            .chain(std::iter::once(d_out))
            .collect();
        let mut params = Vec::new();
        let mut layers = Vec::new();
        let last = dims.len() - 2;
        for k in 0..=last {
            let (i, o) = (dims[k], dims[k + 1]);
            let w = params.len();
            if k == last && zero_out {
                params.extend(std::iter::repeat_n(0.0, i * o));
            } else {
                params.extend((0..i * o).map(|_| {
                    loop {
                        let v = 0.02 * rng.normal();
                        if v.abs() <= 2.0 {
                            break v as f32;
                        }
                    }
                }));
            }
            let b = params.len();
            params.extend(std::iter::repeat_n(0.0, o));
            let ln = (k < last || simnorm.is_some()).then(|| {
                let at = params.len();
                params.extend(std::iter::repeat_n(1.0, o));
                params.extend(std::iter::repeat_n(0.0, o));
                at
            });
            layers.push(Layer {
                d_in: i,
                d_out: o,
                w,
                b,
                ln,
            });
        }
        Self {
            params,
            layers,
            dropout,
            simnorm,
        }
    }

    pub fn d_in(&self) -> usize {
        self.layers[0].d_in
    }

    pub fn d_out(&self) -> usize {
        self.layers.last().expect("a layer").d_out
    }

    /// Named tensors in block order: `(name, shape, offset)`.
    pub fn tensors(&self) -> Vec<(String, Vec<usize>, usize)> {
        let mut t = Vec::new();
        for (k, l) in self.layers.iter().enumerate() {
            t.push((format!("l{k}.weight"), vec![l.d_in, l.d_out], l.w));
            t.push((format!("l{k}.bias"), vec![l.d_out], l.b));
            if let Some(g) = l.ln {
                t.push((format!("l{k}.ln.weight"), vec![l.d_out], g));
                t.push((format!("l{k}.ln.bias"), vec![l.d_out], g + l.d_out));
            }
        }
        t
    }

    /// Multiply-adds of one row's forward.
    pub fn macs(&self) -> usize {
        self.layers.iter().map(|l| l.d_in * l.d_out).sum()
    }

    fn slice(&self, at: usize, n: usize) -> &[f32] {
        &self.params[at..at + n]
    }

    /// `x: [rows, d_in]` -> `[rows, d_out]` into `acts.out`, keeping what [`TdNet::backward`] needs; dropout (the
    /// network's training mode) only when `dropout_rng` is given.
    pub fn forward(&self, x: &[f32], acts: &mut TdActs, dropout_rng: Option<&mut RandomState>) {
        let rows = x.len() / self.d_in();
        assert_eq!(x.len(), rows * self.d_in(), "TdNet::forward: input shape");
        let nl = self.layers.len();
        acts.rows = rows;
        for v in [
            &mut acts.y,
            &mut acts.mean,
            &mut acts.rstd,
            &mut acts.n,
            &mut acts.h,
        ] {
            v.resize(nl, Vec::new());
        }
        acts.drop.clear();
        let mut rng = dropout_rng.filter(|_| self.dropout > 0.0);
        for (k, l) in self.layers.iter().enumerate() {
            let mut y = vec![0.0f32; rows * l.d_out];
            {
                let input: &[f32] = if k == 0 { x } else { &acts.h[k - 1] };
                linear_forward(
                    &mut y,
                    input,
                    self.slice(l.w, l.d_in * l.d_out),
                    self.slice(l.b, l.d_out),
                    l.d_in,
                );
            }
            if k == 0
                && let Some(r) = rng.as_deref_mut()
            {
                let keep = 1.0 / (1.0 - self.dropout);
                acts.drop = (0..y.len())
                    .map(|_| {
                        if r.random_sample() < self.dropout as f64 {
                            0.0
                        } else {
                            keep
                        }
                    })
                    .collect();
                y.iter_mut().zip(&acts.drop).for_each(|(v, m)| *v *= m);
            }
            let Some(g) = l.ln else {
                acts.out = y;
                break;
            };
            let mut n = vec![0.0f32; rows * l.d_out];
            acts.mean[k].resize(rows, 0.0);
            acts.rstd[k].resize(rows, 0.0);
            layernorm_forward(
                &mut n,
                &mut acts.mean[k],
                &mut acts.rstd[k],
                &y,
                self.slice(g, l.d_out),
                self.slice(g + l.d_out, l.d_out),
                l.d_out,
                LN_EPS,
            );
            let mut h = vec![0.0f32; rows * l.d_out];
            if k + 1 == nl {
                simnorm_forward(
                    &mut h,
                    &n,
                    self.simnorm.expect("a normed output is SimNorm"),
                );
                acts.y[k] = y;
                acts.n[k] = n;
                acts.out = h;
                break;
            }
            mish_forward(&mut h, &n);
            acts.y[k] = y;
            acts.n[k] = n;
            acts.h[k] = h;
        }
    }

    /// The output for `x` (evaluation mode: no dropout), keeping nothing: the planner's path, with two buffers
    /// per layer (the affine output starts as the bias rows, the activation overwrites it) instead of the
    /// training forward's four. The same values as [`TdNet::forward`].
    pub fn output(&self, x: &[f32]) -> Vec<f32> {
        let rows = x.len() / self.d_in();
        assert_eq!(x.len(), rows * self.d_in(), "TdNet::output: input shape");
        let nl = self.layers.len();
        let mut cur: Vec<f32> = Vec::new();
        let (mut mean, mut rstd) = (vec![0.0f32; rows], vec![0.0f32; rows]);
        for (k, l) in self.layers.iter().enumerate() {
            let mut y = Vec::with_capacity(rows * l.d_out);
            let bias = self.slice(l.b, l.d_out);
            for _ in 0..rows {
                y.extend_from_slice(bias);
            }
            let input: &[f32] = if k == 0 { x } else { &cur };
            matmul(
                rows,
                l.d_out,
                l.d_in,
                &mut y,
                true,
                input,
                (l.d_in, 1),
                self.slice(l.w, l.d_in * l.d_out),
                (l.d_out, 1),
            );
            let Some(g) = l.ln else {
                return y;
            };
            let mut n = vec![0.0f32; rows * l.d_out];
            layernorm_forward(
                &mut n,
                &mut mean,
                &mut rstd,
                &y,
                self.slice(g, l.d_out),
                self.slice(g + l.d_out, l.d_out),
                l.d_out,
                LN_EPS,
            );
            if k + 1 == nl {
                simnorm_forward(
                    &mut y,
                    &n,
                    self.simnorm.expect("a normed output is SimNorm"),
                );
            } else {
                mish_forward(&mut y, &n);
            }
            cur = y;
        }
        cur
    }

    /// Backward of `dy = dL/d output` through the last [`TdNet::forward`] of `x`: adds the parameter gradients to
    /// `grad` (None: input gradient only) and returns `dL/dx` when `want_input`.
    pub fn backward(
        &self,
        x: &[f32],
        acts: &TdActs,
        dy: &[f32],
        mut grad: Option<&mut [f32]>,
        want_input: bool,
    ) -> Option<Vec<f32>> {
        let rows = acts.rows;
        let nl = self.layers.len();
        let mut d = dy.to_vec();
        for k in (0..nl).rev() {
            let l = &self.layers[k];
            // d is dL/d(this layer's output); take it back to dL/d(affine output).
            if let Some(g) = l.ln {
                let mut dn = vec![0.0f32; rows * l.d_out];
                if k + 1 == nl {
                    simnorm_backward(&mut dn, &d, &acts.out, self.simnorm.expect("SimNorm"));
                } else {
                    mish_backward(&mut dn, &d, &acts.n[k]);
                }
                let mut dyv = vec![0.0f32; rows * l.d_out];
                let (mut dg, mut db) = (vec![0.0f32; l.d_out], vec![0.0f32; l.d_out]);
                layernorm_backward(
                    &mut dyv,
                    &mut dg,
                    &mut db,
                    &dn,
                    &acts.y[k],
                    self.slice(g, l.d_out),
                    &acts.mean[k],
                    &acts.rstd[k],
                    l.d_out,
                );
                if let Some(gr) = grad.as_deref_mut() {
                    gr[g..g + l.d_out]
                        .iter_mut()
                        .zip(&dg)
                        .for_each(|(a, b)| *a += b);
                    gr[g + l.d_out..g + 2 * l.d_out]
                        .iter_mut()
                        .zip(&db)
                        .for_each(|(a, b)| *a += b);
                }
                d = dyv;
            }
            if k == 0 && !acts.drop.is_empty() {
                d.iter_mut().zip(&acts.drop).for_each(|(v, m)| *v *= m);
            }
            let input: &[f32] = if k == 0 { x } else { &acts.h[k - 1] };
            let want = k > 0 || want_input;
            let w = self.slice(l.w, l.d_in * l.d_out);
            let mut dinp = want.then(|| vec![0.0f32; rows * l.d_in]);
            match grad.as_deref_mut() {
                Some(g) => {
                    let (gw, rest) = g[l.w..].split_at_mut(l.d_in * l.d_out);
                    let gb = &mut rest[l.b - l.w - l.d_in * l.d_out..][..l.d_out];
                    linear_backward(dinp.as_deref_mut(), gw, gb, &d, input, w, l.d_in);
                }
                None => {
                    if let Some(di) = dinp.as_deref_mut() {
                        matmul(
                            rows,
                            l.d_in,
                            l.d_out,
                            di,
                            false,
                            &d,
                            (l.d_out, 1),
                            w,
                            (1, l.d_out),
                        );
                    }
                }
            }
            match dinp {
                Some(di) if k > 0 => d = di,
                other => return other,
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn loss(net: &TdNet, x: &[f32], c: &[f32]) -> f64 {
        net.output(x)
            .iter()
            .zip(c)
            .map(|(a, b)| (*a as f64) * (*b as f64))
            .sum()
    }

    /// Parameter and input gradients against central differences, for each output kind.
    #[test]
    fn backward_matches_finite_differences() {
        for simnorm in [None, Some(4)] {
            let mut rng = RandomState::new(3);
            let mut net = TdNet::new(5, &[7, 6], 8, simnorm, 0.0, false, &mut rng);
            // Larger weights than the init so the check sees curvature.
            net.params.iter_mut().for_each(|p| *p = *p * 20.0 + 0.05);
            let x: Vec<f32> = (0..15).map(|_| rng.normal() as f32).collect();
            let c: Vec<f32> = (0..24).map(|_| rng.normal() as f32).collect();
            let mut acts = TdActs::default();
            net.forward(&x, &mut acts, None);
            let mut g = vec![0.0f32; net.params.len()];
            let dx = net.backward(&x, &acts, &c, Some(&mut g), true).unwrap();
            let h = 1e-2f32;
            for i in (0..net.params.len()).step_by(7) {
                let (mut p, mut m) = (net.clone(), net.clone());
                p.params[i] += h;
                m.params[i] -= h;
                let num = (loss(&p, &x, &c) - loss(&m, &x, &c)) / (2.0 * h as f64);
                assert!(
                    (g[i] as f64 - num).abs() < 2e-2 * (1.0 + num.abs()),
                    "param {i}: {} vs {num}",
                    g[i]
                );
            }
            for i in 0..x.len() {
                let (mut p, mut m) = (x.clone(), x.clone());
                p[i] += h;
                m[i] -= h;
                let num = (loss(&net, &p, &c) - loss(&net, &m, &c)) / (2.0 * h as f64);
                assert!(
                    (dx[i] as f64 - num).abs() < 2e-2 * (1.0 + num.abs()),
                    "x {i}: {} vs {num}",
                    dx[i]
                );
            }
        }
    }

    #[test]
    fn the_lean_output_equals_the_training_forward() {
        for simnorm in [None, Some(8)] {
            let mut rng = RandomState::new(5);
            let net = TdNet::new(9, &[33, 17], 16, simnorm, 0.0, false, &mut rng);
            let x: Vec<f32> = (0..27).map(|_| rng.normal() as f32).collect();
            let mut a = TdActs::default();
            net.forward(&x, &mut a, None);
            assert_eq!(net.output(&x), a.out);
        }
    }

    #[test]
    fn dropout_only_in_training_mode_and_zero_init_output() {
        let mut rng = RandomState::new(1);
        let net = TdNet::new(4, &[64], 3, None, 0.5, true, &mut rng);
        let x = vec![0.3f32; 8];
        assert!(
            net.output(&x).iter().all(|&v| v == 0.0),
            "zeroed output weights, zero biases"
        );
        let mut a = TdActs::default();
        net.forward(&x, &mut a, Some(&mut RandomState::new(2)));
        let dropped = a.drop.iter().filter(|&&m| m == 0.0).count();
        assert!(
            dropped > 20 && dropped < 108,
            "about half of 128 dropped, got {dropped}"
        );
        net.forward(&x, &mut a, None);
        assert!(a.drop.is_empty());
    }
}
