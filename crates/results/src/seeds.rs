//! The per-seed CSVs of the results contract (`<task>-<variant>-seedS.csv`: `step,eval_return,episode_returns`,
//! the returns space-separated, 3 decimals) and the entries made from a cell's seeds.
use crate::Entry;
use anyhow::{Context, Result};
use std::path::Path;

/// One seed's evaluations: (step, mean return, the episodes' returns).
pub type Evals = Vec<(usize, f64, Vec<f64>)>;

/// The rows of a CSV file with a header line (blank lines skipped), each parsed by `row`.
pub fn csv_rows<T>(path: &Path, row: impl Fn(&str) -> Result<T>) -> Result<Vec<T>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(row)
        .collect()
}

/// A per-seed results CSV ([`write_result_csv`]'s).
pub fn read_result_csv(path: &Path) -> Result<Evals> {
    csv_rows(path, |l| {
        let f: Vec<&str> = l.split(',').collect();
        anyhow::ensure!(f.len() == 3, "{}: malformed line {l:?}", path.display());
        let eps = f[2]
            .split_whitespace()
            .map(|x| x.parse::<f64>())
            .collect::<Result<Vec<_>, _>>()?;
        Ok((f[0].parse()?, f[1].parse()?, eps))
    })
}

/// Writes one seed's evaluations as a per-seed results CSV ([`read_result_csv`] reads it back).
pub fn write_result_csv(path: &Path, evals: &Evals) -> Result<()> {
    let mut csv = String::from("step,eval_return,episode_returns\n");
    for (s, m, eps) in evals {
        let e: Vec<String> = eps.iter().map(|x| format!("{x:.3}")).collect();
        csv.push_str(&format!("{s},{m:.3},{}\n", e.join(" ")));
    }
    std::fs::write(path, csv).with_context(|| format!("cannot write {}", path.display()))
}

/// Whether a per-seed CSV holds a whole run (an evaluation at or after `steps`).
pub fn complete(path: &Path, steps: usize) -> bool {
    read_result_csv(path).is_ok_and(|r| r.iter().any(|x| x.0 >= steps))
}

/// `x` as a per-seed CSV holds it ([`write_result_csv`]'s 3 decimals, read back): a seed read from its run
/// directory and the same seed carried from its committed CSV then give the same numbers, so that two arms with
/// equal runs compare as ties (a probability of improvement of exactly 0.5) however each was read.
pub fn committed_precision(x: f64) -> f64 {
    at_precision(x, 3)
}

/// `x` as a CSV written with `decimals` decimals holds it, read back.
pub fn at_precision(x: f64, decimals: usize) -> f64 {
    format!("{x:.decimals$}")
        .parse()
        .expect("a formatted float parses")
}

/// The IQM entries of one task and variant from its seeds' evaluations, at the first seed's steps that every seed
/// has.
pub fn seed_entries(task: &str, variant: &str, seeds: &[Evals]) -> Vec<Entry> {
    let points: Vec<Vec<(usize, f64)>> = seeds
        .iter()
        .map(|e| e.iter().map(|x| (x.0, x.1)).collect())
        .collect();
    common_step_entries(task, variant, &points)
}

/// The IQM entries of one task and variant from its seeds' (step, value) points, at the first seed's steps that
/// every seed has.
pub fn common_step_entries(task: &str, variant: &str, seeds: &[Vec<(usize, f64)>]) -> Vec<Entry> {
    let Some(first) = seeds.first() else {
        return Vec::new();
    };
    first
        .iter()
        .filter_map(|(s, _)| {
            let per: Option<Vec<f64>> = seeds
                .iter()
                .map(|e| e.iter().find(|x| x.0 == *s).map(|x| x.1))
                .collect();
            per.map(|p| Entry::new(task, variant, *s, p))
        })
        .collect()
}

/// The IQM entries of seeds that may stop at different steps: at every step any seed reached, over the seeds
/// evaluated there.
pub fn entries_so_far(task: &str, variant: &str, seeds: &[Evals]) -> Vec<Entry> {
    let mut steps: Vec<usize> = seeds.iter().flat_map(|e| e.iter().map(|x| x.0)).collect();
    steps.sort_unstable();
    steps.dedup();
    steps
        .into_iter()
        .map(|s| {
            let per = seeds
                .iter()
                .filter_map(|e| e.iter().find(|x| x.0 == s).map(|x| x.1))
                .collect();
            Entry::new(task, variant, s, per)
        })
        .collect()
}

/// A cell's entry at `step`: its first evaluation at or after it (PPO evaluates at the end of the rollout that
/// crosses each `eval.every`, at 30720 for 30000).
pub fn entry_at(es: &[Entry], step: usize) -> Option<Entry> {
    es.iter().find(|e| e.step >= step).cloned()
}

/// `100k` for 100000 steps; the number itself when it is not a whole thousand.
pub fn steps_label(steps: usize) -> String {
    if steps % 1000 == 0 {
        format!("{}k", steps / 1000)
    } else {
        steps.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 41 item 6: a seed read at a run's precision and written to its CSV reads back as it is, so two equal
    /// arms, one fresh and one carried, compare as ties (0.48 before: 855.409561 against 855.41).
    #[test]
    fn a_fresh_seed_reads_as_its_committed_csv_and_equal_arms_tie() {
        let tmp = std::env::temp_dir().join(format!("bsp-precision-{}", std::process::id()));
        std::fs::create_dir_all(&tmp).unwrap();
        let fresh: Evals = vec![
            (
                0,
                committed_precision(855.409561),
                [855.000001, 855.819121].map(committed_precision).to_vec(),
            ),
            (10000, committed_precision(292.4805), vec![292.481; 2]),
        ];
        let csv = tmp.join("seed.csv");
        write_result_csv(&csv, &fresh).unwrap();
        assert_eq!(read_result_csv(&csv).unwrap(), fresh);
        assert_eq!(fresh[0].1, 855.41);
        let x: Vec<f64> = [851.249, 915.635, 292.481, 689.176, fresh[0].1].to_vec();
        let carried: Vec<f64> = [851.249, 915.635, 292.481, 689.176, 855.41].to_vec();
        let (p, ci) = crate::aggregate::probability_of_improvement(&x, &carried, 7);
        assert_eq!(p, 0.5);
        assert!(ci[0] <= 0.5 && ci[1] >= 0.5);
        assert!(complete(&csv, 10000) && !complete(&csv, 10001));
        std::fs::remove_dir_all(&tmp).unwrap();
    }

    #[test]
    fn entries_of_seeds_that_stopped_early_count_the_seeds_evaluated_there() {
        let a: Evals = vec![(0, 1.0, vec![]), (10, 2.0, vec![])];
        let b: Evals = vec![(0, 3.0, vec![])];
        let whole = seed_entries("t", "v", &[a.clone(), b.clone()]);
        assert_eq!(whole.iter().map(|e| e.step).collect::<Vec<_>>(), [0]);
        let so_far = entries_so_far("t", "v", &[a, b]);
        assert_eq!(so_far.iter().map(|e| e.seeds).collect::<Vec<_>>(), [2, 1]);
        assert_eq!(entry_at(&so_far, 5).map(|e| e.step), Some(10));
        assert_eq!(
            (steps_label(30000), steps_label(30720)),
            ("30k".into(), "30720".into())
        );
    }
}
