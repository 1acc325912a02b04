//! A pretraining-only spec (every variant `command = "pretrain"`; pretrain-explorers, spec 5.1): each cell, a body
//! of the spec's `bodies` x a variant that runs on it, is a `bsp pretrain` run per seed in
//! `RUNS/pretrain-explorers/<body>-<variant>-seedS` (unfinished runs resumed from their checkpoint, finished ones
//! kept if their configuration is this invocation's). The results: every round of every run (per-seed CSVs and
//! `rounds.csv`), `summary.json` (the held-out 1-step error in units of copy-last per cell and round), a plot per
//! stage-1 metric and body, the final round's table and the README from `report.readme`.
use super::{ExperimentSpec, algo_of, fill, overrides, placeholders};
use crate::experiment::ExperimentArgs;
use crate::experiment_pretrain::{body_run, pretrain_job, read_metrics, rounds_done};
use crate::jobs::run_jobs;
use anyhow::{Context, Result};
use bsp_pipeline::pretrain::{Algo, PretrainConfig, RoundMetrics};
use bsp_results::{Curve, Entry, plot, stage, write_summary};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The blocks a pretraining spec's `report.readme` may name.
pub const EXPLORER_BLOCKS: [&str; 11] = [
    "name", "command", "table", "seeds", "rounds", "steps", "updates", "std", "k", "knn", "states",
];

/// Checks a spec whose variants pretrain (past the checks every spec gets): bodies, not tasks; explorers and
/// overrides each body's preset takes; a README template of [`EXPLORER_BLOCKS`].
pub(super) fn validate(spec: &ExperimentSpec) -> Result<()> {
    anyhow::ensure!(
        spec.tasks.is_empty() && !spec.bodies.is_empty(),
        "a spec whose variants pretrain names `bodies`, not `tasks`"
    );
    for v in &spec.variants {
        let n = &v.name;
        anyhow::ensure!(
            v.command == "pretrain",
            "variants {n}: command {:?}; a spec's variants pretrain all or none",
            v.command
        );
        let algo = algo_of(&v.algo).with_context(|| format!("variants {n}"))?;
        for b in v.bodies.as_ref().unwrap_or(&spec.bodies) {
            anyhow::ensure!(
                spec.bodies.contains(b),
                "variants {n}: body {b} is not one of the spec's bodies ({})",
                spec.bodies.join(", ")
            );
            bsp_pipeline::pretrain::resolve(b, algo, None, &overrides(&v.set, None))
                .with_context(|| format!("variants {n} on {b}"))?;
        }
    }
    let template = spec.report.readme.as_deref().unwrap_or_default();
    anyhow::ensure!(
        !template.is_empty(),
        "report.readme: a pretraining spec's README template"
    );
    for w in placeholders(template) {
        anyhow::ensure!(
            EXPLORER_BLOCKS.contains(&w),
            "report.readme: no block {{{w}}}; a pretraining spec's blocks: {}",
            EXPLORER_BLOCKS.join(", ")
        );
    }
    Ok(())
}

/// One cell: its body, the explorer, the variant's name and its overrides of the body's preset.
#[derive(Clone)]
struct Cell<'a> {
    body: &'a str,
    algo: Algo,
    variant: &'a str,
    sets: Vec<String>,
}

impl Cell<'_> {
    fn name(&self) -> String {
        format!("{}-{}", self.body, self.variant)
    }
}

/// Every cell of the spec, body by body in `bodies`' order, the variants in theirs.
fn cells(spec: &ExperimentSpec) -> Result<Vec<Cell<'_>>> {
    let mut out = Vec::new();
    for body in &spec.bodies {
        for v in &spec.variants {
            if v.bodies.as_ref().is_some_and(|b| !b.contains(body)) {
                continue;
            }
            out.push(Cell {
                body,
                algo: algo_of(&v.algo)?,
                variant: &v.name,
                sets: overrides(&v.set, None),
            });
        }
    }
    Ok(out)
}

/// The `bsp pretrain` run of `cell` and `seed` at `steps` environment steps with the user's `--set`s: its
/// directory, configuration, overrides and rounds.
fn cell_run(
    args: &ExperimentArgs,
    cell: &Cell,
    seed: u64,
    steps: usize,
) -> Result<(PathBuf, PretrainConfig, Vec<String>, usize)> {
    body_run(
        &args.runs,
        cell.body,
        cell.algo,
        cell.variant,
        &cell.sets,
        seed,
        steps,
        &args.sets,
    )
}

/// The cells `--cells` selects, in its order (all without it); an unknown name is an error listing the known ones.
/// For a pretraining spec `--cells` chooses the results' cells too (the command records it).
fn selected<'a>(args: &ExperimentArgs, all: &[Cell<'a>]) -> Result<Vec<Cell<'a>>> {
    if args.cells.is_empty() {
        return Ok(all.to_vec());
    }
    args.cells
        .iter()
        .map(|want| {
            all.iter()
                .find(|c| &c.name() == want)
                .cloned()
                .with_context(|| {
                    format!(
                        "unknown cell {want:?}; the cells: {}",
                        all.iter().map(Cell::name).collect::<Vec<_>>().join(", ")
                    )
                })
        })
        .collect()
}

/// `bsp experiment` on a pretraining spec: the runs not finished, then the results.
pub(super) fn run(args: &ExperimentArgs, spec: &ExperimentSpec) -> Result<()> {
    let name = spec.name.as_str();
    let seeds = args.seeds.unwrap_or(spec.seeds);
    anyhow::ensure!(
        seeds >= 1 && args.jobs >= 1,
        "need --seeds >= 1 and --jobs >= 1"
    );
    anyhow::ensure!(
        args.sitting_seeds.is_none()
            && args.sac_sets.is_empty()
            && args.ppo_sets.is_empty()
            && args.tasks.is_empty()
            && args.variants.is_empty()
            && args.pretrain_sets.is_empty()
            && args.pretrain_steps.is_none(),
        "{name} takes --seeds, --steps, --cells, --set (the pretraining runs'), --jobs and --collect-only"
    );
    let steps = args.steps.unwrap_or(spec.steps);
    let runs = args.runs.join(crate::experiment_pretrain::NAME);
    std::fs::create_dir_all(&runs)?;
    let runs = runs.canonicalize()?;
    let all = cells(spec)?;
    let cells = selected(args, &all)?;
    let mut jobs = Vec::new();
    let mut rounds = 0;
    for cell in &cells {
        for seed in 0..seeds {
            let (dir, want, sets, r) = cell_run(args, cell, seed, steps)?;
            rounds = r;
            if args.collect_only {
                continue;
            }
            let label = format!("{} {} seed {seed}", cell.body, cell.variant);
            jobs.extend(pretrain_job(
                &dir,
                &want,
                cell.algo.name(),
                &sets,
                label,
                rounds,
            )?);
        }
    }
    run_jobs(name, "rounds", jobs, args.jobs, rounds_done)?;
    aggregate(args, spec, &cells, &runs, seeds, steps, rounds)
}

/// The last round of seed `seed` of the cell (`body`, `variant`) a pretraining spec committed under `dir`
/// (`<body>-<variant>-seedS.csv`), when the cell's recorded `config-<body>-<variant>.toml` is `want` (seed aside)
/// and that round is the run's last (`want.rounds`). A cell the spec does not run has no such files.
pub(super) fn committed_last_round(
    dir: &Path,
    (body, variant, seed): (&str, &str, u64),
    want: &PretrainConfig,
) -> Option<RoundMetrics> {
    let config = dir.join(format!("config-{body}-{variant}.toml"));
    if !crate::experiment::recorded_pretrain_is(&config, want) {
        return None;
    }
    let rounds =
        read_committed_rounds(&dir.join(format!("{body}-{variant}-seed{seed}.csv"))).ok()?;
    rounds.last().filter(|m| m.round == want.rounds).cloned()
}

/// The per-seed CSVs' columns (and `rounds.csv`'s).
const HEADER: &str = "body,variant,seed,round,step,dpt_updates,mlm_loss_train,mlm_loss_heldout,\
                      next_state_error_heldout,copy_last_error_heldout,next_state_k_heldout,copy_last_k_heldout,\
                      intrinsic_mean,intrinsic_std,action_saturation,coverage_knn_entropy,explained_variance,\
                      grad_norm,dead_end,time_limit,round_end,seconds";

/// A round as a line of the per-seed CSV ([`HEADER`]).
fn csv_row(body: &str, variant: &str, seed: u64, m: &RoundMetrics) -> String {
    format!(
        "{body},{variant},{seed},{},{},{},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.4},{:.4},{:.4},{},{},{},{:.1}\n",
        m.round,
        m.step,
        m.dpt_updates,
        m.mlm_loss_train,
        m.mlm_loss_heldout,
        m.next_state_error_heldout,
        m.copy_last_error_heldout,
        m.next_state_k_heldout,
        m.copy_last_k_heldout,
        m.intrinsic_mean,
        m.intrinsic_std,
        m.action_saturation,
        m.coverage_knn_entropy,
        metric(m, "explained_variance"),
        metric(m, "grad_norm"),
        m.truncations["dead_end"],
        m.truncations["time_limit"],
        m.truncations["round_end"],
        m.seconds.total
    )
}

/// A line of a per-seed CSV as a round (what the CSV does not hold stays empty). A run's rounds go through
/// [`csv_row`] and back, so that a seed gives the same results whether it is read from its run directory or
/// carried from its committed CSV.
fn parse_row(path: &Path, l: &str) -> Result<RoundMetrics> {
    let f: Vec<&str> = l.split(',').collect();
    anyhow::ensure!(f.len() == 22, "{}: malformed line {l:?}", path.display());
    let x = |i: usize| -> Result<f64> { Ok(f[i].parse::<f64>()?) };
    let n = |i: usize| -> Result<usize> { Ok(f[i].parse::<usize>()?) };
    let agent = |i: usize| -> Result<serde_json::Value> {
        let v = x(i)?;
        Ok(if v.is_nan() {
            serde_json::Value::Null
        } else {
            serde_json::json!(v)
        })
    };
    Ok(RoundMetrics {
        round: n(3)?,
        step: n(4)?,
        dpt_updates: n(5)?,
        mlm_loss_train: x(6)?,
        dpt_loss_train: f64::NAN,
        mlm_loss_heldout: x(7)?,
        next_state_error_heldout: x(8)?,
        copy_last_error_heldout: x(9)?,
        next_state_k_heldout: x(10)?,
        copy_last_k_heldout: x(11)?,
        intrinsic_mean: x(12)?,
        intrinsic_std: x(13)?,
        intrinsic_max: f64::NAN,
        task_mix: Default::default(),
        truncations: [
            ("dead_end", n(18)?),
            ("time_limit", n(19)?),
            ("round_end", n(20)?),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect(),
        action_saturation: x(14)?,
        coverage_knn_entropy: x(15)?,
        buffer_transitions: 0,
        buffer_episodes: 0,
        buffer_evicted: 0,
        agent: serde_json::json!({ "explained_variance": agent(16)?, "grad_norm": agent(17)? }),
        seconds: bsp_pipeline::pretrain::Seconds {
            total: x(21)?,
            ..Default::default()
        },
    })
}

/// A committed per-seed CSV's rounds.
fn read_committed_rounds(path: &Path) -> Result<Vec<RoundMetrics>> {
    bsp_results::seeds::csv_rows(path, |l| parse_row(path, l))
}

/// A seed's rounds and its configuration file: from its run directory when it finished, else the seed an earlier
/// sitting committed (`<body>-<variant>-seedS.csv`) when the committed `config-<body>-<variant>.toml` is this
/// invocation's configuration (seed aside).
fn seed_metrics(
    args: &ExperimentArgs,
    spec: &ExperimentSpec,
    cell: &Cell,
    seed: u64,
    steps: usize,
    dir: &Path,
) -> Result<(Vec<RoundMetrics>, PathBuf)> {
    let (body, variant) = (cell.body, cell.variant);
    if dir.join("buffer.json").exists() {
        let ms = read_metrics(dir)?
            .iter()
            .map(|m| parse_row(dir, csv_row(body, variant, seed, m).trim_end()))
            .collect::<Result<_>>()?;
        return Ok((ms, dir.join("config.toml")));
    }
    let old = args.results.join(&spec.name);
    let config = old.join(format!("config-{body}-{variant}.toml"));
    let want = cell_run(args, cell, seed, steps)?.1;
    let same = crate::experiment::recorded_pretrain_is(&config, &want);
    let csv = old.join(format!("{body}-{variant}-seed{seed}.csv"));
    anyhow::ensure!(
        same && csv.exists(),
        "{body}-{variant} seed {seed}: no finished run directory ({}) and no committed seed of this configuration \
         in {}",
        dir.display(),
        old.display()
    );
    Ok((read_committed_rounds(&csv)?, config))
}

/// One metric of a round, by name.
fn metric(m: &RoundMetrics, name: &str) -> f64 {
    match name {
        "intrinsic_mean" => m.intrinsic_mean,
        "mlm_loss_train" => m.mlm_loss_train,
        "mlm_loss_heldout" => m.mlm_loss_heldout,
        "next_state_error_heldout" => m.next_state_error_heldout,
        "next_state_ratio" => m.vs_copy_last(),
        "k_step_ratio" => m.next_state_k_heldout / m.copy_last_k_heldout,
        "explained_variance" => m.agent["explained_variance"].as_f64().unwrap_or(f64::NAN),
        "grad_norm" => m.agent["grad_norm"].as_f64().unwrap_or(f64::NAN),
        "action_saturation" => m.action_saturation,
        "coverage_knn_entropy" => m.coverage_knn_entropy,
        _ => unreachable!("known metric"),
    }
}

/// (file stem, metric, title, y axis) of every plot, each drawn per body.
const PLOTS: [(&str, &str, &str, &str); 9] = [
    (
        "intrinsic",
        "intrinsic_mean",
        "intrinsic reward = DPT next-state error on the agent's own transitions (Figure 4)",
        "mean raw intrinsic reward per transition",
    ),
    (
        "mlm_loss",
        "mlm_loss_train",
        "DPT masked-reconstruction loss (train batches)",
        "MLM loss",
    ),
    (
        "mlm_loss_heldout",
        "mlm_loss_heldout",
        "DPT masked-reconstruction loss on held-out random-policy data",
        "MLM loss",
    ),
    (
        "heldout_next_state",
        "next_state_ratio",
        "held-out 1-step next-state error / copy-last",
        "error in units of copy-last",
    ),
    (
        "heldout_k_step",
        "k_step_ratio",
        "held-out k-step open-loop next-state error / copy-last at k",
        "error in units of copy-last",
    ),
    (
        "action_saturation",
        "action_saturation",
        "share of action components with |a| >= 0.99 (Figure 5)",
        "saturated fraction",
    ),
    (
        "coverage",
        "coverage_knn_entropy",
        "state coverage: k-NN entropy of the round's states",
        "entropy estimate (nats)",
    ),
    (
        "explained_variance",
        "explained_variance",
        "PPO explorer: explained variance of its value function",
        "explained variance",
    ),
    (
        "grad_norm",
        "grad_norm",
        "PPO explorer: gradient norm before clipping",
        "global grad norm",
    ),
];

fn aggregate(
    args: &ExperimentArgs,
    spec: &ExperimentSpec,
    cells: &[Cell],
    runs: &Path,
    seeds: u64,
    steps: usize,
    rounds: usize,
) -> Result<()> {
    let name = spec.name.as_str();
    let mut command = match &spec.file {
        None => format!("bsp experiment {name}"),
        Some(file) => format!("bsp experiment --spec {file}"),
    };
    command.push_str(&format!(" --seeds {seeds} --steps {steps}"));
    if !args.cells.is_empty() {
        command.push_str(&format!(" --cells {}", args.cells.join(",")));
    }
    for x in &args.sets {
        command.push_str(&format!(" --set {x}"));
    }
    command.push_str(&format!(" --results {}", args.results.display()));
    let staged = stage(&args.results.join(name), name, &command, args.force)?;
    let out = staged.dir.clone();
    let mut long = format!("{HEADER}\n");
    // (body, variant) -> per seed metrics
    let mut all: Vec<(&str, &str, Vec<Vec<RoundMetrics>>)> = Vec::new();
    for cell in cells {
        let (body, variant) = (cell.body, cell.variant);
        let mut per = Vec::new();
        for seed in 0..seeds {
            let dir = runs.join(format!("{body}-{variant}-seed{seed}"));
            let (ms, config) = seed_metrics(args, spec, cell, seed, steps, &dir)?;
            anyhow::ensure!(
                ms.len() == rounds,
                "{} has {} of {rounds} rounds",
                dir.display(),
                ms.len()
            );
            let mut csv = format!("{HEADER}\n");
            for m in &ms {
                let row = csv_row(body, variant, seed, m);
                csv.push_str(&row);
                long.push_str(&row);
            }
            std::fs::write(out.join(format!("{body}-{variant}-seed{seed}.csv")), csv)?;
            if seed == 0 {
                std::fs::copy(&config, out.join(format!("config-{body}-{variant}.toml")))?;
            }
            per.push(ms);
        }
        all.push((body, variant, per));
    }
    std::fs::write(out.join("rounds.csv"), long)?;
    let entries_of =
        |per: &[Vec<RoundMetrics>], body: &str, variant: &str, name: &str| -> Vec<Entry> {
            (0..rounds)
                .map(|r| {
                    Entry::new(
                        body,
                        variant,
                        per[0][r].step,
                        per.iter().map(|ms| metric(&ms[r], name)).collect(),
                    )
                })
                .collect()
        };
    let mut summary = Vec::new();
    for (body, variant, per) in &all {
        summary.extend(entries_of(per, body, variant, "next_state_ratio"));
    }
    write_summary(&out, name, &command, &summary)?;
    for (stem, metric_name, title, y) in PLOTS {
        for body in spec.bodies.iter().map(String::as_str) {
            let curves: Vec<Curve> = all
                .iter()
                .filter(|(b, _, _)| *b == body)
                .filter(|(_, v, _)| {
                    !matches!(metric_name, "explained_variance" | "grad_norm") || *v == "ppo"
                })
                .map(|(b, v, per)| {
                    let e = entries_of(per, b, v, metric_name);
                    let refs: Vec<&Entry> = e.iter().collect();
                    Curve::from_entries(v, &refs, true)
                })
                .collect();
            if curves.is_empty() {
                continue;
            }
            plot(
                &out.join(format!("{stem}_{body}")),
                &format!("{body}: {title}"),
                y,
                &curves,
            )?;
        }
    }
    // The table of final values.
    let mut table = String::from(
        "| body | explorer | 1-step error / copy-last | k-step / copy-last | 1-step error | copy-last | held-out MLM \
         loss | intrinsic reward (raw) | saturation | coverage (nats) | PPO explained variance | dead-end truncations |\n\
         |---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for (body, variant, per) in &all {
        let f = |name: &str| {
            let e = Entry::new(
                body,
                variant,
                steps,
                per.iter()
                    .map(|ms| metric(ms.last().unwrap(), name))
                    .collect(),
            );
            if e.iqm.is_nan() {
                return "-".to_string();
            }
            format!("{:.3} [{:.3}, {:.3}]", e.iqm, e.ci95[0], e.ci95[1])
        };
        let copy = per
            .iter()
            .map(|ms| ms.last().unwrap().copy_last_error_heldout)
            .sum::<f64>()
            / per.len() as f64;
        let dead: usize = per
            .iter()
            .flat_map(|ms| ms.iter().map(|m| m.truncations["dead_end"]))
            .sum();
        table.push_str(&format!(
            "| {body} | {variant} | {} | {} | {} | {copy:.2} | {} | {} | {} | {} | {} | {dead} |\n",
            f("next_state_ratio"),
            f("k_step_ratio"),
            f("next_state_error_heldout"),
            f("mlm_loss_heldout"),
            f("intrinsic_mean"),
            f("action_saturation"),
            f("coverage_knn_entropy"),
            f("explained_variance"),
        ));
    }
    // The probe and the random control as the first cell's seed 0 recorded them (copied into the results).
    let first = all
        .first()
        .and_then(|(b, v, _)| {
            let text = std::fs::read_to_string(out.join(format!("config-{b}-{v}.toml"))).ok()?;
            PretrainConfig::parse(&text, &[]).ok()
        })
        .context("no recorded configuration to describe")?;
    let (k, knn, states) = (first.probe.k, first.probe.knn, first.probe.coverage_states);
    let std = first.ppo.log_std_init.exp();
    let updates = all[0].2[0].last().map_or(0, |m| m.dpt_updates);
    let blocks: BTreeMap<&str, String> = [
        ("name", name.to_string()),
        ("command", command.clone()),
        ("table", table),
        ("seeds", seeds.to_string()),
        ("rounds", rounds.to_string()),
        ("steps", steps.to_string()),
        ("updates", updates.to_string()),
        ("std", format!("{std:.3}")),
        ("k", k.to_string()),
        ("knn", knn.to_string()),
        ("states", states.to_string()),
    ]
    .into_iter()
    .collect();
    let readme = fill(spec.report.readme.as_deref().expect("validated"), &blocks);
    let out = staged.commit(readme)?;
    println!("{name}: results in {}", out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEC: &str = r##"
name = "p"
bodies = ["walker"]
steps = 16000
seeds = 2
[[variants]]
name = "ppo"
command = "pretrain"
algo = "ppo"
set = { "ppo.epochs" = 2 }
[report]
readme = "# {name} {table}"
"##;

    #[test]
    fn a_pretraining_spec_is_checked_by_name() {
        let spec = ExperimentSpec::parse(SPEC, "p.toml").unwrap();
        assert!(spec.is_pretraining());
        assert_eq!(
            cells(&spec)
                .unwrap()
                .iter()
                .map(Cell::name)
                .collect::<Vec<_>>(),
            ["walker-ppo"]
        );
        // A line a case: what the spec has | what it gets instead | what the error names.
        let cases = r#"
algo = "ppo" | algo = "sac" | one of ppo, ddpg, random
[report] | [[variants]]\nname = "sac"\ncommand = "train"\nalgo = "sac"\n[report] | pretrain all or none
set = { "ppo.epochs" = 2 } | set = { "ppo.epoch" = 2 } | variants ppo on walker
set = { "ppo.epochs" = 2 } | bodies = ["cheetah"] | body cheetah is not one of
{table} | {tables} | no block {tables}
bodies = ["walker"] | tasks = ["walker-run"] | names `bodies`, not `tasks`"#;
        for case in cases.lines().skip(1) {
            let c: Vec<String> = case.split(" | ").map(|x| x.replace("\\n", "\n")).collect();
            let text = SPEC.replacen(&c[0], &c[1], 1);
            let e = format!("{:#}", ExperimentSpec::parse(&text, "p.toml").unwrap_err());
            assert!(e.contains(&c[2]), "{}: {e}", c[1]);
        }
    }
}
