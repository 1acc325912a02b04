//! Stage 1's tables in a spec experiment's README (`report.pretraining`): `held-out`, the final round's held-out
//! next-state error per pretraining run (`pretraining.csv`); `yardsticks`, spec 6.3's six last-round measures
//! per variant (`pretrain.csv`); or `stability`, whether each seed's two stages ran stably (`pretrain.csv`). A run's
//! values come from its run directory, else from the rows an earlier sitting committed for a pretraining of this
//! configuration, else (yardsticks) from pretrain-explorers' committed CSVs.
use super::{ExperimentSpec, carried, committed, plan};
use crate::experiment::{ExperimentArgs, portable_pretrain, recorded_pretrain_is};
use anyhow::Result;
use bsp_pipeline::pretrain::RoundMetrics;
use bsp_results::Entry;
use bsp_results::seeds::csv_rows;
use std::collections::BTreeMap;
use std::path::Path;

/// What a pretraining table reads: the spec, the command's arguments, the staged results and the runs' directories,
/// the chosen tasks (the first one's body for the yardstick and stability tables) and variants, and the fine-tuning
/// runs' steps.
#[derive(Clone, Copy)]
pub(super) struct Chosen<'a> {
    pub spec: &'a ExperimentSpec,
    pub args: &'a ExperimentArgs,
    pub out: &'a Path,
    /// The run directories' root (absolute).
    pub runs: &'a Path,
    pub tasks: &'a [&'a str],
    pub variants: &'a [&'a str],
    pub steps: usize,
}

/// The README's pretraining section `report.pretraining` names ([`held_out`], [`stability`] or [`yardsticks`]), or
/// none.
pub(super) fn table(c: Chosen) -> Result<String> {
    match c.spec.report.pretraining.as_deref() {
        Some("held-out") => held_out(c),
        Some("stability") => stability(c),
        Some(_) => yardsticks(c),
        None => Ok(String::new()),
    }
}

/// Stage 1's held-out next-state error at its final round, per pretraining run the chosen variants read: the run
/// directories' `metrics.jsonl`, else the rows an earlier sitting committed in `pretraining.csv` for a pretraining
/// of this configuration. Writes `pretraining.csv` and returns the README's section.
fn held_out(c: Chosen) -> Result<String> {
    let (spec, args, out, runs) = (c.spec, c.args, c.out, c.runs);
    let (variants, steps) = (c.variants, c.steps);
    let old = std::fs::read_to_string(args.results.join(&spec.name).join(PRETRAINING_CSV))
        .unwrap_or_default();
    // (pretraining, body, seed) -> (rounds, 1-step ratio, k-step ratio)
    let mut rows: BTreeMap<(String, String, u64), (usize, f64, f64)> = BTreeMap::new();
    for &task in c.tasks {
        for &variant in variants {
            let v = spec.variant(variant).expect("selected");
            let Some(name) = &v.pretrain else { continue };
            for seed in 0..spec.planned(args, v, task) {
                let p = plan(spec, args, &runs, task, variant, seed, steps)?;
                let pre = p.pre.as_ref().expect("a pretraining variant");
                let body = pre.body.to_string();
                let key = (name.clone(), body.clone(), seed);
                if rows.contains_key(&key) {
                    continue;
                }
                let metrics =
                    crate::experiment_pretrain::read_metrics(&pre.dir).unwrap_or_default();
                let row = if metrics.len() == pre.rounds && pre.dir.join("buffer.json").exists() {
                    let m = metrics.last().expect("rounds >= 1");
                    Some((
                        metrics.len(),
                        bsp_results::seeds::committed_precision(m.vs_copy_last()),
                        bsp_results::seeds::committed_precision(
                            m.next_state_k_heldout / m.copy_last_k_heldout,
                        ),
                    ))
                } else {
                    let (_, _, pt) = committed(spec, args, task, variant, seed);
                    let head = format!("{name},{body},{seed},");
                    old.lines()
                        .find_map(|l| l.strip_prefix(&head))
                        .filter(|_| recorded_pretrain_is(&pt, &pre.want))
                        .and_then(|r| {
                            let f: Vec<&str> = r.split(',').collect();
                            Some((
                                f.first()?.parse().ok()?,
                                f.get(1)?.parse().ok()?,
                                f.get(2)?.parse().ok()?,
                            ))
                        })
                };
                if let Some(r) = row {
                    rows.insert(key, r);
                }
            }
        }
    }
    let mut csv = String::from("pretraining,body,seed,rounds,next_state_ratio,k_step_ratio\n");
    for ((n, b, s), (r, one, k)) in &rows {
        csv.push_str(&format!("{n},{b},{s},{r},{one:.3},{k:.3}\n"));
    }
    std::fs::write(out.join(PRETRAINING_CSV), csv)?;
    let mut md = String::from(
        "## Stage 1: held-out next-state error at the final round, in units of copy-last (IQM [95% CI], seeds)\n\n\
         | pretraining | body | 1 step | k steps open loop | seeds |\n|---|---|---:|---:|---:|\n",
    );
    let mut groups: Vec<(&str, &str)> = rows
        .keys()
        .map(|(n, b, _)| (n.as_str(), b.as_str()))
        .collect();
    groups.dedup();
    for (n, b) in groups {
        let of = |i: usize| -> Vec<f64> {
            rows.iter()
                .filter(|((n2, b2, _), _)| n2 == n && b2 == b)
                .map(|(_, r)| if i == 0 { r.1 } else { r.2 })
                .collect()
        };
        let (one, k) = (Entry::new(b, n, 0, of(0)), Entry::new(b, n, 1, of(1)));
        md.push_str(&format!(
            "| {n} | {b} | {:.3} [{:.3}, {:.3}] | {:.3} [{:.3}, {:.3}] | {} |\n",
            one.iqm, one.ci95[0], one.ci95[1], k.iqm, k.ci95[0], k.ci95[1], one.seeds
        ));
    }
    md.push_str("\nPer run: `pretraining.csv`.\n\n");
    Ok(md)
}

/// The pretraining runs' final held-out errors ([`held_out`]).
const PRETRAINING_CSV: &str = "pretraining.csv";

/// The yardsticks of spec 6.3's table, from a run's last round: (`pretrain.csv` column, README heading).
const YARDSTICKS: [(&str, &str); 6] = [
    ("mlm_loss_heldout", "held-out MLM loss"),
    (
        "next_state_vs_copy_last",
        "held-out 1-step error / copy-last",
    ),
    ("k_step_vs_copy_last", "held-out k-step error / copy-last"),
    ("intrinsic_mean", "intrinsic reward"),
    ("coverage_knn_entropy", "coverage (k-NN entropy)"),
    ("action_saturation", "explorer saturation"),
];

/// The [`YARDSTICKS`] of a round.
fn run_yardsticks(m: &RoundMetrics) -> Vec<f64> {
    vec![
        m.mlm_loss_heldout,
        m.vs_copy_last(),
        m.next_state_k_heldout / m.copy_last_k_heldout,
        m.intrinsic_mean,
        m.coverage_knn_entropy,
        m.action_saturation,
    ]
}

/// Spec 6.3's pretraining table: each chosen variant's pretraining runs (one body), the [`YARDSTICKS`] of their last
/// round, IQM [95% CI] over seeds. Writes `pretrain.csv` and `config-pretrain-<variant>.toml`; returns the table.
fn yardsticks(c: Chosen) -> Result<String> {
    let (spec, args, out, runs) = (c.spec, c.args, c.out, c.runs);
    let (variants, steps) = (c.variants, c.steps);
    let task = c.tasks[0];
    let old = args.results.join(&spec.name);
    let pretrain_steps = args
        .pretrain_steps
        .or(spec.pretrain_steps)
        .expect("validated");
    let mut table = format!(
        "| variant | seeds | {} |\n|---|---:|{}\n",
        YARDSTICKS.map(|m| m.1).join(" | "),
        "---|".repeat(YARDSTICKS.len())
    );
    let mut csv = format!("variant,seed,{}\n", YARDSTICKS.map(|m| m.0).join(","));
    let committed_rows = csv_rows(&old.join(YARDSTICKS_CSV), |l| {
        let f: Vec<&str> = l.split(',').collect();
        Ok((
            f[0].to_string(),
            f[1].parse::<u64>()?,
            f[2..]
                .iter()
                .map(|x| x.parse::<f64>())
                .collect::<Result<Vec<_>, _>>()?,
        ))
    })
    .unwrap_or_default();
    for &variant in variants {
        let v = spec.variant(variant).expect("selected");
        let Some(name) = &v.pretrain else { continue };
        let mut per: Vec<Vec<f64>> = Vec::new();
        for seed in 0..spec.planned(args, v, task) {
            let p = plan(spec, args, &runs, task, variant, seed, steps)?;
            let pre = p.pre.as_ref().expect("a pretraining variant");
            let metrics = crate::experiment_pretrain::read_metrics(&pre.dir).ok();
            let got = metrics
                .filter(|_| pre.dir.join("buffer.json").exists())
                .and_then(|m| m.last().map(run_yardsticks));
            let (_, _, pt) = committed(spec, args, task, variant, seed);
            let got = got.or_else(|| {
                committed_rows
                    .iter()
                    .find(|r| r.0 == variant && r.1 == seed)
                    .filter(|_| recorded_pretrain_is(&pt, &pre.want))
                    .map(|r| r.2.clone())
            });
            let got = got.or_else(|| {
                super::explorers::committed_last_round(
                    &args.results.join("pretrain-explorers"),
                    (pre.body, &spec.pretrain[name].variant, seed),
                    &pre.want,
                )
                .map(|m| run_yardsticks(&m))
            });
            let Some(vals) = got else { continue };
            if per.is_empty() {
                std::fs::write(
                    out.join(format!("config-pretrain-{variant}.toml")),
                    portable_pretrain(&pre.want).to_toml(),
                )?;
            }
            let s: Vec<String> = vals.iter().map(|x| format!("{x:.5}")).collect();
            csv.push_str(&format!("{variant},{seed},{}\n", s.join(",")));
            per.push(vals);
        }
        let cells: Vec<String> = (0..YARDSTICKS.len())
            .map(|k| {
                let xs: Vec<f64> = per.iter().map(|p| p[k]).collect();
                if xs.is_empty() {
                    "-".into()
                } else {
                    let e = Entry::new("", variant, pretrain_steps, xs);
                    format!("{:.3} [{:.3}, {:.3}]", e.iqm, e.ci95[0], e.ci95[1])
                }
            })
            .collect();
        table.push_str(&format!(
            "| {variant} | {} | {} |\n",
            per.len(),
            cells.join(" | ")
        ));
    }
    std::fs::write(out.join(YARDSTICKS_CSV), csv)?;
    Ok(table)
}

/// A pretraining run whose explorer ends with saturation at or above this has collapsed ([`stability`]).
const COLLAPSE: f64 = 0.9;

/// Spec 7.3's stability table: per chosen variant and seed, the pretraining run's last round (held-out 1-step error
/// over copy-last, the explorer's saturation, whether it stopped on a non-finite value), whether the fine-tuning
/// run stopped on one, and whether the seed is stable (neither, saturation below [`COLLAPSE`], finished). Writes
/// `pretrain.csv` and `config-pretrain-<variant>.toml`; returns the table.
fn stability(c: Chosen) -> Result<String> {
    let (spec, args, out, runs) = (c.spec, c.args, c.out, c.runs);
    let (variants, steps) = (c.variants, c.steps);
    let task = c.tasks[0];
    let old = args.results.join(&spec.name).join(YARDSTICKS_CSV);
    let committed_rows = csv_rows(&old, |l| {
        let f: Vec<&str> = l.split(',').collect();
        Ok((
            f[0].to_string(),
            f[1].parse::<u64>()?,
            (f[2].parse::<f64>()?, f[3].parse::<f64>()?, f[4] == "true"),
        ))
    })
    .unwrap_or_default();
    let mut csv = String::from("variant,seed,next_state_vs_copy_last,action_saturation,diverged\n");
    let mut table = String::from(
        "| variant | seed | pretraining: 1-step error / copy-last | explorer saturation | stopped non-finite | \
         fine-tuning: stopped non-finite | stable |\n|---|---:|---:|---:|---|---|---|\n",
    );
    let yes = |b: bool| if b { "yes" } else { "no" };
    for &variant in variants {
        let v = spec.variant(variant).expect("selected");
        if v.pretrain.is_none() {
            continue;
        }
        for seed in 0..spec.planned(args, v, task) {
            let p = plan(spec, args, &runs, task, variant, seed, steps)?;
            let pre = p.pre.as_ref().expect("a pretraining variant");
            let from_run = crate::experiment_pretrain::read_metrics(&pre.dir)
                .ok()
                .and_then(|m| m.last().cloned())
                .map(|m| {
                    (
                        m.vs_copy_last(),
                        m.action_saturation,
                        pre.dir.join("diverged.json").exists(),
                    )
                });
            let (_, _, pt) = committed(spec, args, task, variant, seed);
            let got = from_run.or_else(|| {
                committed_rows
                    .iter()
                    .find(|r| r.0 == variant && r.1 == seed)
                    .filter(|_| recorded_pretrain_is(&pt, &pre.want))
                    .map(|r| r.2)
            });
            let Some((err, sat, nan)) = got else { continue };
            std::fs::write(
                out.join(format!("config-pretrain-{variant}.toml")),
                portable_pretrain(&pre.want).to_toml(),
            )?;
            let ft_nan = p.dir.join("diverged.json").exists();
            let done = p.dir.join("final_eval.json").exists()
                || carried(spec, args, task, variant, seed, steps, &p);
            csv.push_str(&format!("{variant},{seed},{err:.5},{sat:.5},{nan}\n"));
            let stable = if !nan && !ft_nan && sat < COLLAPSE && done {
                "yes"
            } else if !done && !ft_nan {
                "(not finished)"
            } else {
                "no"
            };
            table.push_str(&format!(
                "| {variant} | {seed} | {err:.3} | {sat:.3} | {} | {} | {stable} |\n",
                yes(nan),
                yes(ft_nan)
            ));
        }
    }
    std::fs::write(out.join(YARDSTICKS_CSV), csv)?;
    Ok(table)
}

/// The pretraining runs' yardsticks ([`yardsticks`]) or stability ([`stability`]).
const YARDSTICKS_CSV: &str = "pretrain.csv";

#[cfg(test)]
mod tests {
    use super::*;
    use bsp_pipeline::pretrain::PretrainConfig;

    /// A pretraining's yardsticks come from pretrain-explorers' committed CSV (by column name, last round) only when
    /// its recorded configuration is this one and the last round is the run's last.
    #[test]
    fn yardsticks_are_carried_from_pretrain_explorers_only_for_its_configuration() {
        let dir = std::env::temp_dir().join(format!("bsp-yardsticks-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let root = Path::new("/tmp/bsp-yardsticks-test");
        let pre = |extra: &[String]| {
            crate::experiment_pretrain::body_run(
                root,
                "walker",
                bsp_pipeline::pretrain::Algo::Ppo,
                "ppo",
                extra,
                1,
                16_000,
                &[],
            )
            .unwrap()
            .1
        };
        let want = pre(&[]);
        let rounds = want.rounds;
        let head = "body,variant,seed,round,step,dpt_updates,mlm_loss_train,mlm_loss_heldout,\
                    next_state_error_heldout,copy_last_error_heldout,next_state_k_heldout,copy_last_k_heldout,\
                    intrinsic_mean,intrinsic_std,action_saturation,coverage_knn_entropy,explained_variance,\
                    grad_norm,dead_end,time_limit,round_end,seconds";
        let row = |round: usize, mlm: f64| {
            format!("walker,ppo,1,{round},0,0,1,{mlm},2,8,5,20,3,1,0.25,40,NaN,NaN,0,8,0,1.0\n")
        };
        let csv = dir.join("walker-ppo-seed1.csv");
        std::fs::write(&csv, format!("{head}\n{}{}", row(1, 9.0), row(rounds, 0.5))).unwrap();
        let got = |seed, want: &PretrainConfig| {
            super::super::explorers::committed_last_round(&dir, ("walker", "ppo", seed), want)
                .map(|m| run_yardsticks(&m))
        };
        // No recorded configuration: nothing carried.
        assert_eq!(got(1, &want), None);
        std::fs::write(
            dir.join("config-walker-ppo.toml"),
            portable_pretrain(&want).to_toml(),
        )
        .unwrap();
        assert_eq!(got(1, &want), Some(vec![0.5, 0.25, 0.25, 3.0, 40.0, 0.25]));
        assert_eq!(got(2, &want), None, "no CSV of seed 2");
        // A run cut short (its last round is not the configuration's last) is not carried.
        std::fs::write(&csv, format!("{head}\n{}", row(rounds - 1, 0.5))).unwrap();
        assert_eq!(got(1, &want), None);
        // Another configuration (SimNorm off) is not carried either.
        std::fs::write(&csv, format!("{head}\n{}", row(rounds, 0.5))).unwrap();
        assert_eq!(got(1, &pre(&["dpt.simnorm=false".into()])), None);
        // And a cell pretrain-explorers does not run finds no files.
        assert!(
            super::super::explorers::committed_last_round(
                &dir,
                ("walker", "ppo-simnorm-off", 1),
                &want
            )
            .is_none()
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
