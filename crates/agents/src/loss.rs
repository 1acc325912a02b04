//! PPO's loss (SB3's, with the method's terms): the clipped surrogate, the value loss with optional clipping, the
//! entropy bonus (spec 4.2), the smoothness penalty on consecutive action means (spec 4.2) and the tanh soft-clipped
//! log-std (spec 4.5), written once, on the host, as a function of the networks' outputs ([`Ctx`]; [`output_loss`]
//! for a whole minibatch): its statistics and its gradients with respect to the action means, the values, the
//! successors' means and the raw log-std. Both engines differentiate only their networks: the host engine by hand
//! (`crate::ppo_host`), the tensor engine by burn's autodiff of a surrogate, the outputs times their constant
//! gradients (`Ppo::iterate`). [`Minibatch`] is what one minibatch brings from the rollout. The loss as a burn graph
//! (`tests::tensor_loss`) is the tests' oracle for the hand-derived gradients.
//!
//! Until issue 41's item 5 the tensor engine had a loss of its own (that graph, in another summation order): runs
//! made with `ppo.engine = "tensor"` before it reproduce at the revision they record, not after.
use crate::burn_nets::ActorCritic;
use crate::policy::{Clip, LogStdBounds, host, tensor1, tensor2};
use burn::tensor::{Device, Tensor};

const LOG_2PI: f32 = 1.837_877_1;

/// What one minibatch needs from the rollout (row-major, `m` rows).
pub struct Minibatch<'a> {
    pub obs: &'a [f32],
    pub actions: &'a [f32],
    pub old_logp: &'a [f32],
    /// Advantages, already normalised if they are to be.
    pub adv: &'a [f32],
    pub old_values: &'a [f32],
    pub returns: &'a [f32],
    /// For the host engine's smoothness term: (row k of this minibatch, observation of the step after it in its
    /// episode). The tensor engine passes its successors' means to [`output_loss`] instead.
    pub successors: &'a [(usize, Vec<f32>)],
}

/// The loss's coefficients, as `[ppo]` gives them.
#[derive(Clone, Copy, Debug)]
pub struct LossCoefs {
    pub clip_range: f64,
    pub clip_range_vf: Option<f64>,
    pub vf_coef: f64,
    pub ent_coef: f64,
    pub smooth_coef: f64,
    pub bounds: Option<LogStdBounds>,
}

impl LossCoefs {
    pub fn of(p: &crate::config::PpoConfig) -> Self {
        Self {
            clip_range: p.clip_range,
            clip_range_vf: p.clip_range_vf,
            vf_coef: p.vf_coef,
            ent_coef: p.ent_coef,
            smooth_coef: p.smooth_coef,
            bounds: p.log_std_bounds,
        }
    }
}

/// The minibatch's statistics in the order the engines report them: policy loss, value loss, entropy loss (-H),
/// smoothness, approx KL, clip fraction.
pub type LossStats = [f32; 6];

/// The log-std in use: the raw parameter clipped into `bounds` (soft, spec 4.5; or the hard clamp), or as it is.
pub fn log_std(model: &ActorCritic, bounds: Option<LogStdBounds>) -> Tensor<1> {
    let raw = model.log_std.val();
    match bounds {
        Some(b) => b.apply_tensor(raw),
        None => raw,
    }
}

/// [`LossCoefs`] in the f32 the loss computes in.
#[derive(Clone, Copy, Debug)]
struct Coefs32 {
    clip_range: f32,
    clip_range_vf: Option<f32>,
    vf_coef: f32,
    ent_coef: f32,
    smooth_coef: f32,
    bounds: Option<LogStdBounds>,
}

impl Coefs32 {
    fn of(c: &LossCoefs) -> Self {
        Self {
            clip_range: c.clip_range as f32,
            clip_range_vf: c.clip_range_vf.map(|v| v as f32),
            vf_coef: c.vf_coef as f32,
            ent_coef: c.ent_coef as f32,
            smooth_coef: c.smooth_coef as f32,
            bounds: c.bounds,
        }
    }
}

/// What every part of a minibatch's loss reads: the minibatch, the coefficients, the log-std in use.
pub struct Ctx<'a> {
    mb: &'a Minibatch<'a>,
    c: Coefs32,
    /// The log-std in use (after the clip) and its exponential's inverse.
    ls: Vec<f32>,
    inv_std: Vec<f32>,
    /// Rows of the whole minibatch, and smoothness pairs in it (0 when the term is off).
    m: usize,
    pairs: usize,
}

/// One part's sums (policy objective, squared value error, smoothness, KL, clipped count) and the loss's gradients
/// with respect to its rows' outputs: the log-std in use (without the entropy term), the means, the values, and the
/// successors' means (in the order of the pairs given).
pub struct RowsLoss {
    pub sums: [f64; 5],
    pub dls: Vec<f32>,
    pub dmu: Vec<f32>,
    pub dv: Vec<f32>,
    pub dnext: Vec<f32>,
}

impl<'a> Ctx<'a> {
    /// The loss's context on minibatch `mb` with raw log-std `raw_log_std` and `pairs` smoothness pairs.
    pub fn new(mb: &'a Minibatch<'a>, c: &LossCoefs, raw_log_std: &[f32], pairs: usize) -> Self {
        let c = Coefs32::of(c);
        let ls: Vec<f32> = raw_log_std
            .iter()
            .map(|&x| match c.bounds {
                Some(b) if b.clip == Clip::Hard => x.clamp(b.min as f32, b.max as f32),
                Some(b) => (x.tanh() + 1.0) * (0.5 * (b.max - b.min)) as f32 + b.min as f32,
                None => x,
            })
            .collect();
        Self {
            mb,
            inv_std: ls.iter().map(|&l| (-l).exp()).collect(),
            ls,
            m: mb.old_logp.len(),
            pairs: if c.smooth_coef > 0.0 { pairs } else { 0 },
            c,
        }
    }

    /// Whether the smoothness term has pairs to sum.
    pub fn has_pairs(&self) -> bool {
        self.pairs > 0
    }

    /// The loss's sums and output gradients over minibatch rows `rows` (means scaled by the whole minibatch's size),
    /// given their means `mu` and values `v`, and the successors' means `next` of the pairs whose minibatch rows are
    /// `succ_k` (each in `rows`).
    pub fn rows(
        &self,
        rows: std::ops::Range<usize>,
        mu: &[f32],
        v: &[f32],
        succ_k: &[usize],
        next: &[f32],
    ) -> RowsLoss {
        let (mb, c, ls, inv_std) = (self.mb, &self.c, &self.ls, &self.inv_std);
        let da = ls.len();
        let (r0, m) = (rows.start, rows.len());
        let mf = self.m as f32;
        let mut dmu = vec![0.0f32; m * da];
        let mut dls = vec![0.0f32; da];
        let mut sums = [0.0f64; 5];
        let (lo, hi) = (1.0 - c.clip_range, 1.0 + c.clip_range);
        let mut z = vec![0.0f32; da];
        for i in 0..m {
            let g = r0 + i;
            for j in 0..da {
                z[j] = (mb.actions[g * da + j] - mu[i * da + j]) * inv_std[j];
            }
            let logp: f32 = z
                .iter()
                .zip(ls)
                .map(|(z, l)| -0.5 * z * z - l - 0.5 * LOG_2PI)
                .sum();
            let log_ratio = logp - mb.old_logp[g];
            let ratio = log_ratio.exp();
            let a = mb.adv[g];
            let (s1, s2) = (ratio * a, ratio.clamp(lo, hi) * a);
            sums[0] += s1.min(s2) as f64;
            sums[3] += ((ratio - 1.0) - log_ratio) as f64;
            if (ratio - 1.0).abs() > c.clip_range {
                sums[4] += 1.0;
            }
            // Where the clipped term is the smaller one the ratio lies outside the clip range: no gradient.
            let g_logp = if s1 <= s2 { -a * ratio / mf } else { 0.0 };
            if g_logp != 0.0 {
                for j in 0..da {
                    dmu[i * da + j] = g_logp * z[j] * inv_std[j];
                    dls[j] += g_logp * (z[j] * z[j] - 1.0);
                }
            }
        }
        let mut dv = vec![0.0f32; m];
        for i in 0..m {
            let g = r0 + i;
            let (vi, old) = (v[i], mb.old_values[g]);
            let (vp, pass) = match c.clip_range_vf {
                Some(r) => {
                    let d = vi - old;
                    (old + d.clamp(-r, r), (-r..=r).contains(&d))
                }
                None => (vi, true),
            };
            let e = mb.returns[g] - vp;
            sums[1] += (e * e) as f64;
            if pass {
                dv[i] = -2.0 * e / mf * c.vf_coef;
            }
        }
        let mut dnext = Vec::new();
        if self.pairs > 0 && !succ_k.is_empty() {
            dnext = vec![0.0f32; succ_k.len() * da];
            let scale = 2.0 * c.smooth_coef / self.pairs as f32;
            for (q, &k) in succ_k.iter().enumerate() {
                let k = k - r0;
                let mut s = 0.0f32;
                for j in 0..da {
                    let d = next[q * da + j] - mu[k * da + j];
                    s += d * d;
                    dnext[q * da + j] = scale * d;
                    dmu[k * da + j] -= scale * d;
                }
                sums[2] += s as f64;
            }
        }
        RowsLoss {
            sums,
            dls,
            dmu,
            dv,
            dnext,
        }
    }

    /// The statistics and the raw log-std's gradient (the entropy term added, carried through the clip) from the
    /// parts' summed `sums` and `dls`.
    pub fn finish(
        &self,
        raw_log_std: &[f32],
        sums: [f64; 5],
        dls: Vec<f32>,
    ) -> (LossStats, Vec<f32>) {
        let c = &self.c;
        let mut dls = dls;
        let entropy: f32 = self.ls.iter().map(|l| l + 0.5 * (1.0 + LOG_2PI)).sum();
        dls.iter_mut().for_each(|d| *d -= c.ent_coef);
        let dlog_std: Vec<f32> = match c.bounds {
            Some(b) if b.clip == Clip::Hard => raw_log_std
                .iter()
                .zip(&dls)
                .map(|(&x, &d)| {
                    if x >= b.min as f32 && x <= b.max as f32 {
                        d
                    } else {
                        0.0
                    }
                })
                .collect(),
            Some(b) => raw_log_std
                .iter()
                .zip(&dls)
                .map(|(&x, &d)| {
                    let t = x.tanh();
                    d * (0.5 * (b.max - b.min)) as f32 * (1.0 - t * t)
                })
                .collect(),
            None => dls,
        };
        let [policy, value, smooth, kl, clipped] = sums;
        let mf = self.m as f64;
        let stats = [
            (-policy / mf) as f32,
            (value / mf) as f32,
            -entropy,
            if self.pairs > 0 {
                (smooth / self.pairs as f64) as f32
            } else {
                0.0
            },
            (kl / mf) as f32,
            (clipped / mf) as f32,
        ];
        (stats, dlog_std)
    }
}

/// The loss on a whole minibatch from its outputs: its statistics and its gradients.
pub struct OutputLoss {
    pub stats: LossStats,
    pub dmu: Vec<f32>,
    pub dv: Vec<f32>,
    /// The successors' means' gradient, in the order of the pairs given (empty without pairs).
    pub dnext: Vec<f32>,
    pub dlog_std: Vec<f32>,
}

/// PPO's loss on minibatch `mb` given the actor's means `mu` (`[m, act_dim]`), the critic's values `v` (`[m]`), the
/// raw log-std, and the smoothness pairs: minibatch rows `succ_k` and the means `next` of the step after each.
pub fn output_loss(
    mb: &Minibatch,
    c: &LossCoefs,
    raw_log_std: &[f32],
    mu: &[f32],
    v: &[f32],
    succ_k: &[usize],
    next: &[f32],
) -> OutputLoss {
    let ctx = Ctx::new(mb, c, raw_log_std, succ_k.len());
    let r = ctx.rows(0..ctx.m, mu, v, succ_k, next);
    let (stats, dlog_std) = ctx.finish(raw_log_std, r.sums, r.dls);
    OutputLoss {
        stats,
        dmu: r.dmu,
        dv: r.dv,
        dnext: r.dnext,
        dlog_std,
    }
}

/// An actor output on the tensor engine: a node of the loss's graph, or means the DPT host engine computed.
pub enum Means {
    Graph(Tensor<2>),
    Host(Vec<f32>),
}

impl Means {
    fn values(&self) -> Vec<f32> {
        match self {
            Means::Graph(t) => host(t.clone()),
            Means::Host(v) => v.clone(),
        }
    }
}

/// The tensor engine's loss on one minibatch: [`output_loss`] on the networks' outputs (`mean`; `next`: the
/// smoothness pairs' minibatch rows and the means of the steps after them, None without pairs; the critic's values
/// of `mb.obs`), and the surrogate `sum(output * its gradient)` over the graph's outputs, whose autodiff gradient is
/// the loss's. Returns the surrogate, the statistics and, for [`Means::Host`] outputs (the minibatch's, the
/// successors'), the loss's gradient with respect to them, for the DPT host engine to carry back.
pub fn tensor_step(
    model: &ActorCritic,
    mb: &Minibatch,
    c: &LossCoefs,
    mean: Means,
    next: Option<(&[usize], Means)>,
    device: &Device,
) -> (Tensor<1>, LossStats, [Option<Vec<f32>>; 2]) {
    let m = mb.old_logp.len();
    let (ds, da) = (mb.obs.len() / m.max(1), mb.actions.len() / m.max(1));
    let value = model.value(tensor2(mb.obs.to_vec(), m, ds, device));
    let raw_log_std = host(model.log_std.val());
    let (ks, next_mu) = match &next {
        Some((ks, n)) => (*ks, n.values()),
        None => (&[][..], Vec::new()),
    };
    let out = output_loss(
        mb,
        c,
        &raw_log_std,
        &mean.values(),
        &host(value.clone()),
        ks,
        &next_mu,
    );
    let mut surrogate = (value * tensor1(out.dv, device)).sum()
        + (model.log_std.val() * tensor1(out.dlog_std, device)).sum();
    let mut carried = [None, None];
    let outputs = [(mean, out.dmu, m)]
        .into_iter()
        .chain(next.map(|(ks, n)| (n, out.dnext, ks.len())));
    for (slot, (means, grad, rows)) in outputs.enumerate() {
        match means {
            Means::Graph(t) => surrogate = surrogate + (t * tensor2(grad, rows, da, device)).sum(),
            Means::Host(_) => carried[slot] = Some(grad),
        }
    }
    (surrogate, out.stats, carried)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::burn_nets::{Activation, ActorInput, ActorNet, Mlp};
    use crate::policy::{gaussian_entropy, gaussian_log_prob, smoothness_penalty};
    use burn::module::Param;
    use burn::optim::GradientsParams;
    use burn::tensor::{Int, TensorData};

    /// The loss as one burn graph (the tensor engine's own loss until issue 41's item 5), the oracle of the
    /// hand-derived gradients: `policy + vf_coef value - ent_coef H + smooth_coef smoothness` and its statistics.
    /// `input` is the minibatch's actor input; `next` the smoothness pairs (rows of this minibatch, and the actor
    /// input of the step after each).
    pub(crate) fn tensor_loss(
        model: &ActorCritic,
        mb: &Minibatch,
        input: &ActorInput,
        next: Option<(&[usize], ActorInput)>,
        c: &LossCoefs,
        device: &Device,
    ) -> (Tensor<1>, LossStats) {
        let m = mb.old_logp.len();
        let (ds, da) = (mb.obs.len() / m.max(1), mb.actions.len() / m.max(1));
        // policy loss
        let mean = model.actor.forward(input);
        let log_std = log_std(model, c.bounds);
        let logp = gaussian_log_prob(
            mean.clone(),
            log_std.clone(),
            tensor2(mb.actions.to_vec(), m, da, device),
        );
        let log_ratio = logp - tensor1(mb.old_logp.to_vec(), device);
        let ratio = log_ratio.clone().exp();
        let adv = tensor1(mb.adv.to_vec(), device);
        let s1 = ratio.clone() * adv.clone();
        let s2 = ratio.clone().clamp(1.0 - c.clip_range, 1.0 + c.clip_range) * adv;
        let policy_loss = s1.min_pair(s2).mean().neg();
        // value loss
        let v = model.value(tensor2(mb.obs.to_vec(), m, ds, device));
        let old_v = tensor1(mb.old_values.to_vec(), device);
        let v = match c.clip_range_vf {
            Some(r) => old_v.clone() + (v - old_v).clamp(-r, r),
            None => v,
        };
        let value_loss = (tensor1(mb.returns.to_vec(), device) - v)
            .powi_scalar(2)
            .mean();
        // entropy bonus
        let entropy = gaussian_entropy(log_std);
        let mut loss =
            policy_loss.clone() + value_loss.clone() * c.vf_coef - entropy.clone() * c.ent_coef;
        // smoothness penalty
        let mut smooth = Tensor::<1>::zeros([1], device);
        if let Some((rows, next_input)) = next {
            let ks: Vec<i64> = rows.iter().map(|&k| k as i64).collect();
            let idx = Tensor::<1, Int>::from_data(TensorData::new(ks, [rows.len()]), device);
            let now = mean.select(0, idx);
            let next = model.actor.forward(&next_input);
            smooth = smoothness_penalty(now, next);
            loss = loss + smooth.clone() * c.smooth_coef;
        }
        // diagnostics
        let kl = ((ratio.clone() - 1.0) - log_ratio).mean();
        let clipped = (ratio - 1.0)
            .abs()
            .greater_elem(c.clip_range)
            .float()
            .mean();
        let stats = host(Tensor::cat(
            vec![
                policy_loss,
                value_loss,
                entropy.neg(),
                smooth,
                kl.detach(),
                clipped,
            ],
            0,
        ));
        (loss, stats.try_into().expect("six statistics"))
    }

    /// `n` values uniform in +-`scale`.
    pub(crate) fn rand_vec(rng: &mut bsp_core::RandomState, n: usize, scale: f64) -> Vec<f32> {
        (0..n)
            .map(|_| (scale * (2.0 * rng.random_sample() - 1.0)) as f32)
            .collect()
    }

    /// The six statistics `got` equal `want` to `tol` (relative beyond 1), and the minibatch has rows on both sides
    /// of the clip range (a clip fraction strictly between 0 and 1).
    pub(crate) fn assert_stats(got: &LossStats, want: &LossStats, tol: f32) {
        assert!(got[5] > 0.0 && got[5] < 1.0, "clip fraction {}", got[5]);
        for (k, (h, t)) in got.iter().zip(want).enumerate() {
            assert!(
                (h - t).abs() <= tol * (1.0 + t.abs()),
                "stat {k}: {h} vs {t}"
            );
        }
    }

    /// The tests' coefficients: every term of the loss on (smoothness 0.3, entropy 0.01).
    pub(crate) fn coefs(clip_range_vf: Option<f64>, bounds: Option<LogStdBounds>) -> LossCoefs {
        LossCoefs {
            clip_range: 0.2,
            clip_range_vf,
            vf_coef: 0.5,
            ent_coef: 0.01,
            smooth_coef: 0.3,
            bounds,
        }
    }

    /// A minibatch's rollout data around the current policy: `m` observations and actions, old log-probs within
    /// +-0.3 of the current ones (some ratios inside the clip range, some out), advantages, old values, returns.
    pub(crate) struct Batch {
        pub obs: Vec<f32>,
        actions: Vec<f32>,
        old_logp: Vec<f32>,
        adv: Vec<f32>,
        old_values: Vec<f32>,
        returns: Vec<f32>,
    }

    impl Batch {
        /// `mean`: the actor's means of `m` observations; `ls`: the log-std in use.
        pub(crate) fn new(
            rng: &mut bsp_core::RandomState,
            [m, ds, da]: [usize; 3],
            mean: impl Fn(&[f32]) -> Vec<f32>,
            ls: &[f32],
        ) -> Self {
            let obs = rand_vec(rng, m * ds, 2.0);
            let actions = rand_vec(rng, m * da, 1.5);
            let mu = mean(&obs);
            let old_logp = rand_vec(rng, m, 0.3)
                .iter()
                .zip(actions.chunks(da).zip(mu.chunks(da)))
                .map(|(e, (a, u))| {
                    let lp: f32 = (0..da)
                        .map(|j| {
                            let z = (a[j] - u[j]) * (-ls[j]).exp();
                            -0.5 * z * z - ls[j] - 0.5 * LOG_2PI
                        })
                        .sum();
                    lp + e
                })
                .collect();
            Self {
                obs,
                actions,
                old_logp,
                adv: rand_vec(rng, m, 1.0),
                old_values: rand_vec(rng, m, 0.3),
                returns: rand_vec(rng, m, 1.0),
            }
        }

        pub(crate) fn minibatch<'a>(
            &'a self,
            successors: &'a [(usize, Vec<f32>)],
        ) -> Minibatch<'a> {
            Minibatch {
                obs: &self.obs,
                actions: &self.actions,
                old_logp: &self.old_logp,
                adv: &self.adv,
                old_values: &self.old_values,
                returns: &self.returns,
                successors,
            }
        }
    }

    fn floats<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap()
    }

    /// The tensor engine's step (the networks' outputs in burn, the loss on the host, the surrogate's autodiff) has
    /// the oracle graph's statistics and gradients, for every parameter; with the means given as host values it
    /// returns the gradient the graph gives a leaf holding them.
    #[test]
    fn the_tensor_engines_step_has_the_graph_losss_gradients() {
        let device = Device::flex().autodiff();
        let (ds, da, m) = (5, 2, 23);
        for (bounds, clip_vf) in [
            (
                Some(LogStdBounds {
                    min: -5.0,
                    max: 2.0,
                    clip: Clip::Soft,
                }),
                None,
            ),
            (
                Some(LogStdBounds {
                    min: -1.0,
                    max: 0.0,
                    clip: Clip::Hard,
                }),
                Some(0.1),
            ),
            (None, None),
        ] {
            let model = bsp_nn::seeded(&device, 4, || ActorCritic {
                actor: ActorNet::Mlp(Mlp::new(ds, &[12], da, Activation::Tanh, 0.5, &device)),
                log_std: Param::from_tensor(
                    Tensor::<1>::from_data(TensorData::new(vec![-0.4f32, 0.3], [da]), &device)
                        .require_grad(),
                ),
                critic: Mlp::new(ds, &[12], 1, Activation::Tanh, 1.0, &device),
            });
            let mut rng = bsp_core::RandomState::new(5);
            let ls: Vec<f32> = [-0.4f32, 0.3]
                .iter()
                .map(|&x| bounds.map_or(x, |b| b.apply(x as f64) as f32))
                .collect();
            let mean = |x: &[f32]| {
                let rows = x.len() / ds;
                host(
                    model
                        .actor
                        .forward(&ActorInput::Obs(tensor2(x.to_vec(), rows, ds, &device))),
                )
            };
            let batch = Batch::new(&mut rng, [m, ds, da], mean, &ls);
            let ks: Vec<usize> = (0..m).step_by(4).collect();
            let next_obs = rand_vec(&mut rng, ks.len() * ds, 2.0);
            let mb = batch.minibatch(&[]);
            let (obs, mu) = (&batch.obs, mean(&batch.obs));
            let c = coefs(clip_vf, bounds);
            let input = || ActorInput::Obs(tensor2(obs.clone(), m, ds, &device));
            let next = || ActorInput::Obs(tensor2(next_obs.clone(), ks.len(), ds, &device));
            let (want, want_stats) =
                tensor_loss(&model, &mb, &input(), Some((&ks, next())), &c, &device);
            let mut want = GradientsParams::from_grads(want.backward(), &model);
            let (got, stats, carried) = tensor_step(
                &model,
                &mb,
                &c,
                Means::Graph(model.actor.forward(&input())),
                Some((&ks, Means::Graph(model.actor.forward(&next())))),
                &device,
            );
            assert!(carried.iter().all(Option::is_none));
            assert_stats(&stats, &want_stats, 1e-5);
            let mut got = GradientsParams::from_grads(got.backward(), &model);
            for (id, rank) in bsp_nn::optim::param_ids(&model) {
                let (a, b) = match rank {
                    1 => (
                        floats(got.remove::<1>(id).unwrap()),
                        floats(want.remove::<1>(id).unwrap()),
                    ),
                    _ => (
                        floats(got.remove::<2>(id).unwrap()),
                        floats(want.remove::<2>(id).unwrap()),
                    ),
                };
                let scale = b.iter().fold(0.0f32, |s, x| s.max(x.abs())).max(1e-3);
                for (x, y) in a.iter().zip(&b) {
                    assert!(
                        (x - y).abs() <= 1e-5 * scale,
                        "gradient {x} vs {y} (scale {scale})"
                    );
                }
            }
            // Host means: the gradient carried back is the one a leaf holding them gets.
            let leaf = tensor2(mu.clone(), m, da, &device).require_grad();
            let next_mu = host(model.actor.forward(&next()));
            let next_leaf = tensor2(next_mu.clone(), ks.len(), da, &device).require_grad();
            let (surrogate, _, _) = tensor_step(
                &model,
                &mb,
                &c,
                Means::Graph(leaf.clone()),
                Some((&ks, Means::Graph(next_leaf.clone()))),
                &device,
            );
            let g = surrogate.backward();
            let (_, _, carried) = tensor_step(
                &model,
                &mb,
                &c,
                Means::Host(mu),
                Some((&ks, Means::Host(next_mu))),
                &device,
            );
            assert_eq!(
                carried[0].as_deref(),
                Some(&host(leaf.grad(&g).unwrap())[..])
            );
            assert_eq!(
                carried[1].as_deref(),
                Some(&host(next_leaf.grad(&g).unwrap())[..])
            );
        }
    }
}
