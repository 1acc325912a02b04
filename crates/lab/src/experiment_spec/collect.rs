//! Collecting a spec experiment: its runs' (or the committed seeds') evaluations into the results contract, the
//! README's tables and comparisons, and stage 1's table.
use super::{ExperimentSpec, carried, committed, plan};
use crate::aggregate::probability_of_improvement;
use crate::experiment::{
    ExperimentArgs, command_tail, commit_results, portable_pretrain, portable_sac, read_evals,
    read_result_csv, reading_placeholder, recorded_pretrain_is, seed_entries, write_result_csv,
};
use crate::results::{Curve, Entry, plot, stage, write_summary};
use anyhow::Result;
use std::collections::BTreeMap;
use std::path::Path;

/// One cell's seeds that are missing: (task, variant, seeds).
type Missing<'a> = Vec<(&'a str, &'a str, Vec<u64>)>;

pub(super) fn collect(
    spec: &ExperimentSpec,
    args: &ExperimentArgs,
    runs: &Path,
    tasks: &[&str],
    variants: &[&str],
    steps: usize,
) -> Result<()> {
    let name = spec.name.as_str();
    let mut command = format!("bsp experiment {name}");
    if let Some(n) = args.seeds {
        command.push_str(&format!(" --seeds {n}"));
    }
    command.push_str(&format!(" --steps {steps}"));
    if !args.tasks.is_empty() {
        command.push_str(&format!(" --tasks {}", tasks.join(",")));
    }
    if !args.variants.is_empty() {
        command.push_str(&format!(" --variants {}", variants.join(",")));
    }
    command.push_str(&command_tail(args));
    let staged = stage(&args.results.join(name), name, &command, args.force)?;
    let out = staged.dir.clone();
    let mut entries: Vec<Entry> = Vec::new();
    let mut missing: Missing = Vec::new();
    let mut tables = String::new();
    let mut poi_rows = Vec::new();
    let mut poi_md = String::from(
        "| task | x | y | step | P(x > y) [95% CI] | IQM x | IQM y |\n|---|---|---|---:|---|---:|---:|\n",
    );
    let at = |es: &[Entry], s: usize| es.iter().find(|e| e.step == s).cloned();
    for &task in tasks {
        let mut curves = Vec::new();
        let mut by_variant: Vec<(&str, Vec<Entry>)> = Vec::new();
        for &variant in variants {
            let mut evals = Vec::new();
            for seed in 0..spec.planned(args, spec.variant(variant).expect("selected")) {
                let p = plan(spec, args, runs, task, variant, seed, steps)?;
                let (csv, ft, pt) = committed(spec, args, task, variant, seed);
                let config = out.join(format!("config-{task}-{variant}.toml"));
                let pconfig = out.join(format!("config-pretrain-{task}-{variant}.toml"));
                let ev = if p.dir.join("final_eval.json").exists() {
                    Some(read_evals(&p.dir.join("eval.csv"))?)
                } else if carried(spec, args, task, variant, seed, steps, &p) {
                    if !config.exists() {
                        std::fs::copy(&ft, &config)?;
                        if p.pre.is_some() {
                            std::fs::copy(&pt, &pconfig)?;
                        }
                    }
                    Some(read_result_csv(&csv)?)
                } else {
                    None
                };
                let Some(ev) = ev else {
                    match missing.last_mut() {
                        Some((t, v, list)) if *t == task && *v == variant => list.push(seed),
                        _ => missing.push((task, variant, vec![seed])),
                    }
                    continue;
                };
                std::fs::write(&config, portable_sac(&p.want).to_toml())?;
                if let Some(pre) = &p.pre {
                    std::fs::write(&pconfig, portable_pretrain(&pre.want).to_toml())?;
                }
                write_result_csv(&out.join(format!("{task}-{variant}-seed{seed}.csv")), &ev)?;
                evals.push(ev);
            }
            let es = seed_entries(task, variant, &evals);
            if !es.is_empty() {
                curves.push(Curve::from_entries(
                    variant,
                    &es.iter().collect::<Vec<_>>(),
                    true,
                ));
            }
            by_variant.push((variant, es));
        }
        if !curves.is_empty() {
            plot(
                &out.join(format!("learning_curve_{task}")),
                &format!("{task}: {} (IQM, 95% CI)", spec.report.plot_title),
                "eval return",
                &curves,
            )?;
        }
        tables.push_str(&format!(
            "\n### {task}\n\n| variant | {} |\n|---|{}\n",
            spec.eval_at
                .iter()
                .map(|s| format!("{}k", s / 1000))
                .collect::<Vec<_>>()
                .join(" | "),
            "---|".repeat(spec.eval_at.len())
        ));
        for (v, es) in &by_variant {
            let cells: Vec<String> = spec
                .eval_at
                .iter()
                .map(|&s| {
                    at(es, s).map_or("-".into(), |e| {
                        format!(
                            "{:.1} [{:.1}, {:.1}] ({})",
                            e.iqm, e.ci95[0], e.ci95[1], e.seeds
                        )
                    })
                })
                .collect();
            tables.push_str(&format!("| {v} | {} |\n", cells.join(" | ")));
        }
        for [x, y] in &spec.report.compare {
            let (Some(xs), Some(ys)) = (
                by_variant.iter().find(|v| v.0 == x),
                by_variant.iter().find(|v| v.0 == y),
            ) else {
                continue;
            };
            for &s in &spec.compare_at {
                let (Some(a), Some(b)) = (at(&xs.1, s), at(&ys.1, s)) else {
                    continue;
                };
                let (p, ci) = probability_of_improvement(&a.per_seed, &b.per_seed, s as u32);
                poi_md.push_str(&format!(
                    "| {task} | {x} | {y} | {}k | {p:.2} [{:.2}, {:.2}] | {:.1} | {:.1} |\n",
                    s / 1000,
                    ci[0],
                    ci[1],
                    a.iqm,
                    b.iqm
                ));
                poi_rows.push(serde_json::json!({
                    "task": task, "x": x, "y": y, "step": s, "probability_of_improvement": p,
                    "ci95": ci, "iqm_x": a.iqm, "iqm_y": b.iqm,
                }));
            }
        }
        entries.extend(by_variant.into_iter().flat_map(|v| v.1));
    }
    write_summary(&out, name, &command, &entries)?;
    std::fs::write(
        out.join("comparisons.json"),
        serde_json::to_string_pretty(
            &serde_json::json!({ "probability_of_improvement": poi_rows }),
        )?,
    )?;
    let stage1 = if spec.report.pretraining {
        pretraining_table(spec, args, &out, tasks, variants, steps)?
    } else {
        String::new()
    };
    let status = status(spec, &command, tasks, variants, &missing);
    let keep = reading_placeholder(&staged);
    let plan = match args.seeds {
        Some(n) => format!("{n} (`--seeds`)"),
        None => spec.report.plan.clone(),
    };
    let pretrain_steps = args
        .pretrain_steps
        .or(spec.pretrain_steps)
        .map_or("-".to_string(), |s| s.to_string());
    let intro = spec
        .report
        .intro
        .replace("{steps}", &steps.to_string())
        .replace("{pretrain_steps}", &pretrain_steps)
        .replace("{plan}", &plan);
    let pretrain_files = if spec.pretrain.is_empty() {
        ""
    } else {
        " and `config-pretrain-<task>-<variant>.toml`"
    };
    let readme = format!(
        "# {name}\n\n{intro}\n\nCommand: `{command}`\n\n{status}\n\n## Eval return, IQM [95% CI] (seeds)\n{tables}\n\
         ## Probability of improvement (rliable's, 95% bootstrap interval; also in `comparisons.json`)\n\n{poi_md}\n{stage1}\
         Files: `<task>-<variant>-seedS.csv` (step, mean return, the 10 episodes' returns), `summary.json`, \
         `comparisons.json`, `learning_curve_<task>.png`/`.svg`, `config-<task>-<variant>.toml`{pretrain_files} \
         (the recorded configurations, seed 0 and run paths left out: a later sitting carries a committed seed \
         only when they are its own).\n{keep}"
    );
    commit_results(staged, readme, name, missing.is_empty())
}

/// Stage 1's held-out next-state error at its final round, per pretraining run the chosen variants read: the run
/// directories' `metrics.jsonl`, else the rows an earlier sitting committed in `pretraining.csv` for a pretraining
/// of this configuration. Writes `pretraining.csv` and returns the README's section.
fn pretraining_table(
    spec: &ExperimentSpec,
    args: &ExperimentArgs,
    out: &Path,
    tasks: &[&str],
    variants: &[&str],
    steps: usize,
) -> Result<String> {
    let old = std::fs::read_to_string(args.results.join(&spec.name).join(PRETRAINING_CSV))
        .unwrap_or_default();
    let runs = std::path::absolute(&args.runs)?;
    // (pretraining, body, seed) -> (rounds, 1-step ratio, k-step ratio)
    let mut rows: BTreeMap<(String, String, u64), (usize, f64, f64)> = BTreeMap::new();
    for &task in tasks {
        for &variant in variants {
            let v = spec.variant(variant).expect("selected");
            let Some(name) = &v.pretrain else { continue };
            for seed in 0..spec.planned(args, v) {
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
                        crate::experiment::committed_precision(
                            m.next_state_error_heldout / m.copy_last_error_heldout,
                        ),
                        crate::experiment::committed_precision(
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

/// The pretraining runs' final held-out errors ([`pretraining_table`]).
const PRETRAINING_CSV: &str = "pretraining.csv";

/// The README's line on what is complete, what is not run yet and what this collect left out.
fn status(
    spec: &ExperimentSpec,
    command: &str,
    tasks: &[&str],
    variants: &[&str],
    missing: &Missing,
) -> String {
    let unbuilt = spec
        .report
        .unbuilt
        .as_ref()
        .map_or(String::new(), |u| format!(" Not built yet: {u}."));
    let left_out: Vec<&str> = spec
        .tasks
        .iter()
        .map(String::as_str)
        .chain(spec.variant_names())
        .filter(|x| !tasks.contains(x) && !variants.contains(x))
        .collect();
    if missing.is_empty() && left_out.is_empty() {
        return format!("Complete for its arms.{unbuilt}");
    }
    let mut s = String::from("**Partial**");
    if !missing.is_empty() {
        s.push_str(&format!(
            ": `{}` without `--collect-only` runs the rest; not run yet: {}",
            command.replace(" --collect-only", ""),
            missing
                .iter()
                .map(|(t, v, list)| format!(
                    "{t} {v} seed{} {}",
                    if list.len() > 1 { "s" } else { "" },
                    list.iter()
                        .map(|x| x.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
                .collect::<Vec<_>>()
                .join("; ")
        ));
    }
    if !left_out.is_empty() {
        s.push_str(&format!(
            "; this collect leaves out (--tasks / --variants): {}",
            left_out.join(", ")
        ));
    }
    format!("{s}.{unbuilt}")
}
