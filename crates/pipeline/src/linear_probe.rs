//! Linear probes of the DPT's outputs (issue 39): what each output a stage-2 agent could read carries about the
//! body's next state, every task's reward and a trained policy's return, measured by closed-form ridge regression
//! fitted on some episodes and scored (R²) on others.
//!
//! The candidate features of a state s_t, each computed on the window of the `horizon` steps ending in s_t exactly
//! as SAC's frozen DPT actor builds it (its [`History`], normalised states, the newest action masked):
//! - `obs`: the normalised observation itself (the baseline every feature is measured against);
//! - `state`: the backbone's output at s_t's token (what `actor.pooling = "state"` reads);
//! - `action`: its output at the masked a_t token (the second half of SAC's DPT features today);
//! - `query`: its output at the next-state query appended to that window (a_t still masked): the row the
//!   next-state head reads, before the action is chosen;
//! - `query-action`: the same with a_t given (the row the query is trained on; it needs the action, so an actor
//!   cannot read it, a model of the dynamics can);
//! - `state+action+query`: the concatenation of the three an agent could read.
//!
//! Targets: the next-state change `norm(s_{t+1}) - norm(s_t)` (inputs: the feature and a_t; R² averaged over the
//! observation's dimensions), the reward of every task of the body for reaching s_t (t >= 1, relabelled from the
//! episode's reward inputs, [`bsp_data::Episode::relabel`]), and the discounted return from s_t of the episode's
//! own task (`gamma`, for states at least [`RETURN_TAIL`] steps before the episode's end, so the cut tail is below
//! `gamma^RETURN_TAIL` of the whole).
//!
//! Episodes are split by a seeded permutation: [`HELDOUT`] of them held out for the score, and of the rest a
//! quarter to choose the ridge penalty from [`LAMBDAS`] (times the fitting rows), after which the probe is refitted
//! on all of the rest. Inputs are standardised with the fitting rows' statistics.
use crate::error::PipelineError;
use bsp_agents::history::{History, WindowBatchHost};
use bsp_core::{ObsNormalizer, RandomState, derive_seed};
use bsp_data::Dataset;
use bsp_env::TaskId;
use bsp_nn::host::dpt::{HostDpt, Windows, Workspace};
use std::path::Path;

/// The features, in report order.
pub const FEATURES: [&str; 6] = [
    "obs",
    "state",
    "action",
    "query",
    "query-action",
    "state+action+query",
];

/// Share of the episodes held out for the score.
pub const HELDOUT: f64 = 0.3;
/// Ridge penalties tried (each times the fitting rows, on standardised inputs).
pub const LAMBDAS: [f64; 7] = [1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0];
/// A return target is only taken this many steps or more before the episode's end.
pub const RETURN_TAIL: usize = 500;
/// Windows per forward pass.
const CHUNK: usize = 256;

/// A DPT backbone and the observation normaliser its inputs go through.
pub struct Backbone {
    pub net: HostDpt,
    pub normalizer: ObsNormalizer,
}

impl Backbone {
    /// A pretraining run's `dpt/` (the backbone stage 2 loads) with its normaliser.
    pub fn pretrained(run: &Path) -> Result<Self, PipelineError> {
        let dir = run.join("dpt");
        let net = HostDpt::load(&dir)?;
        let normalizer = ObsNormalizer::load(&dir.join("normalizer.json"), net.cfg.obs_dim)?;
        Ok(Self { net, normalizer })
    }

    /// The same architecture with weights drawn from `seed` (burn's initialisation, as `finetune.init = "random"`
    /// draws them), reading through `like`'s normaliser, so the two differ in the weights alone.
    pub fn random_like(like: &Backbone, seed: u64) -> Result<Self, PipelineError> {
        let cfg = like.net.cfg.clone();
        let dpt = cfg.init(
            derive_seed(seed, "probe-random-dpt", 0) as u64,
            &burn::tensor::Device::flex(),
        )?;
        Ok(Self {
            net: HostDpt::from_burn(&dpt, &cfg, true)?,
            normalizer: like.normalizer.clone(),
        })
    }
}

/// One row per state s_t (t < steps) of every episode: its features, action, next-state change and where it is.
pub struct Table {
    pub episode: Vec<usize>,
    pub t: Vec<usize>,
    /// Per feature of [`FEATURES`]: (width, `[rows, width]`).
    pub features: Vec<(usize, Vec<f32>)>,
    pub actions: Vec<f32>,
    pub delta: Vec<f64>,
    pub obs_dim: usize,
    pub act_dim: usize,
}

/// The [`Table`] of `data` under `b`: every window built as SAC's DPT actor builds it over `horizon` steps.
pub fn table(
    b: &Backbone,
    data: &Dataset,
    horizon: usize,
    threads: usize,
) -> Result<Table, PipelineError> {
    let (ds, da, d) = (b.net.cfg.obs_dim, b.net.cfg.act_dim, b.net.cfg.d_model);
    if data.meta.obs_dim != ds || data.meta.act_dim != da {
        return Err(PipelineError::Config(format!(
            "the data's observations and actions are {} and {} wide, the backbone's {ds} and {da}: record the \
             backbone's body",
            data.meta.obs_dim, data.meta.act_dim
        )));
    }
    let mut ws = Workspace::new(threads);
    let norm = |x: &[f32]| -> Vec<f32> {
        let mut v: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        b.normalizer.normalize(&mut v);
        v.into_iter().map(|v| v as f32).collect()
    };
    let mut out = Table {
        episode: Vec::new(),
        t: Vec::new(),
        features: FEATURES
            .iter()
            .map(|f| {
                let w = match *f {
                    "obs" => ds,
                    "state+action+query" => 3 * d,
                    _ => d,
                };
                (w, Vec::new())
            })
            .collect(),
        actions: Vec::new(),
        delta: Vec::new(),
        obs_dim: ds,
        act_dim: da,
    };
    // Windows of a chunk, and their newest actions (given to `query-action`).
    let mut w = WindowBatchHost::new(horizon, ds, da);
    let mut given: Vec<f32> = Vec::new();
    let flush =
        |w: &mut WindowBatchHost, given: &mut Vec<f32>, out: &mut Table, ws: &mut Workspace| {
            if w.batch == 0 {
                return;
            }
            let h = w.horizon;
            let valid = w.valid();
            let mask = w.newest_action_mask();
            let masked = Windows {
                len: h,
                states: &w.states,
                actions: &w.actions,
                valid: &valid,
                mask: Some(&mask),
            };
            let pair = b.net.features(ws, &masked);
            let query = b.net.query_features(ws, &masked);
            let mut actions = w.actions.clone();
            for (i, a) in given.chunks_exact(da).enumerate() {
                actions[((i + 1) * h - 1) * da..(i + 1) * h * da].copy_from_slice(a);
            }
            let unmasked = Windows {
                len: h,
                states: &w.states,
                actions: &actions,
                valid: &valid,
                mask: None,
            };
            let query_action = b.net.query_features(ws, &unmasked);
            for i in 0..w.batch {
                let (s, a) = (
                    &pair[2 * i * d..(2 * i + 1) * d],
                    &pair[(2 * i + 1) * d..(2 * i + 2) * d],
                );
                let q = &query[i * d..(i + 1) * d];
                out.features[0]
                    .1
                    .extend_from_slice(&w.states[((i + 1) * h - 1) * ds..(i + 1) * h * ds]);
                out.features[1].1.extend_from_slice(s);
                out.features[2].1.extend_from_slice(a);
                out.features[3].1.extend_from_slice(q);
                out.features[4]
                    .1
                    .extend_from_slice(&query_action[i * d..(i + 1) * d]);
                let cat = &mut out.features[5].1;
                cat.extend_from_slice(s);
                cat.extend_from_slice(a);
                cat.extend_from_slice(q);
            }
            *w = WindowBatchHost::new(h, w.obs_dim, w.act_dim);
            given.clear();
        };
    for (e, ep) in data.episodes.iter().enumerate() {
        let mut hist = History::new(1, horizon, ds, da);
        for t in 0..ep.steps() {
            let s = norm(ep.obs_at(t));
            let next = norm(ep.obs_at(t + 1));
            let a = ep.action_at(t);
            hist.write(0, &s, &mut w);
            given.extend_from_slice(a);
            out.episode.push(e);
            out.t.push(t);
            out.actions.extend_from_slice(a);
            out.delta
                .extend(next.iter().zip(&s).map(|(n, s)| (*n as f64) - (*s as f64)));
            hist.push(0, &s, a);
            if w.batch == CHUNK {
                flush(&mut w, &mut given, &mut out, &mut ws);
            }
        }
    }
    flush(&mut w, &mut given, &mut out, &mut ws);
    Ok(out)
}

/// A probe's score.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Score {
    pub feature: String,
    /// `next-state`, `reward:<task>` or `return:<task>`.
    pub target: String,
    /// Held-out R² (averaged over the target's dimensions).
    pub r2: f64,
    /// The penalty chosen on the validation episodes (times the fitting rows).
    pub lambda: f64,
    pub fit_rows: usize,
    pub heldout_rows: usize,
}

/// The seeded split of `episodes` into (fit, validation, held-out) episode sets.
pub fn split(episodes: usize, seed: u64) -> (Vec<usize>, Vec<usize>, Vec<usize>) {
    let mut rng = RandomState::new(derive_seed(seed, "probe-split", 0));
    let mut order: Vec<usize> = (0..episodes).collect();
    for i in (1..episodes).rev() {
        order.swap(i, rng.below(i + 1));
    }
    let held =
        ((episodes as f64 * HELDOUT).ceil() as usize).clamp(1, episodes.saturating_sub(1).max(1));
    let rest = episodes - held;
    let val = (rest / 4).max(1).min(rest.saturating_sub(1));
    let (h, r) = order.split_at(held);
    let (v, f) = r.split_at(val);
    (f.to_vec(), v.to_vec(), h.to_vec())
}

/// Per target column, 1 - SSE / SST on `y` (`[n, m]`) against `pred`; columns without variance are skipped.
fn r2(y: &[f64], pred: &[f64], m: usize) -> f64 {
    let n = y.len() / m;
    let mut total = 0.0;
    let mut cols = 0;
    for j in 0..m {
        let mean = (0..n).map(|i| y[i * m + j]).sum::<f64>() / n as f64;
        let sst: f64 = (0..n).map(|i| (y[i * m + j] - mean).powi(2)).sum();
        if sst <= 1e-12 * n as f64 {
            continue;
        }
        let sse: f64 = (0..n)
            .map(|i| (y[i * m + j] - pred[i * m + j]).powi(2))
            .sum();
        total += 1.0 - sse / sst;
        cols += 1;
    }
    if cols == 0 {
        f64::NAN
    } else {
        total / cols as f64
    }
}

/// A fitted ridge regression: standardisation, weights `[p, m]`, intercepts.
struct Ridge {
    mean: Vec<f64>,
    scale: Vec<f64>,
    w: Vec<f64>,
    b: Vec<f64>,
    p: usize,
    m: usize,
}

/// The standardised normal equations of one fitting set, solved for any penalty.
struct Gram {
    mean: Vec<f64>,
    scale: Vec<f64>,
    ymean: Vec<f64>,
    a: Vec<f64>,
    c: Vec<f64>,
    n: usize,
    p: usize,
    m: usize,
}

impl Gram {
    /// `x` `[n, p]`, `y` `[n, m]`.
    fn new(x: &[f64], y: &[f64], p: usize, m: usize) -> Self {
        let n = x.len() / p;
        let mut mean = vec![0.0; p];
        for r in x.chunks_exact(p) {
            mean.iter_mut().zip(r).for_each(|(a, v)| *a += v);
        }
        mean.iter_mut().for_each(|a| *a /= n as f64);
        let mut scale = vec![0.0; p];
        for r in x.chunks_exact(p) {
            for j in 0..p {
                scale[j] += (r[j] - mean[j]).powi(2);
            }
        }
        // A constant input column gets scale 1 (its standardised value is 0).
        scale.iter_mut().for_each(|s| {
            *s = if *s > 0.0 {
                (*s / n as f64).sqrt()
            } else {
                1.0
            }
        });
        let ymean: Vec<f64> = (0..m)
            .map(|j| y.iter().skip(j).step_by(m).sum::<f64>() / n as f64)
            .collect();
        let mut a = vec![0.0; p * p];
        let mut c = vec![0.0; p * m];
        let mut z = vec![0.0; p];
        for (r, yr) in x.chunks_exact(p).zip(y.chunks_exact(m)) {
            for j in 0..p {
                z[j] = (r[j] - mean[j]) / scale[j];
            }
            for j in 0..p {
                let zj = z[j];
                if zj == 0.0 {
                    continue;
                }
                let row = &mut a[j * p..(j + 1) * p];
                for k in j..p {
                    row[k] += zj * z[k];
                }
                for k in 0..m {
                    c[j * m + k] += zj * (yr[k] - ymean[k]);
                }
            }
        }
        for j in 0..p {
            for k in 0..j {
                a[j * p + k] = a[k * p + j];
            }
        }
        Self {
            mean,
            scale,
            ymean,
            a,
            c,
            n,
            p,
            m,
        }
    }

    /// The ridge solution with penalty `lambda * n` (Cholesky).
    fn solve(&self, lambda: f64) -> Result<Ridge, PipelineError> {
        let (p, m) = (self.p, self.m);
        let mut a = self.a.clone();
        for j in 0..p {
            a[j * p + j] += lambda * self.n as f64;
        }
        let l = cholesky(&a, p).ok_or_else(|| {
            PipelineError::Config(format!(
                "ridge probe: the penalised Gram matrix is not positive definite at lambda {lambda} (non-finite \
                 features?)"
            ))
        })?;
        Ok(Ridge {
            mean: self.mean.clone(),
            scale: self.scale.clone(),
            w: solve_cholesky(&l, &self.c, p, m),
            b: self.ymean.clone(),
            p,
            m,
        })
    }
}

impl Ridge {
    /// Fits `y` (`[n, m]`) on `x` (`[n, p]`) with penalty `lambda * n` on standardised inputs.
    #[cfg(test)]
    fn fit(x: &[f64], y: &[f64], p: usize, m: usize, lambda: f64) -> Result<Self, PipelineError> {
        Gram::new(x, y, p, m).solve(lambda)
    }

    fn predict(&self, x: &[f64]) -> Vec<f64> {
        let (p, m) = (self.p, self.m);
        let mut out = Vec::with_capacity(x.len() / p * m);
        for r in x.chunks_exact(p) {
            let mut o = self.b.clone();
            for j in 0..p {
                let zj = (r[j] - self.mean[j]) / self.scale[j];
                for k in 0..m {
                    o[k] += zj * self.w[j * m + k];
                }
            }
            out.extend(o);
        }
        out
    }
}

/// The lower Cholesky factor of the symmetric `a` (`[p, p]`), None if it is not positive definite.
fn cholesky(a: &[f64], p: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0; p * p];
    for i in 0..p {
        for j in 0..=i {
            let mut s = a[i * p + j];
            for k in 0..j {
                s -= l[i * p + k] * l[j * p + k];
            }
            if i == j {
                if !(s > 0.0 && s.is_finite()) {
                    return None;
                }
                l[i * p + i] = s.sqrt();
            } else {
                l[i * p + j] = s / l[j * p + j];
            }
        }
    }
    Some(l)
}

/// Solves `L L^T X = C` for `X` (`[p, m]`).
fn solve_cholesky(l: &[f64], c: &[f64], p: usize, m: usize) -> Vec<f64> {
    let mut x = c.to_vec();
    for k in 0..m {
        for i in 0..p {
            let mut s = x[i * m + k];
            for j in 0..i {
                s -= l[i * p + j] * x[j * m + k];
            }
            x[i * m + k] = s / l[i * p + i];
        }
        for i in (0..p).rev() {
            let mut s = x[i * m + k];
            for j in i + 1..p {
                s -= l[j * p + i] * x[j * m + k];
            }
            x[i * m + k] = s / l[i * p + i];
        }
    }
    x
}

/// Rows of `v` (`[rows, w]`) at `idx`, as f64.
fn gather<T: Copy + Into<f64>>(v: &[T], w: usize, idx: &[usize]) -> Vec<f64> {
    idx.iter()
        .flat_map(|&i| v[i * w..(i + 1) * w].iter().map(|&x| x.into()))
        .collect()
}

/// One probe: inputs (`[rows, p]` via `input(rows)`), targets `y` (`[rows, m]`) of the table's rows `rows`, split
/// by episode; returns the held-out R² and the chosen penalty.
fn probe_one(
    rows: &[usize],
    episode: &[usize],
    input: impl Fn(&[usize]) -> (Vec<f64>, usize),
    y: &[f64],
    m: usize,
    sets: &(Vec<usize>, Vec<usize>, Vec<usize>),
) -> Result<(f64, f64, usize, usize), PipelineError> {
    let pick = |eps: &[usize]| -> Vec<usize> {
        rows.iter()
            .copied()
            .filter(|&r| eps.contains(&episode[r]))
            .collect()
    };
    let ys = |idx: &[usize]| -> Vec<f64> {
        // `y` is indexed by position in `rows`.
        let pos: Vec<usize> = idx
            .iter()
            .map(|r| rows.binary_search(r).expect("row of the probe"))
            .collect();
        gather(y, m, &pos)
    };
    let (fit, val, held) = (pick(&sets.0), pick(&sets.1), pick(&sets.2));
    if fit.is_empty() || val.is_empty() || held.is_empty() {
        return Err(PipelineError::Config(format!(
            "linear probe: too few episodes with this target to split ({} fitting, {} validation, {} held-out \
             rows); record more episodes",
            fit.len(),
            val.len(),
            held.len()
        )));
    }
    let (xf, p) = input(&fit);
    let (xv, _) = input(&val);
    let (yf, yv) = (ys(&fit), ys(&val));
    let mut best = (f64::NEG_INFINITY, LAMBDAS[0]);
    let gram = Gram::new(&xf, &yf, p, m);
    for &lambda in &LAMBDAS {
        let r = gram.solve(lambda)?;
        let s = r2(&yv, &r.predict(&xv), m);
        if s > best.0 {
            best = (s, lambda);
        }
    }
    let train: Vec<usize> = {
        let mut t = fit.clone();
        t.extend(&val);
        t.sort_unstable();
        t
    };
    let (xt, _) = input(&train);
    let r = Gram::new(&xt, &ys(&train), p, m).solve(best.1)?;
    let (xh, _) = input(&held);
    Ok((
        r2(&ys(&held), &r.predict(&xh), m),
        best.1,
        train.len(),
        held.len(),
    ))
}

/// Every feature's probe of every target on `data` (whose table under the backbone is `tab`): next-state change,
/// each task of the body's reward, and, with `returns`, the discounted return of the episodes' own task.
pub fn probes(
    tab: &Table,
    data: &Dataset,
    gamma: f64,
    returns: bool,
    seed: u64,
) -> Result<Vec<Score>, PipelineError> {
    let sets = split(data.episodes.len(), seed);
    let body = data
        .episodes
        .first()
        .ok_or_else(|| PipelineError::Config("linear probe: the data hold no episode".into()))?
        .task
        .body();
    let n = tab.t.len();
    let (ds, da) = (tab.obs_dim, tab.act_dim);
    // Relabelled rewards of every task of the body, per episode.
    let mut rewards: Vec<(TaskId, Vec<Vec<f64>>)> = Vec::new();
    for &task in body.tasks() {
        let per = data
            .episodes
            .iter()
            .map(|e| e.relabel(task))
            .collect::<Result<Vec<_>, _>>()?;
        rewards.push((task, per));
    }
    let mut targets: Vec<(String, Vec<usize>, Vec<f64>, usize, bool)> = Vec::new();
    targets.push((
        "next-state".into(),
        (0..n).collect(),
        tab.delta.clone(),
        ds,
        true,
    ));
    for (task, per) in &rewards {
        let rows: Vec<usize> = (0..n).filter(|&r| tab.t[r] >= 1).collect();
        let y = rows
            .iter()
            .map(|&r| per[tab.episode[r]][tab.t[r] - 1])
            .collect();
        targets.push((format!("reward:{task}"), rows, y, 1, false));
    }
    if returns {
        // Discounted return of each episode's own task from every state far enough from its end.
        let mut g: Vec<Vec<f64>> = Vec::new();
        for (e, ep) in data.episodes.iter().enumerate() {
            let r = &rewards
                .iter()
                .find(|(t, _)| *t == ep.task)
                .expect("the body's task")
                .1[e];
            let mut acc = 0.0;
            let mut v = vec![0.0; r.len()];
            for t in (0..r.len()).rev() {
                acc = r[t] + gamma * acc;
                v[t] = acc;
            }
            g.push(v);
        }
        let rows: Vec<usize> = (0..n)
            .filter(|&r| tab.t[r] + RETURN_TAIL <= data.episodes[tab.episode[r]].steps())
            .collect();
        let y = rows.iter().map(|&r| g[tab.episode[r]][tab.t[r]]).collect();
        let task = data.episodes[0].task;
        targets.push((format!("return:{task}"), rows, y, 1, false));
    }
    let mut out = Vec::new();
    for (fi, feature) in FEATURES.iter().enumerate() {
        let (fw, fv) = &tab.features[fi];
        for (name, rows, y, m, with_action) in &targets {
            let input = |idx: &[usize]| -> (Vec<f64>, usize) {
                let mut x = Vec::with_capacity(idx.len() * (fw + da));
                for &r in idx {
                    x.extend(fv[r * fw..(r + 1) * fw].iter().map(|&v| v as f64));
                    if *with_action {
                        x.extend(tab.actions[r * da..(r + 1) * da].iter().map(|&v| v as f64));
                    }
                }
                (x, fw + if *with_action { da } else { 0 })
            };
            let (r2, lambda, fit_rows, heldout_rows) =
                probe_one(rows, &tab.episode, input, y, *m, &sets)?;
            out.push(Score {
                feature: feature.to_string(),
                target: name.clone(),
                r2,
                lambda,
                fit_rows,
                heldout_rows,
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ridge_recovers_a_linear_map_and_r2_is_one_on_it() {
        let mut rng = RandomState::new(3);
        let (n, p, m) = (400, 5, 2);
        let x: Vec<f64> = (0..n * p).map(|_| rng.normal()).collect();
        let w = [
            [1.0, -2.0],
            [0.5, 0.0],
            [0.0, 3.0],
            [-1.0, 1.0],
            [2.0, 0.25],
        ];
        let y: Vec<f64> = x
            .chunks_exact(p)
            .flat_map(|r| (0..m).map(move |k| 0.7 + (0..p).map(|j| r[j] * w[j][k]).sum::<f64>()))
            .collect();
        let fit = Ridge::fit(&x, &y, p, m, 1e-9).unwrap();
        let pred = fit.predict(&x);
        assert!(r2(&y, &pred, m) > 1.0 - 1e-9);
        // Noise the inputs cannot explain: R² near 0 on fresh rows.
        let noise: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let f2 = Ridge::fit(&x, &noise, p, 1, 1e-6).unwrap();
        let x2: Vec<f64> = (0..n * p).map(|_| rng.normal()).collect();
        let fresh: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        let s = r2(&fresh, &f2.predict(&x2), 1);
        assert!(s < 0.05 && s > -0.2, "{s}");
    }

    #[test]
    fn the_split_is_seeded_disjoint_and_complete() {
        let (f, v, h) = split(20, 7);
        assert_eq!((f.len(), v.len(), h.len()), (11, 3, 6));
        let mut all: Vec<usize> = f.iter().chain(&v).chain(&h).copied().collect();
        all.sort_unstable();
        assert_eq!(all, (0..20).collect::<Vec<_>>());
        assert_eq!(split(20, 7), (f, v, h));
        assert_ne!(split(20, 8).2, split(20, 7).2);
    }
}
