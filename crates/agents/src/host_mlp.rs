//! The host MLP of SAC (`bsp_agents::sac`), its body model and TD-MPC2 (`bsp_agents::tdmpc2`): parameters in one
//! flat block (so Adam, Polyak averaging and checkpoints work on one slice), hidden layers
//! `Linear -> [Dropout] -> [LayerNorm] -> activation`, then a plain `Linear` output or `Linear -> LayerNorm ->
//! SimNorm`. SAC's form ([`Net::new`]): ReLU, PyTorch's default initialisation, an optional LayerNorm (the critic
//! blocks of BRO and CrossQ); TD-MPC2's (`layers.mlp` of the authors' code, [`Net::tdmpc2`]): LayerNorm and Mish,
//! dropout on the first layer (its Q functions), a SimNorm output for the encoder and the latent dynamics. Also
//! SimBa's residual network ([`Net::residual`]: an input layer, blocks `h + W2 relu(W1 LN(h))` with a 4x inner
//! width, a final LayerNorm and the output layer). PPO's MLPs ([`Net::from_layers`]: the burn `Mlp`'s weights, ReLU
//! or tanh, no LayerNorm) on its host engine and for acting. Forward and backward by hand on `gemm`.
use bsp_core::RandomState;
use bsp_nn::host::act::{mish_backward, mish_forward, simnorm_backward, simnorm_forward};
use bsp_nn::host::kernels::{matmul, tanh};
use bsp_nn::host::layernorm::{layernorm_backward, layernorm_forward};
use bsp_nn::host::linear::{linear_backward, linear_forward};

/// One affine layer's place in the block, and its LayerNorm's (hidden layers only).
#[derive(Clone, Debug, PartialEq)]
struct Layer {
    d_in: usize,
    d_out: usize,
    w: usize,
    b: usize,
    ln: Option<usize>,
}

/// An MLP `d_in -> hidden... -> d_out` over a flat parameter block, or with `res` SimBa's residual network.
#[derive(Clone, Debug, PartialEq)]
pub struct Net {
    pub params: Vec<f32>,
    layers: Vec<Layer>,
    res: Option<Res>,
    act: Act,
    /// Dropout probability of the first layer (0: none), applied by [`Net::forward_dropout`].
    dropout: f32,
    /// The output is `LayerNorm -> SimNorm` over groups of this size (None: a plain linear output).
    simnorm: Option<usize>,
}

/// The hidden layers' activation.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Act {
    Relu,
    Mish,
    Tanh,
}

/// The residual network's parts: `layers[0]` the input layer, `layers[1 + 2k]` and `layers[2 + 2k]` block k's two
/// affine layers (`ln[k]` its LayerNorm's offset), the last layer the output, `ln[blocks]` the final LayerNorm.
#[derive(Clone, Debug, PartialEq)]
struct Res {
    width: usize,
    blocks: usize,
    ln: Vec<usize>,
}

/// What a forward pass keeps for the backward: per layer with a LayerNorm or activation the LayerNorm's input (the
/// affine output after dropout), its row statistics, its output (the activation's input; Mish only) and the
/// activation; the first layer's dropout scales; the output.
#[derive(Clone, Debug, Default)]
pub struct Acts {
    pub rows: usize,
    z: Vec<Vec<f32>>,
    mean: Vec<Vec<f32>>,
    rstd: Vec<Vec<f32>>,
    n: Vec<Vec<f32>>,
    h: Vec<Vec<f32>>,
    drop: Vec<f32>,
    pub out: Vec<f32>,
}

const LN_EPS: f32 = 1e-5;

/// Appends an affine layer `i -> o` to `params`, its weights then its biases drawn by `draw(true)` and
/// `draw(false)` in that order, then (with `ln`) its LayerNorm's gains 1 and shifts 0.
fn push_layer(
    params: &mut Vec<f32>,
    i: usize,
    o: usize,
    ln: bool,
    mut draw: impl FnMut(bool) -> f32,
) -> Layer {
    let w = params.len();
    params.extend((0..i * o).map(|_| draw(true)));
    let b = params.len();
    params.extend((0..o).map(|_| draw(false)));
    let ln = ln.then(|| {
        let at = params.len();
        params.extend(std::iter::repeat_n(1.0, o));
        params.extend(std::iter::repeat_n(0.0, o));
        at
    });
    Layer {
        d_in: i,
        d_out: o,
        w,
        b,
        ln,
    }
}

/// `d_in, hidden.., d_out`.
fn widths(d_in: usize, hidden: &[usize], d_out: usize) -> Vec<usize> {
    std::iter::once(d_in)
        .chain(hidden.iter().copied())
        .chain(std::iter::once(d_out))
        .collect()
}

/// [`push_layer`] with PyTorch's default `nn.Linear` initialisation: weights and biases uniform in
/// +-1/sqrt(fan_in).
fn torch_layer(
    params: &mut Vec<f32>,
    i: usize,
    o: usize,
    ln: bool,
    rng: &mut RandomState,
) -> Layer {
    let bound = 1.0 / (i as f64).sqrt();
    push_layer(params, i, o, ln, |_| rng.uniform(-bound, bound) as f32)
}

impl Net {
    /// PyTorch's default initialisation of `nn.Linear` (Stable-Baselines3's SAC networks): weights and biases
    /// uniform in +-1/sqrt(fan_in); LayerNorm gains 1 and shifts 0. Drawn from `rng` layer by layer.
    pub fn new(
        d_in: usize,
        hidden: &[usize],
        d_out: usize,
        layer_norm: bool,
        rng: &mut RandomState,
    ) -> Self {
        let dims = widths(d_in, hidden, d_out);
        let (mut params, mut layers) = (Vec::new(), Vec::new());
        for k in 0..dims.len() - 1 {
            let (i, o) = (dims[k], dims[k + 1]);
            let ln = layer_norm && k + 2 < dims.len();
            layers.push(torch_layer(&mut params, i, o, ln, rng));
        }
        Self {
            params,
            layers,
            res: None,
            act: Act::Relu,
            dropout: 0.0,
            simnorm: None,
        }
    }

    /// TD-MPC2's MLP with the authors' initialisation (`init.weight_init`): weights from a normal of std 0.02
    /// truncated to [-2, 2], biases 0, LayerNorm gains 1 and shifts 0; every hidden layer `LayerNorm -> Mish`, the
    /// output `LayerNorm -> SimNorm` with `simnorm` (groups of that size) or plain; dropout `dropout` on the first
    /// layer in training mode; `zero_out` zeroes the output layer's weights (the reward and Q heads). Drawn from
    /// `rng` layer by layer.
    pub fn tdmpc2(
        d_in: usize,
        hidden: &[usize],
        d_out: usize,
        simnorm: Option<usize>,
        dropout: f32,
        zero_out: bool,
        rng: &mut RandomState,
    ) -> Self {
        let dims = widths(d_in, hidden, d_out);
        let (mut params, mut layers) = (Vec::new(), Vec::new());
        let last = dims.len() - 2;
        for k in 0..=last {
            let (i, o) = (dims[k], dims[k + 1]);
            let zero = k == last && zero_out;
            let ln = k < last || simnorm.is_some();
            layers.push(push_layer(&mut params, i, o, ln, |weight| {
                if !weight || zero {
                    return 0.0;
                }
                loop {
                    let v = 0.02 * rng.normal();
                    if v.abs() <= 2.0 {
                        break v as f32;
                    }
                }
            }));
        }
        Self {
            params,
            layers,
            res: None,
            act: Act::Mish,
            dropout,
            simnorm,
        }
    }

    /// SimBa's residual network (Lee et al. 2024): `d_in -> width`, then `blocks` blocks
    /// `h <- h + W2 relu(W1 LN(h))` (`W1: width -> 4 width`), a final LayerNorm and `width -> d_out`; affine layers
    /// with PyTorch's default initialisation as [`Net::new`], LayerNorms with gains 1 and shifts 0.
    pub fn residual(
        d_in: usize,
        width: usize,
        blocks: usize,
        d_out: usize,
        rng: &mut RandomState,
    ) -> Self {
        let mut params = Vec::new();
        let mut layers = Vec::new();
        let mut dense =
            |params: &mut Vec<f32>, i: usize, o: usize| torch_layer(params, i, o, false, rng);
        let norm = |params: &mut Vec<f32>| {
            let at = params.len();
            params.extend(std::iter::repeat_n(1.0, width));
            params.extend(std::iter::repeat_n(0.0, width));
            at
        };
        layers.push(dense(&mut params, d_in, width));
        let mut ln = Vec::new();
        for _ in 0..blocks {
            ln.push(norm(&mut params));
            layers.push(dense(&mut params, width, 4 * width));
            layers.push(dense(&mut params, 4 * width, width));
        }
        ln.push(norm(&mut params));
        layers.push(dense(&mut params, width, d_out));
        Self {
            params,
            layers,
            res: Some(Res { width, blocks, ln }),
            act: Act::Relu,
            dropout: 0.0,
            simnorm: None,
        }
    }

    /// A plain MLP with the given weights, layer by layer `(w [d_in, d_out] row-major, b [d_out])` (burn's `Linear`
    /// layout): hidden layers ReLU (`relu`) or tanh, a linear output, no LayerNorm. PPO's networks, copied from
    /// its burn modules.
    pub fn from_layers(layers: impl IntoIterator<Item = (Vec<f32>, Vec<f32>)>, relu: bool) -> Self {
        let mut params = Vec::new();
        let layers = layers
            .into_iter()
            .map(|(w, b)| {
                let (d_in, d_out) = (w.len() / b.len().max(1), b.len());
                assert_eq!(w.len(), d_in * d_out, "Net::from_layers: weight shape");
                let at = params.len();
                params.extend(w);
                params.extend(b);
                Layer {
                    d_in,
                    d_out,
                    w: at,
                    b: at + d_in * d_out,
                    ln: None,
                }
            })
            .collect::<Vec<_>>();
        assert!(!layers.is_empty(), "Net::from_layers: no layer");
        Self {
            params,
            layers,
            res: None,
            act: if relu { Act::Relu } else { Act::Tanh },
            dropout: 0.0,
            simnorm: None,
        }
    }

    /// Affine layer `k`'s weights (`[d_in, d_out]` row-major) and biases.
    pub fn layer(&self, k: usize) -> (&[f32], &[f32]) {
        let l = &self.layers[k];
        (self.slice(l.w, l.d_in * l.d_out), self.slice(l.b, l.d_out))
    }

    /// The number of affine layers.
    pub fn depth(&self) -> usize {
        self.layers.len()
    }

    pub fn d_in(&self) -> usize {
        self.layers[0].d_in
    }

    pub fn d_out(&self) -> usize {
        self.layers.last().expect("a layer").d_out
    }

    /// Named tensors in block order: `(name, shape, offset)` (`l0.weight` `[d_in, d_out]`, `l0.bias`, `l0.ln.weight`,
    /// `l0.ln.bias`, ...), for checkpoints and the optimiser's per-tensor moments.
    pub fn tensors(&self) -> Vec<(String, Vec<usize>, usize)> {
        let mut t = Vec::new();
        if let Some(r) = &self.res {
            for (k, &g) in r.ln.iter().enumerate() {
                let name = if k < r.blocks {
                    format!("block{k}.ln")
                } else {
                    "final_ln".into()
                };
                t.push((format!("{name}.weight"), vec![r.width], g));
                t.push((format!("{name}.bias"), vec![r.width], g + r.width));
            }
        }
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

    /// `(offset, length)` of each tensor of [`Net::tensors`].
    pub fn ranges(&self) -> Vec<(usize, usize)> {
        self.tensors()
            .into_iter()
            .map(|(_, s, o)| (o, s.iter().product()))
            .collect()
    }

    fn slice(&self, at: usize, n: usize) -> &[f32] {
        &self.params[at..at + n]
    }

    /// Multiply-adds of one row's forward.
    pub fn macs(&self) -> usize {
        self.layers.iter().map(|l| l.d_in * l.d_out).sum()
    }

    /// `x: [rows, d_in]` -> the output `[rows, d_out]`, keeping what [`Net::backward`] needs in `acts` (no dropout:
    /// evaluation mode).
    pub fn forward(&self, x: &[f32], acts: &mut Acts) {
        self.forward_dropout(x, acts, None)
    }

    /// [`Net::forward`] in training mode when `dropout_rng` is given: the first layer's dropout drawn from it.
    pub fn forward_dropout(
        &self,
        x: &[f32],
        acts: &mut Acts,
        dropout_rng: Option<&mut RandomState>,
    ) {
        if self.res.is_some() {
            return self.forward_res(x, acts);
        }
        let rows = x.len() / self.d_in();
        assert_eq!(x.len(), rows * self.d_in(), "Net::forward: input shape");
        let nl = self.layers.len();
        acts.rows = rows;
        for v in [
            &mut acts.z,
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
            let input: &[f32] = if k == 0 { x } else { &acts.h[k - 1] };
            linear_forward(
                &mut y,
                input,
                self.slice(l.w, l.d_in * l.d_out),
                self.slice(l.b, l.d_out),
                l.d_in,
            );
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
            let last = k + 1 == nl;
            if last && self.simnorm.is_none() {
                acts.out = y;
                break;
            }
            let n = match l.ln {
                Some(g) => {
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
                    n
                }
                None => y.clone(),
            };
            acts.z[k] = y;
            if last {
                let mut h = vec![0.0f32; rows * l.d_out];
                simnorm_forward(&mut h, &n, self.simnorm.expect("a normed output"));
                acts.n[k] = n;
                acts.out = h;
                break;
            }
            acts.h[k] = match self.act {
                Act::Relu => {
                    let mut h = n;
                    h.iter_mut().for_each(|v| *v = v.max(0.0));
                    h
                }
                Act::Mish => {
                    let mut h = vec![0.0f32; rows * l.d_out];
                    mish_forward(&mut h, &n);
                    acts.n[k] = n;
                    h
                }
                Act::Tanh => {
                    let mut h = n;
                    h.iter_mut().for_each(|v| *v = tanh(*v));
                    h
                }
            };
        }
    }

    /// The output for `x` (evaluation mode: no dropout), keeping nothing: the planner's and the actors' path, two
    /// buffers per layer (the affine output starts as the bias rows, the activation overwrites it) instead of the
    /// training forward's four. The same values as [`Net::forward`].
    pub fn output(&self, x: &[f32]) -> Vec<f32> {
        if self.res.is_some() {
            let mut a = Acts::default();
            self.forward(x, &mut a);
            return a.out;
        }
        let rows = x.len() / self.d_in();
        assert_eq!(x.len(), rows * self.d_in(), "Net::output: input shape");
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
            let last = k + 1 == nl;
            if last && self.simnorm.is_none() {
                return y;
            }
            if let Some(g) = l.ln {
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
                match (last, self.act) {
                    (true, _) => simnorm_forward(&mut y, &n, self.simnorm.expect("SimNorm")),
                    (false, Act::Mish) => mish_forward(&mut y, &n),
                    (false, Act::Relu) => {
                        y.iter_mut().zip(&n).for_each(|(v, &m)| *v = m.max(0.0));
                    }
                    (false, Act::Tanh) => {
                        y.iter_mut().zip(&n).for_each(|(v, &m)| *v = tanh(m));
                    }
                }
            } else {
                match (last, self.act) {
                    (true, _) => {
                        let n = y.clone();
                        simnorm_forward(&mut y, &n, self.simnorm.expect("SimNorm"));
                    }
                    (false, Act::Mish) => {
                        let n = y.clone();
                        mish_forward(&mut y, &n);
                    }
                    (false, Act::Relu) => y.iter_mut().for_each(|v| *v = v.max(0.0)),
                    (false, Act::Tanh) => y.iter_mut().for_each(|v| *v = tanh(*v)),
                }
            }
            cur = y;
        }
        cur
    }

    /// Backward of a loss with `dy = dL/d output` through the last [`Net::forward`] of input `x`: adds the parameter
    /// gradients to `grad` (the block's layout; None: input gradient only, no weight products) and returns
    /// `dL/dx` when `want_input`.
    pub fn backward(
        &self,
        x: &[f32],
        acts: &Acts,
        dy: &[f32],
        mut grad: Option<&mut [f32]>,
        want_input: bool,
    ) -> Option<Vec<f32>> {
        if self.res.is_some() {
            return self.backward_res(x, acts, dy, grad, want_input);
        }
        let rows = acts.rows;
        let nl = self.layers.len();
        let mut d = dy.to_vec();
        for k in (0..nl).rev() {
            let l = &self.layers[k];
            let last = k + 1 == nl;
            // d is dL/d(this layer's output); take it back through the activation and the LayerNorm to dL/d(affine
            // output).
            if !(last && self.simnorm.is_none()) {
                let dn = match (last, self.act) {
                    (true, _) => {
                        let mut dn = vec![0.0f32; rows * l.d_out];
                        simnorm_backward(&mut dn, &d, &acts.out, self.simnorm.expect("SimNorm"));
                        dn
                    }
                    (false, Act::Mish) => {
                        let mut dn = vec![0.0f32; rows * l.d_out];
                        mish_backward(&mut dn, &d, &acts.n[k]);
                        dn
                    }
                    (false, Act::Relu) => {
                        for (v, &h) in d.iter_mut().zip(&acts.h[k]) {
                            *v = if h <= 0.0 { 0.0 } else { *v };
                        }
                        d
                    }
                    (false, Act::Tanh) => {
                        for (v, &h) in d.iter_mut().zip(&acts.h[k]) {
                            *v *= 1.0 - h * h;
                        }
                        d
                    }
                };
                d = match l.ln {
                    Some(g) => {
                        let mut dz = vec![0.0f32; rows * l.d_out];
                        let (mut dg, mut db) = (vec![0.0f32; l.d_out], vec![0.0f32; l.d_out]);
                        layernorm_backward(
                            &mut dz,
                            &mut dg,
                            &mut db,
                            &dn,
                            &acts.z[k],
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
                        dz
                    }
                    None => dn,
                };
            }
            if k == 0 && !acts.drop.is_empty() {
                d.iter_mut().zip(&acts.drop).for_each(|(v, m)| *v *= m);
            }
            let input: &[f32] = if k == 0 { x } else { &acts.h[k - 1] };
            let dinp =
                self.affine_back(l, input, &d, rows, grad.as_deref_mut(), k > 0 || want_input);
            match dinp {
                Some(di) if k > 0 => d = di,
                other => return other,
            }
        }
        None
    }

    fn affine(&self, l: &Layer, x: &[f32], rows: usize) -> Vec<f32> {
        let mut y = vec![0.0f32; rows * l.d_out];
        linear_forward(
            &mut y,
            x,
            self.slice(l.w, l.d_in * l.d_out),
            self.slice(l.b, l.d_out),
            l.d_in,
        );
        y
    }

    /// `dL/dx` of an affine layer (and its parameter gradients into `grad` when given).
    fn affine_back(
        &self,
        l: &Layer,
        x: &[f32],
        dz: &[f32],
        rows: usize,
        grad: Option<&mut [f32]>,
        want_input: bool,
    ) -> Option<Vec<f32>> {
        let w = self.slice(l.w, l.d_in * l.d_out);
        let mut dinp = want_input.then(|| vec![0.0f32; rows * l.d_in]);
        match grad {
            Some(g) => {
                let (gw, rest) = g[l.w..].split_at_mut(l.d_in * l.d_out);
                linear_backward(
                    dinp.as_deref_mut(),
                    false,
                    gw,
                    &mut rest[..l.d_out],
                    dz,
                    x,
                    w,
                    l.d_in,
                );
            }
            None => {
                if let Some(di) = dinp.as_deref_mut() {
                    matmul(
                        rows,
                        l.d_in,
                        l.d_out,
                        di,
                        false,
                        dz,
                        (l.d_out, 1),
                        w,
                        (1, l.d_out),
                    );
                }
            }
        }
        dinp
    }

    /// LayerNorm (offset `g`, width `c`) of `x`, with its row statistics.
    fn norm(&self, g: usize, c: usize, x: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (mut n, mut m, mut r) = (
            vec![0.0f32; rows * c],
            vec![0.0f32; rows],
            vec![0.0f32; rows],
        );
        layernorm_forward(
            &mut n,
            &mut m,
            &mut r,
            x,
            self.slice(g, c),
            self.slice(g + c, c),
            c,
            LN_EPS,
        );
        (n, m, r)
    }

    /// The residual network's forward. `acts` keeps per block: z = [h_k, LN(h_k), relu(W1 .)] and the row
    /// statistics, then the final LayerNorm's input and output.
    fn forward_res(&self, x: &[f32], acts: &mut Acts) {
        let r = self.res.as_ref().expect("residual");
        let rows = x.len() / self.d_in();
        assert_eq!(x.len(), rows * self.d_in(), "Net::forward: input shape");
        acts.rows = rows;
        acts.z.clear();
        acts.mean.clear();
        acts.rstd.clear();
        acts.h.clear();
        let mut h = self.affine(&self.layers[0], x, rows);
        for k in 0..r.blocks {
            let (n, m, s) = self.norm(r.ln[k], r.width, &h, rows);
            let mut a = self.affine(&self.layers[1 + 2 * k], &n, rows);
            a.iter_mut().for_each(|v| *v = v.max(0.0));
            let d = self.affine(&self.layers[2 + 2 * k], &a, rows);
            let next: Vec<f32> = h.iter().zip(&d).map(|(x, y)| x + y).collect();
            acts.z.push(h);
            acts.z.push(n);
            acts.h.push(a);
            acts.mean.push(m);
            acts.rstd.push(s);
            h = next;
        }
        let (n, m, s) = self.norm(r.ln[r.blocks], r.width, &h, rows);
        acts.out = self.affine(self.layers.last().expect("output layer"), &n, rows);
        acts.z.push(h);
        acts.z.push(n);
        acts.mean.push(m);
        acts.rstd.push(s);
    }

    fn backward_res(
        &self,
        x: &[f32],
        acts: &Acts,
        dy: &[f32],
        mut grad: Option<&mut [f32]>,
        want_input: bool,
    ) -> Option<Vec<f32>> {
        let r = self.res.as_ref().expect("residual");
        let (rows, c, nb) = (acts.rows, r.width, r.blocks);
        let ln_back = |grad: &mut Option<&mut [f32]>,
                       g: usize,
                       dn: &[f32],
                       x: &[f32],
                       m: &[f32],
                       s: &[f32]| {
            let mut dx = vec![0.0f32; rows * c];
            let (mut dg, mut db) = (vec![0.0f32; c], vec![0.0f32; c]);
            layernorm_backward(&mut dx, &mut dg, &mut db, dn, x, self.slice(g, c), m, s, c);
            if let Some(gr) = grad.as_deref_mut() {
                gr[g..g + c].iter_mut().zip(&dg).for_each(|(a, b)| *a += b);
                gr[g + c..g + 2 * c]
                    .iter_mut()
                    .zip(&db)
                    .for_each(|(a, b)| *a += b);
            }
            dx
        };
        let last = self.layers.last().expect("output layer");
        let dn = self
            .affine_back(
                last,
                &acts.z[2 * nb + 1],
                dy,
                rows,
                grad.as_deref_mut(),
                true,
            )
            .expect("input gradient");
        let mut dh = ln_back(
            &mut grad,
            r.ln[nb],
            &dn,
            &acts.z[2 * nb],
            &acts.mean[nb],
            &acts.rstd[nb],
        );
        for k in (0..nb).rev() {
            let (l1, l2) = (&self.layers[1 + 2 * k], &self.layers[2 + 2 * k]);
            let mut da = self
                .affine_back(l2, &acts.h[k], &dh, rows, grad.as_deref_mut(), true)
                .expect("input gradient");
            for (d, &a) in da.iter_mut().zip(&acts.h[k]) {
                *d = if a <= 0.0 { 0.0 } else { *d };
            }
            let dn = self
                .affine_back(l1, &acts.z[2 * k + 1], &da, rows, grad.as_deref_mut(), true)
                .expect("input gradient");
            let dx = ln_back(
                &mut grad,
                r.ln[k],
                &dn,
                &acts.z[2 * k],
                &acts.mean[k],
                &acts.rstd[k],
            );
            // The skip: the block's input gets the output's gradient as well.
            dh.iter_mut().zip(&dx).for_each(|(a, b)| *a += b);
        }
        self.affine_back(&self.layers[0], x, &dh, rows, grad, want_input)
    }

    /// `self <- (1 - tau) self + tau online` (Polyak averaging of a target network).
    pub fn polyak_from(&mut self, online: &Net, tau: f64) {
        assert!(
            self.layers == online.layers
                && self.res == online.res
                && (self.act, self.simnorm) == (online.act, online.simnorm),
            "polyak: same architecture"
        );
        let t = tau as f32;
        for (a, &b) in self.params.iter_mut().zip(&online.params) {
            *a = (1.0 - t) * *a + t * b;
        }
    }
}

#[cfg(test)]
mod tests;
