//! Aggregates across tasks as rliable (Agarwal et al. 2021) computes them, on DeepMind Control's normalised score
//! (return / 1000, the suite's maximum): the interquartile mean over every run of every task, the probability of
//! improvement averaged over tasks, and performance profiles (the share of runs above each score threshold), each
//! with a 95% **stratified** bootstrap interval: the seeds are resampled with replacement within each task, 2000
//! times, from a fixed stream, so a task with more seeds does not stand in for another.
use crate::{Entry, iqm};
use bsp_core::RandomState;
use std::collections::BTreeMap;

/// DeepMind Control's maximum episode return: scores are divided by it.
pub const MAX_RETURN: f64 = 1000.0;
const RESAMPLES: usize = 2000;

/// One variant's runs at one step: normalised scores per task.
pub type Runs = BTreeMap<String, Vec<f64>>;

/// How far after a milestone an evaluation may fall and still stand for it (PPO evaluates at its iteration
/// boundaries, not at round steps): one evaluation interval of the experiments.
pub const WINDOW: usize = 10_000;

/// The runs of `variant` at `step` in every task that has them (normalised): per task, the evaluation at `step` or
/// the first after it within [`WINDOW`].
pub fn runs_at(entries: &[Entry], variant: &str, step: usize) -> Runs {
    let mut out: BTreeMap<String, (usize, Vec<f64>)> = BTreeMap::new();
    for e in entries {
        if e.variant != variant || e.step < step || e.step >= step + WINDOW || e.per_seed.is_empty()
        {
            continue;
        }
        let better = out.get(&e.task).is_none_or(|(s, _)| e.step < *s);
        if better {
            out.insert(
                e.task.clone(),
                (e.step, e.per_seed.iter().map(|x| x / MAX_RETURN).collect()),
            );
        }
    }
    out.into_iter().map(|(t, (_, v))| (t, v)).collect()
}

/// A stratified resample of `runs`.
fn resample(runs: &Runs, rng: &mut RandomState) -> Runs {
    runs.iter()
        .map(|(t, xs)| {
            (
                t.clone(),
                (0..xs.len()).map(|_| xs[rng.below(xs.len())]).collect(),
            )
        })
        .collect()
}

/// The 2.5% and 97.5% quantiles of `stat` over stratified resamples of `runs` (and `other`, resampled alongside).
fn interval(
    runs: &Runs,
    other: Option<&Runs>,
    seed: u32,
    stat: impl Fn(&Runs, Option<&Runs>) -> f64,
) -> [f64; 2] {
    let mut rng = RandomState::new(seed);
    let mut v: Vec<f64> = (0..RESAMPLES)
        .map(|_| {
            let a = resample(runs, &mut rng);
            let b = other.map(|o| resample(o, &mut rng));
            stat(&a, b.as_ref())
        })
        .collect();
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((q * (v.len() - 1) as f64).round()) as usize];
    [at(0.025), at(0.975)]
}

fn pooled_iqm(runs: &Runs) -> f64 {
    let all: Vec<f64> = runs.values().flatten().copied().collect();
    iqm(&all)
}

/// The IQM of every run of every task pooled, and its stratified interval.
pub fn iqm_across(runs: &Runs, seed: u32) -> (f64, [f64; 2]) {
    (
        pooled_iqm(runs),
        interval(runs, None, seed, |a, _| pooled_iqm(a)),
    )
}

/// P(X > Y) of one task's runs (ties count one half).
pub(crate) fn poi_task(x: &[f64], y: &[f64]) -> f64 {
    let mut s = 0.0;
    for a in x {
        for b in y {
            s += if a > b {
                1.0
            } else if a == b {
                0.5
            } else {
                0.0
            };
        }
    }
    s / (x.len() * y.len()) as f64
}

fn poi_mean(x: &Runs, y: &Runs) -> f64 {
    let tasks: Vec<&String> = x.keys().filter(|t| y.contains_key(*t)).collect();
    tasks.iter().map(|t| poi_task(&x[*t], &y[*t])).sum::<f64>() / tasks.len().max(1) as f64
}

/// rliable's probability of improvement of X over Y: the per-task P(X > Y) averaged over the tasks both have, and
/// its stratified interval.
pub fn poi_across(x: &Runs, y: &Runs, seed: u32) -> (f64, [f64; 2]) {
    (
        poi_mean(x, y),
        interval(x, Some(y), seed, |a, b| poi_mean(a, b.expect("both"))),
    )
}

fn share_above(runs: &Runs, tau: f64) -> f64 {
    let all: Vec<f64> = runs.values().flatten().copied().collect();
    all.iter().filter(|&&x| x > tau).count() as f64 / all.len().max(1) as f64
}

/// The performance profile: for each threshold `tau` of `taus`, the share of runs (all tasks pooled) scoring above
/// it, with its stratified interval: `(tau, share, lo, hi)`.
pub fn profile(runs: &Runs, taus: &[f64], seed: u32) -> Vec<(f64, f64, f64, f64)> {
    taus.iter()
        .enumerate()
        .map(|(i, &t)| {
            let ci = interval(runs, None, seed.wrapping_add(i as u32), |a, _| {
                share_above(a, t)
            });
            (t, share_above(runs, t), ci[0], ci[1])
        })
        .collect()
}

/// rliable's probability of improvement P(X > Y) over seeds (ties count one half), with a 95% percentile bootstrap
/// interval (each side's seeds resampled with replacement, 2000 times, from a fixed stream).
pub fn probability_of_improvement(x: &[f64], y: &[f64], seed: u32) -> (f64, [f64; 2]) {
    let p = poi_task;
    let mut rng = RandomState::new(seed);
    let mut stats: Vec<f64> = (0..2000)
        .map(|_| {
            let xs: Vec<f64> = (0..x.len()).map(|_| x[rng.below(x.len())]).collect();
            let ys: Vec<f64> = (0..y.len()).map(|_| y[rng.below(y.len())]).collect();
            p(&xs, &ys)
        })
        .collect();
    stats.sort_by(f64::total_cmp);
    let at = |q: f64| stats[((q * (stats.len() - 1) as f64).round()) as usize];
    (p(x, y), [at(0.025), at(0.975)])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn runs(v: &[(&str, &[f64])]) -> Runs {
        v.iter().map(|(t, x)| (t.to_string(), x.to_vec())).collect()
    }

    #[test]
    fn a_milestone_takes_each_tasks_first_evaluation_within_the_window() {
        let e = |t: &str, s: usize, x: f64| Entry::new(t, "v", s, vec![x]);
        let entries = [
            e("a", 28_000, 100.0),
            e("a", 30_720, 300.0),
            e("a", 32_768, 400.0),
            e("b", 30_000, 500.0),
            e("c", 41_000, 900.0),
        ];
        let r = runs_at(&entries, "v", 30_000);
        assert_eq!(r, runs(&[("a", &[0.3]), ("b", &[0.5])]));
    }

    #[test]
    fn the_pooled_iqm_trims_across_tasks_and_its_interval_brackets_it() {
        // 8 runs: the IQM is the mean of the middle four (0.3, 0.4, 0.5, 0.6).
        let r = runs(&[("a", &[0.1, 0.3, 0.5, 0.7]), ("b", &[0.2, 0.4, 0.6, 0.8])]);
        let (m, ci) = iqm_across(&r, 1);
        assert!((m - 0.45).abs() < 1e-12, "{m}");
        assert!(ci[0] <= m && m <= ci[1] && ci[0] < ci[1], "{ci:?}");
        // One seed per task: every resample is the data itself.
        let one = runs(&[("a", &[0.2]), ("b", &[0.4])]);
        let ci = iqm_across(&one, 1).1;
        assert!((ci[0] - 0.3).abs() < 1e-12 && ci[0] == ci[1], "{ci:?}");
    }

    #[test]
    fn probability_of_improvement_averages_the_tasks() {
        // Task a: X always above Y (1); task b: every pair tied (0.5); a task only X has is left out.
        let x = runs(&[("a", &[0.9, 0.8]), ("b", &[0.5, 0.5]), ("c", &[1.0])]);
        let y = runs(&[("a", &[0.1, 0.2]), ("b", &[0.5])]);
        let (p, ci) = poi_across(&x, &y, 3);
        assert!((p - 0.75).abs() < 1e-12, "{p}");
        assert_eq!(ci, [0.75, 0.75], "no resample can change either task's P");
        let (q, _) = poi_across(&y, &x, 3);
        assert!((q - 0.25).abs() < 1e-12);
    }

    #[test]
    fn a_profile_is_the_share_of_runs_above_each_threshold() {
        let r = runs(&[("a", &[0.1, 0.5]), ("b", &[0.9, 0.95])]);
        let p = profile(&r, &[0.0, 0.5, 0.92, 1.0], 5);
        let shares: Vec<f64> = p.iter().map(|x| x.1).collect();
        assert_eq!(shares, [1.0, 0.5, 0.25, 0.0]);
        assert!(p.iter().all(|x| x.2 <= x.1 && x.1 <= x.3));
    }
}
