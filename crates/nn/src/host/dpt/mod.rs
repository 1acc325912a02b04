//! The DPT's host engine (issue 14): the burn model of [`crate::dpt`] written out by hand, forward and backward, in
//! the layout of llm.c's `train_gpt2.c`: every parameter in one block ([`Layout`] names each tensor by the burn
//! model's module path, so one safetensors file serves both engines), each layer's activations kept in buffers that
//! are sized once per shape and reused ([`Workspace`]), the backward in reverse order accumulating into a gradient
//! block of the same layout.
//!
//! What it computes is the burn model's function; how differs in three ways, each tested against the full
//! computation:
//! - **Packed windows.** Each window's valid tokens are packed together and attention runs within a window, so
//!   padding costs nothing (burn pads every window to the longest and masks the padded keys).
//! - **Only the outputs asked for.** The last layer's queries, attention output, MLP, final LayerNorm and SimNorm run
//!   for the rows a head reads (its keys and values still come from every token): the query token for the
//!   next-state prediction and the newest token for the action head, the masked tokens for masked reconstruction.
//! - **Two threads.** With `threads = 2` the windows are split in two fixed halves, each half's gradient is
//!   computed in its own block and the two are added in a fixed order, so results depend on the thread count,
//!   never on scheduling.
//!
//! Layout: the parameter layout, the packing plan, the layer forward and backward here; `heads` (the loss weights,
//! the training gradients, the heads and the public forward passes), `io` (safetensors, burn and checkpoint
//! conversion).
mod heads;
mod io;

use super::attention::{Shape, attention_backward, attention_forward};
use super::kernels::{add_assign, relu_backward, relu_inplace};
use super::layernorm::{layernorm_backward, layernorm_forward};
use super::linear::{linear_backward, linear_forward};
use super::softmax::{softmax_backward, softmax_forward};
use crate::dpt::{DptConfig, Pooling};
use crate::error::NnError;
pub use heads::LossWeights;

/// Windows per micro-batch of a training update (each lane runs its part of the batch this many windows at a time,
/// accumulating the gradient; a fixed number, so the summation order never depends on the batch split).
const MICRO: usize = 16;

/// burn's LayerNorm epsilon (`LayerNormConfig` and `TransformerEncoderConfig` defaults).
const LN_EPS: f32 = 1e-5;

/// A linear layer's place in the block: weight `[d_in, d_out]` at `w`, bias `[d_out]` right after it.
#[derive(Clone, Copy, Debug)]
pub struct Lin {
    pub w: usize,
    pub d_in: usize,
    pub d_out: usize,
}

impl Lin {
    fn w<'a>(&self, p: &'a [f32]) -> &'a [f32] {
        &p[self.w..self.w + self.d_in * self.d_out]
    }
    fn b<'a>(&self, p: &'a [f32]) -> &'a [f32] {
        let b = self.w + self.d_in * self.d_out;
        &p[b..b + self.d_out]
    }
    /// The weight's and the bias's gradients.
    fn grads<'a>(&self, g: &'a mut [f32]) -> (&'a mut [f32], &'a mut [f32]) {
        let n = self.d_in * self.d_out;
        g[self.w..self.w + n + self.d_out].split_at_mut(n)
    }
    fn forward(&self, p: &[f32], out: &mut [f32], inp: &[f32]) {
        linear_forward(out, inp, self.w(p), self.b(p), self.d_in);
    }
    /// Accumulates the weight and bias gradients; writes (or adds, with `acc`) `dinp` when given.
    fn backward(
        &self,
        p: &[f32],
        g: &mut [f32],
        dinp: Option<&mut [f32]>,
        acc: bool,
        dout: &[f32],
        inp: &[f32],
    ) {
        let (gw, gb) = self.grads(g);
        linear_backward(dinp, acc, gw, gb, dout, inp, self.w(p), self.d_in);
    }
}

/// A LayerNorm's place in the block: gamma `[c]` at `g`, beta `[c]` right after it.
#[derive(Clone, Copy, Debug)]
pub struct Norm {
    pub g: usize,
    pub c: usize,
}

impl Norm {
    fn forward(&self, p: &[f32], out: &mut [f32], mean: &mut [f32], rstd: &mut [f32], inp: &[f32]) {
        let c = self.c;
        layernorm_forward(
            out,
            mean,
            rstd,
            inp,
            &p[self.g..self.g + c],
            &p[self.g + c..self.g + 2 * c],
            c,
            LN_EPS,
        );
    }
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        p: &[f32],
        g: &mut [f32],
        dinp: &mut [f32],
        dout: &[f32],
        inp: &[f32],
        mean: &[f32],
        rstd: &[f32],
    ) {
        let c = self.c;
        let (gg, gb) = g[self.g..self.g + 2 * c].split_at_mut(c);
        layernorm_backward(
            dinp,
            gg,
            gb,
            dout,
            inp,
            &p[self.g..self.g + c],
            mean,
            rstd,
            c,
        );
    }
}

/// One encoder layer: pre-norm attention then pre-norm MLP (burn's `norm_2` before attention, `norm_1` before the
/// MLP when `norm_first`).
#[derive(Clone, Copy, Debug)]
pub struct LayerIdx {
    pub attn_norm: Norm,
    pub q: Lin,
    pub k: Lin,
    pub v: Lin,
    pub o: Lin,
    pub mlp_norm: Norm,
    pub fc1: Lin,
    pub fc2: Lin,
}

/// Every tensor of the DPT in the block, in burn's module order (so optimiser moments exported per tensor line up
/// with [`crate::optim::BurnAdam::export`]'s), under burn's module paths.
#[derive(Clone, Debug)]
pub struct Layout {
    /// (safetensors name, shape, offset) in block order.
    pub tensors: Vec<(String, Vec<usize>, usize)>,
    pub size: usize,
    pub state_embed: Lin,
    pub action_embed: Lin,
    pub mask_token: usize,
    pub layers: Vec<LayerIdx>,
    pub norm: Norm,
    pub recon_state: Lin,
    pub recon_action: Lin,
    pub head_hidden: Lin,
    pub head_out: Lin,
}

impl Layout {
    /// (offset, length) of every tensor in block order.
    pub fn ranges(&self) -> Vec<(usize, usize)> {
        self.tensors
            .iter()
            .map(|(_, s, o)| (*o, s.iter().product()))
            .collect()
    }

    pub fn new(cfg: &DptConfig) -> Self {
        let mut tensors = Vec::new();
        let mut size = 0usize;
        let mut push = |name: String, shape: Vec<usize>| -> usize {
            let off = size;
            size += shape.iter().product::<usize>();
            tensors.push((name, shape, off));
            off
        };
        let lin = |push: &mut dyn FnMut(String, Vec<usize>) -> usize,
                   name: &str,
                   d_in: usize,
                   d_out: usize| {
            let w = push(format!("{name}.weight"), vec![d_in, d_out]);
            push(format!("{name}.bias"), vec![d_out]);
            Lin { w, d_in, d_out }
        };
        let norm = |push: &mut dyn FnMut(String, Vec<usize>) -> usize, name: &str, c: usize| {
            let g = push(format!("{name}.gamma"), vec![c]);
            push(format!("{name}.beta"), vec![c]);
            Norm { g, c }
        };
        let (d, f) = (cfg.d_model, cfg.d_model * cfg.mlp_ratio);
        let state_embed = lin(&mut push, "backbone.state_embed", cfg.obs_dim, d);
        let action_embed = lin(&mut push, "backbone.action_embed", cfg.act_dim, d);
        let mask_token = push("backbone.mask_token".into(), vec![d]);
        let mut layers = Vec::new();
        for i in 0..cfg.layers {
            let p = format!("backbone.encoder.layers.{i}");
            let q = lin(&mut push, &format!("{p}.mha.query"), d, d);
            let k = lin(&mut push, &format!("{p}.mha.key"), d, d);
            let v = lin(&mut push, &format!("{p}.mha.value"), d, d);
            let o = lin(&mut push, &format!("{p}.mha.output"), d, d);
            let fc1 = lin(&mut push, &format!("{p}.pwff.linear_inner"), d, f);
            let fc2 = lin(&mut push, &format!("{p}.pwff.linear_outer"), f, d);
            let mlp_norm = norm(&mut push, &format!("{p}.norm_1"), d);
            let attn_norm = norm(&mut push, &format!("{p}.norm_2"), d);
            layers.push(LayerIdx {
                attn_norm,
                q,
                k,
                v,
                o,
                mlp_norm,
                fc1,
                fc2,
            });
        }
        let fnorm = norm(&mut push, "backbone.norm", d);
        let recon_state = lin(&mut push, "recon.state", d, cfg.obs_dim);
        let recon_action = lin(&mut push, "recon.action", d, cfg.act_dim);
        let head_hidden = lin(&mut push, "action_head.hidden", d, cfg.action_hidden);
        let head_out = lin(&mut push, "action_head.out", cfg.action_hidden, cfg.act_dim);
        Self {
            tensors,
            size,
            state_embed,
            action_embed,
            mask_token,
            layers,
            norm: fnorm,
            recon_state,
            recon_action,
            head_hidden,
            head_out,
        }
    }
}

/// Where a packed token comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Src {
    /// The state embedding of packed step row `r`.
    State(usize),
    /// The action embedding of packed step row `r`.
    Action(usize),
    /// The mask token (a masked token or the next-state query).
    Mask,
}

/// The packed geometry of one pass over a chunk of windows.
#[derive(Default, Debug)]
struct Plan {
    /// Per window: first packed token row, token count, first packed step row.
    row0: Vec<usize>,
    n: Vec<usize>,
    step0: Vec<usize>,
    rows: usize,
    steps: usize,
    src: Vec<Src>,
    /// Distance of each packed token from its window's newest token (the positional encoding's index).
    dist: Vec<usize>,
    /// The rows the heads read (packed token rows, grouped by window in order), and per window where its own start
    /// in `sel` (length windows + 1). `None`: every row.
    sel: Option<Vec<usize>>,
    sel0: Vec<usize>,
}

impl Plan {
    fn windows(&self) -> usize {
        self.n.len()
    }
    fn out_rows(&self) -> usize {
        self.sel.as_ref().map_or(self.rows, Vec::len)
    }
    /// Window `b`'s attention in a layer: (its first query row in the layer's query buffer, its first key row, the
    /// shape). Queries are the window's kept rows in the last layer, all its rows before.
    fn attention(&self, b: usize, last: bool, heads: usize, dh: usize) -> (usize, usize, Shape) {
        let (k0, n) = (self.row0[b], self.n[b]);
        let (q0, rq) = if last { self.out_range(b) } else { (k0, n) };
        (q0, k0, Shape { rq, n, heads, dh })
    }

    /// Window `b`'s query rows in the last layer's compact output (its own rows when every row is kept).
    fn out_range(&self, b: usize) -> (usize, usize) {
        match &self.sel {
            Some(_) => (self.sel0[b], self.sel0[b + 1] - self.sel0[b]),
            None => (self.row0[b], self.n[b]),
        }
    }
}

/// One layer's activations (the last layer's `q`, `ctx`, `mid`, `ln2`, `a1` hold only the selected rows).
#[derive(Default, Debug)]
struct LayerActs {
    x: Vec<f32>,
    ln1: Vec<f32>,
    ln1_mean: Vec<f32>,
    ln1_rstd: Vec<f32>,
    /// The selected rows of `ln1` (the last layer's query input).
    ln1_sel: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    probs: Vec<f32>,
    ctx: Vec<f32>,
    mid: Vec<f32>,
    ln2: Vec<f32>,
    ln2_mean: Vec<f32>,
    ln2_rstd: Vec<f32>,
    a1: Vec<f32>,
}

/// Buffers of one thread: its plan, inputs, activations, backward scratch and gradient block.
#[derive(Default, Debug)]
struct Lane {
    plan: Plan,
    states: Vec<f32>,
    actions: Vec<f32>,
    es: Vec<f32>,
    ea: Vec<f32>,
    layers: Vec<LayerActs>,
    /// The last layer's output (selected rows), the final LayerNorm's, and the backbone's output `y`.
    out: Vec<f32>,
    lnf: Vec<f32>,
    lnf_mean: Vec<f32>,
    lnf_rstd: Vec<f32>,
    y: Vec<f32>,
    // Heads.
    hs: Vec<f32>,
    ha: Vec<f32>,
    ps: Vec<f32>,
    pa: Vec<f32>,
    /// Recon head rows: (compact output row, packed step row) of each masked state / action token.
    at_s: Vec<(usize, usize)>,
    at_a: Vec<(usize, usize)>,
    loss: LossParts,
    // Backward.
    dy: Vec<f32>,
    dx: Vec<f32>,
    dx2: Vec<f32>,
    dmid: Vec<f32>,
    dln2: Vec<f32>,
    da1: Vec<f32>,
    dctx: Vec<f32>,
    dq: Vec<f32>,
    dk: Vec<f32>,
    dv: Vec<f32>,
    dln1: Vec<f32>,
    dln1_sel: Vec<f32>,
    scratch: Vec<f32>,
    des: Vec<f32>,
    dea: Vec<f32>,
    dh: Vec<f32>,
    dp: Vec<f32>,
    grad: Vec<f32>,
}

/// Sizes `v` to `n` values (reusing its allocation); the values are not cleared.
fn fit(v: &mut Vec<f32>, n: usize) {
    if v.len() != n {
        v.resize(n, 0.0);
    }
}

/// Sizes `v` to `n` zeros.
fn zeros(v: &mut Vec<f32>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

/// Every buffer the engine uses, reused across calls: one lane per thread, the summed gradient and the positional
/// table.
#[derive(Debug)]
pub struct Workspace {
    lanes: Vec<Lane>,
    /// The gradient of the last [`HostDpt::training_grads`] or backward, in the block's layout.
    pub grad: Vec<f32>,
    pe: Vec<f32>,
}

impl Workspace {
    /// `threads`: 1 or more (the batch is split in that many fixed parts).
    pub fn new(threads: usize) -> Self {
        Self {
            lanes: (0..threads.max(1)).map(|_| Lane::default()).collect(),
            grad: Vec::new(),
            pe: Vec::new(),
        }
    }

    /// The sinusoidal table of [`crate::positional::sinusoidal_from_end`], row p = distance p, grown to `rows`.
    fn ensure_pe(&mut self, rows: usize, d: usize) {
        if self.pe.len() >= rows * d {
            return;
        }
        self.pe = vec![0.0; rows * d];
        for (p, row) in self.pe.chunks_exact_mut(d).enumerate() {
            crate::positional::sinusoidal_row(p, row);
        }
    }
}

/// A batch of windows in [`crate::WindowBatch`]'s padded layout: `[B, L, ...]` row-major, padding first.
#[derive(Clone, Copy, Debug)]
pub struct Windows<'a> {
    pub len: usize,
    pub states: &'a [f32],
    pub actions: &'a [f32],
    /// Real steps per window (`B` entries).
    pub valid: &'a [usize],
    /// `[B, 2L]`, true = the token is replaced by the mask token.
    pub mask: Option<&'a [bool]>,
}

impl<'a> Windows<'a> {
    pub fn of(b: &'a crate::WindowBatch, mask: Option<&'a [bool]>) -> Self {
        Self {
            len: b.len,
            states: &b.states,
            actions: &b.actions,
            valid: &b.valid,
            mask,
        }
    }
    fn batch(&self) -> usize {
        self.valid.len()
    }
}

/// What the last layer keeps.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Keep {
    All,
    /// The newest token of each window (the query, or the action head's `Last` pooling).
    Newest,
    /// The masked tokens.
    Masked,
    /// The two newest tokens of each window (the current state's and the masked action's).
    NewestPair,
    /// The second newest token of each window (the current state's, for [`Pooling::State`]).
    SecondNewest,
}

/// The DPT on the host: its configuration, its layout and its parameter block.
#[derive(Clone, Debug)]
pub struct HostDpt {
    pub cfg: DptConfig,
    pub layout: Layout,
    pub params: Vec<f32>,
}

/// The loss of one training batch and what it is made of.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossParts {
    /// The masked-reconstruction loss (weighted state + action parts).
    pub recon: f64,
    /// The mean over windows of the next-state query's squared error (summed over dimensions).
    pub next_state: f64,
}

impl HostDpt {
    /// A block of zeros in `cfg`'s layout (fill `params` before use). Refuses a configuration the engine cannot
    /// run: an invalid one, or dropout, which it does not implement.
    pub fn new(cfg: &DptConfig) -> Result<Self, NnError> {
        cfg.validate()?;
        if cfg.dropout != 0.0 {
            return Err(NnError::Config(format!(
                "the host DPT engine has no dropout (model.dropout = {}): set it to 0 or use engine = \"burn\"",
                cfg.dropout
            )));
        }
        let layout = Layout::new(cfg);
        Ok(Self {
            cfg: cfg.clone(),
            params: vec![0.0; layout.size],
            layout,
        })
    }

    /// Splits `[0, b)` in `threads` contiguous parts.
    fn chunks(b: usize, threads: usize) -> Vec<(usize, usize)> {
        let per = b.div_ceil(threads.max(1)).max(1);
        (0..threads)
            .map(|t| ((t * per).min(b), ((t + 1) * per).min(b)))
            .filter(|(s, e)| e > s)
            .collect()
    }

    /// Runs `f(lane, first window, end)` for each thread's part of `b` windows, on scoped threads when there are two
    /// or more parts.
    fn each_lane<F>(lanes: &mut [Lane], b: usize, f: F) -> usize
    where
        F: Fn(&mut Lane, usize, usize) + Sync,
    {
        let parts = Self::chunks(b, lanes.len());
        if parts.len() <= 1 {
            for (lane, &(s, e)) in lanes.iter_mut().zip(&parts) {
                f(lane, s, e);
            }
            return parts.len();
        }
        std::thread::scope(|scope| {
            let f = &f;
            let mut lanes = lanes.iter_mut();
            let first = lanes.next().expect("a lane");
            let handles: Vec<_> = lanes
                .zip(&parts[1..])
                .map(|(lane, &(s, e))| scope.spawn(move || f(lane, s, e)))
                .collect();
            f(first, parts[0].0, parts[0].1);
            for h in handles {
                h.join().expect("host DPT worker panicked");
            }
        });
        parts.len()
    }

    /// Builds lane's plan and packed inputs for windows `[w0, w1)` of `win`, with the query token appended when
    /// `query`.
    fn plan(&self, lane: &mut Lane, win: &Windows, w0: usize, w1: usize, query: bool, keep: Keep) {
        let (ds, da, l) = (self.cfg.obs_dim, self.cfg.act_dim, win.len);
        let p = &mut lane.plan;
        p.row0.clear();
        p.n.clear();
        p.step0.clear();
        p.src.clear();
        p.dist.clear();
        p.sel0.clear();
        let mut sel = match keep {
            Keep::All => None,
            _ => Some(p.sel.take().unwrap_or_default()),
        };
        if let Some(s) = sel.as_mut() {
            s.clear();
        }
        let (mut rows, mut steps) = (0usize, 0usize);
        lane.states.clear();
        lane.actions.clear();
        for b in w0..w1 {
            let v = win.valid[b];
            assert!(
                v >= 1 && v <= l,
                "host DPT: window {b} has {v} valid steps of {l}"
            );
            let n = 2 * v + usize::from(query);
            p.row0.push(rows);
            p.n.push(n);
            p.step0.push(steps);
            p.sel0.push(sel.as_ref().map_or(0, Vec::len));
            let first = l - v;
            for i in 0..v {
                let step = b * l + first + i;
                lane.states
                    .extend_from_slice(&win.states[step * ds..(step + 1) * ds]);
                lane.actions
                    .extend_from_slice(&win.actions[step * da..(step + 1) * da]);
                for (j, src) in [(0, Src::State(steps + i)), (1, Src::Action(steps + i))] {
                    let masked = win.mask.is_some_and(|m| m[b * 2 * l + 2 * (first + i) + j]);
                    p.src.push(if masked { Src::Mask } else { src });
                    if keep == Keep::Masked && masked {
                        sel.as_mut().unwrap().push(rows + 2 * i + j);
                    }
                }
            }
            if query {
                p.src.push(Src::Mask);
            }
            p.dist.extend((0..n).rev());
            if keep == Keep::Newest {
                sel.as_mut().unwrap().push(rows + n - 1);
            }
            if keep == Keep::SecondNewest {
                sel.as_mut().unwrap().push(rows + n.max(2) - 2);
            }
            if keep == Keep::NewestPair {
                let s = sel.as_mut().unwrap();
                s.push(rows + n.max(2) - 2);
                s.push(rows + n - 1);
            }
            rows += n;
            steps += v;
        }
        p.sel0.push(sel.as_ref().map_or(0, Vec::len));
        p.sel = sel;
        p.rows = rows;
        p.steps = steps;
    }

    /// The backbone's forward over lane's plan (positional table `pe`), leaving `lane.y` (`[out rows, d]`).
    fn forward(&self, lane: &mut Lane, pe: &[f32]) {
        let (cfg, lay, p) = (&self.cfg, &self.layout, &self.params);
        let (d, f) = (cfg.d_model, cfg.d_model * cfg.mlp_ratio);
        let (n_rows, n_steps) = (lane.plan.rows, lane.plan.steps);
        let r_out = lane.plan.out_rows();
        fit(&mut lane.es, n_steps * d);
        fit(&mut lane.ea, n_steps * d);
        lay.state_embed.forward(p, &mut lane.es, &lane.states);
        lay.action_embed.forward(p, &mut lane.ea, &lane.actions);
        if lane.layers.len() != lay.layers.len() {
            lane.layers = (0..lay.layers.len())
                .map(|_| LayerActs::default())
                .collect();
        }
        {
            let x = &mut lane.layers[0].x;
            fit(x, n_rows * d);
            let token = &p[lay.mask_token..lay.mask_token + d];
            for (r, (src, &dist)) in lane.plan.src.iter().zip(&lane.plan.dist).enumerate() {
                let from = match *src {
                    Src::State(s) => &lane.es[s * d..(s + 1) * d],
                    Src::Action(s) => &lane.ea[s * d..(s + 1) * d],
                    Src::Mask => token,
                };
                for ((o, &a), &e) in x[r * d..(r + 1) * d]
                    .iter_mut()
                    .zip(from)
                    .zip(&pe[dist * d..(dist + 1) * d])
                {
                    *o = a + e;
                }
            }
        }
        let n_layers = lay.layers.len();
        for li in 0..n_layers {
            let last = li + 1 == n_layers;
            let idx = lay.layers[li];
            let rq = if last { r_out } else { n_rows };
            let (done, rest) = lane.layers.split_at_mut(li + 1);
            let a = &mut done[li];
            fit(&mut a.ln1, n_rows * d);
            fit(&mut a.ln1_mean, n_rows);
            fit(&mut a.ln1_rstd, n_rows);
            idx.attn_norm
                .forward(p, &mut a.ln1, &mut a.ln1_mean, &mut a.ln1_rstd, &a.x);
            fit(&mut a.k, n_rows * d);
            fit(&mut a.v, n_rows * d);
            idx.k.forward(p, &mut a.k, &a.ln1);
            idx.v.forward(p, &mut a.v, &a.ln1);
            fit(&mut a.q, rq * d);
            let sel = if last { lane.plan.sel.as_deref() } else { None };
            match sel {
                Some(rows) => {
                    fit(&mut a.ln1_sel, rq * d);
                    for (i, &r) in rows.iter().enumerate() {
                        a.ln1_sel[i * d..(i + 1) * d].copy_from_slice(&a.ln1[r * d..(r + 1) * d]);
                    }
                    idx.q.forward(p, &mut a.q, &a.ln1_sel);
                }
                None => idx.q.forward(p, &mut a.q, &a.ln1),
            }
            // Attention, window by window.
            let dh = d / cfg.heads;
            let shapes: usize = (0..lane.plan.windows())
                .map(|b| lane.plan.attention(b, last, cfg.heads, dh).2.probs())
                .sum();
            fit(&mut a.probs, shapes);
            fit(&mut a.ctx, rq * d);
            let mut po = 0;
            for b in 0..lane.plan.windows() {
                let (q0, k0, s) = lane.plan.attention(b, last, cfg.heads, dh);
                let (rb, n) = (s.rq, s.n);
                attention_forward(
                    &mut a.ctx[q0 * d..(q0 + rb) * d],
                    &mut a.probs[po..po + s.probs()],
                    &a.q[q0 * d..(q0 + rb) * d],
                    &a.k[k0 * d..(k0 + n) * d],
                    &a.v[k0 * d..(k0 + n) * d],
                    s,
                );
                po += s.probs();
            }
            fit(&mut a.mid, rq * d);
            idx.o.forward(p, &mut a.mid, &a.ctx);
            match sel {
                Some(rows) => {
                    for (i, &r) in rows.iter().enumerate() {
                        add_assign(&mut a.mid[i * d..(i + 1) * d], &a.x[r * d..(r + 1) * d]);
                    }
                }
                None => add_assign(&mut a.mid, &a.x),
            }
            fit(&mut a.ln2, rq * d);
            fit(&mut a.ln2_mean, rq);
            fit(&mut a.ln2_rstd, rq);
            idx.mlp_norm
                .forward(p, &mut a.ln2, &mut a.ln2_mean, &mut a.ln2_rstd, &a.mid);
            fit(&mut a.a1, rq * f);
            idx.fc1.forward(p, &mut a.a1, &a.ln2);
            relu_inplace(&mut a.a1);
            let out = if last { &mut lane.out } else { &mut rest[0].x };
            fit(out, rq * d);
            idx.fc2.forward(p, out, &a.a1);
            add_assign(out, &a.mid);
        }
        fit(&mut lane.lnf, r_out * d);
        fit(&mut lane.lnf_mean, r_out);
        fit(&mut lane.lnf_rstd, r_out);
        lay.norm.forward(
            p,
            &mut lane.lnf,
            &mut lane.lnf_mean,
            &mut lane.lnf_rstd,
            &lane.out,
        );
        fit(&mut lane.y, r_out * d);
        if cfg.simnorm {
            softmax_forward(&mut lane.y, &lane.lnf, cfg.simnorm_group);
        } else {
            lane.y.copy_from_slice(&lane.lnf);
        }
    }

    /// The backbone's backward from `lane.dy` (`[out rows, d]`), accumulating every parameter's gradient into
    /// `lane.grad`.
    fn backward(&self, lane: &mut Lane) {
        let (cfg, lay, p) = (&self.cfg, &self.layout, &self.params);
        let (d, f) = (cfg.d_model, cfg.d_model * cfg.mlp_ratio);
        let (n_rows, n_steps) = (lane.plan.rows, lane.plan.steps);
        let r_out = lane.plan.out_rows();
        let g = &mut lane.grad;
        // SimNorm, then the final LayerNorm: dx = d(last layer's output).
        zeros(&mut lane.dx, r_out * d);
        let dlnf = if cfg.simnorm {
            zeros(&mut lane.dln1, r_out * d);
            softmax_backward(&mut lane.dln1, &lane.dy, &lane.y, cfg.simnorm_group);
            &lane.dln1
        } else {
            &lane.dy
        };
        lay.norm.backward(
            p,
            g,
            &mut lane.dx,
            dlnf,
            &lane.out,
            &lane.lnf_mean,
            &lane.lnf_rstd,
        );
        for li in (0..lay.layers.len()).rev() {
            let last = li + 1 == lay.layers.len();
            let idx = lay.layers[li];
            let a = &lane.layers[li];
            let rq = if last { r_out } else { n_rows };
            let sel = if last { lane.plan.sel.as_deref() } else { None };
            // MLP: out = mid + fc2(relu(fc1(ln2(mid)))).
            lane.dmid.clear();
            lane.dmid.extend_from_slice(&lane.dx);
            fit(&mut lane.da1, rq * f);
            idx.fc2
                .backward(p, g, Some(&mut lane.da1), false, &lane.dx, &a.a1);
            relu_backward(&mut lane.da1, &a.a1);
            fit(&mut lane.dln2, rq * d);
            idx.fc1
                .backward(p, g, Some(&mut lane.dln2), false, &lane.da1, &a.ln2);
            idx.mlp_norm.backward(
                p,
                g,
                &mut lane.dmid,
                &lane.dln2,
                &a.mid,
                &a.ln2_mean,
                &a.ln2_rstd,
            );
            // Attention: mid = x + o(attention(q, k, v)).
            fit(&mut lane.dctx, rq * d);
            idx.o
                .backward(p, g, Some(&mut lane.dctx), false, &lane.dmid, &a.ctx);
            fit(&mut lane.dq, rq * d);
            fit(&mut lane.dk, n_rows * d);
            fit(&mut lane.dv, n_rows * d);
            let mut po = 0;
            for b in 0..lane.plan.windows() {
                let (q0, k0, s) = lane.plan.attention(b, last, cfg.heads, d / cfg.heads);
                let (rb, n) = (s.rq, s.n);
                if lane.scratch.len() < rb * n {
                    fit(&mut lane.scratch, rb * n);
                }
                attention_backward(
                    &mut lane.dq[q0 * d..(q0 + rb) * d],
                    &mut lane.dk[k0 * d..(k0 + n) * d],
                    &mut lane.dv[k0 * d..(k0 + n) * d],
                    &mut lane.scratch,
                    &lane.dctx[q0 * d..(q0 + rb) * d],
                    &a.probs[po..po + s.probs()],
                    &a.q[q0 * d..(q0 + rb) * d],
                    &a.k[k0 * d..(k0 + n) * d],
                    &a.v[k0 * d..(k0 + n) * d],
                    s,
                );
                po += s.probs();
            }
            fit(&mut lane.dln1, n_rows * d);
            idx.k
                .backward(p, g, Some(&mut lane.dln1), false, &lane.dk, &a.ln1);
            idx.v
                .backward(p, g, Some(&mut lane.dln1), true, &lane.dv, &a.ln1);
            // The residual stream's gradient at this layer's input: dmid (on the selected rows) + d ln1.
            zeros(&mut lane.dx2, n_rows * d);
            match sel {
                Some(rows) => {
                    fit(&mut lane.dln1_sel, rq * d);
                    idx.q
                        .backward(p, g, Some(&mut lane.dln1_sel), false, &lane.dq, &a.ln1_sel);
                    for (i, &r) in rows.iter().enumerate() {
                        let (from, to) = (i * d..(i + 1) * d, r * d..(r + 1) * d);
                        add_assign(&mut lane.dx2[to.clone()], &lane.dmid[from.clone()]);
                        add_assign(&mut lane.dln1[to], &lane.dln1_sel[from]);
                    }
                }
                None => {
                    idx.q
                        .backward(p, g, Some(&mut lane.dln1), true, &lane.dq, &a.ln1);
                    lane.dx2.copy_from_slice(&lane.dmid);
                }
            }
            idx.attn_norm.backward(
                p,
                g,
                &mut lane.dx2,
                &lane.dln1,
                &a.x,
                &a.ln1_mean,
                &a.ln1_rstd,
            );
            std::mem::swap(&mut lane.dx, &mut lane.dx2);
        }
        // Embeddings and the mask token.
        zeros(&mut lane.des, n_steps * d);
        zeros(&mut lane.dea, n_steps * d);
        let mt = lay.mask_token;
        for (r, src) in lane.plan.src.iter().enumerate() {
            let row = &lane.dx[r * d..(r + 1) * d];
            let to = match *src {
                Src::State(s) => &mut lane.des[s * d..(s + 1) * d],
                Src::Action(s) => &mut lane.dea[s * d..(s + 1) * d],
                Src::Mask => &mut g[mt..mt + d],
            };
            add_assign(to, row);
        }
        lay.state_embed
            .backward(p, g, None, false, &lane.des, &lane.states);
        lay.action_embed
            .backward(p, g, None, false, &lane.dea, &lane.actions);
    }
}
