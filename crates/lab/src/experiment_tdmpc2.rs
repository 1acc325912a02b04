//! `bsp experiment tdmpc2-walker`: TD-MPC2 from scratch (`bsp train --algo tdmpc2`, the preset
//! `configs/tdmpc2/<task>.toml`: the authors' DMC settings at their 1M model size, MPPI at their planning defaults)
//! on walker-stand and walker-walk (`--tasks` adds walker-run), 3 seeds x 100k environment steps, evaluated every
//! 10k on 10 episodes, beside the authors' published per-seed results (`anchors/tdmpc2-results/tdmpc2`). Seeds run
//! seed-major (every task's seed 0 first), resumable across sittings; `--collect-only` writes the results from
//! whatever evaluations the runs have reached, a seed counted at a step once it was evaluated there, and the
//! README marks the cells that are partial.
use crate::experiment::{ExperimentArgs, last_step, read_evals, recorded_config};
use crate::jobs::{Job, run_args_of, run_jobs};
use anyhow::{Context, Result};
use bsp_agents::tdmpc2::TdRunConfig;
use bsp_results::{Curve, Entry, plot, stage, write_summary};
use std::path::{Path, PathBuf};

const NAME: &str = "tdmpc2-walker";
const VARIANT: &str = "tdmpc2";
const STEPS: usize = 100_000;

fn tasks(args: &ExperimentArgs) -> Vec<String> {
    if args.tasks.is_empty() {
        vec!["walker-stand".into(), "walker-walk".into()]
    } else {
        args.tasks.clone()
    }
}

/// The configuration of one seed, and the `bsp train` arguments that start it.
fn seed_config(
    args: &ExperimentArgs,
    task: &str,
    seed: u64,
    steps: usize,
    dir: &Path,
) -> Result<(TdRunConfig, Vec<String>)> {
    let preset = bsp_agents::presets::preset("tdmpc2", task).with_context(|| {
        format!("no TD-MPC2 preset for {task} (walker-stand, walker-walk, walker-run)")
    })?;
    let mut sets = vec![format!("seed={seed}"), format!("total_steps={steps}")];
    sets.extend(args.sets.iter().cloned());
    let mut want_sets = vec![format!("env.task={task:?}")];
    want_sets.extend(sets.iter().cloned());
    let want = TdRunConfig::parse(preset, &want_sets)
        .with_context(|| format!("the configuration of {task} seed {seed} (--set)"))?;
    let fresh =
        crate::experiment::bsp_args(&["train", "--algo", "tdmpc2", "--task", task], dir, sets);
    Ok((want, fresh))
}

fn run_dir(runs: &Path, task: &str, seed: u64) -> PathBuf {
    runs.join(format!("{task}-{VARIANT}-seed{seed}"))
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    anyhow::ensure!(
        args.pretrain_steps.is_none()
            && !args.no_baseline
            && args.variants.is_empty()
            && args.sitting_seeds.is_none()
            && args.sac_sets.is_empty()
            && args.pretrain_sets.is_empty()
            && args.cells.is_empty(),
        "tdmpc2-walker takes --tasks, --seeds, --steps, --set, --jobs and --collect-only"
    );
    let seeds = args.seeds.unwrap_or(3);
    anyhow::ensure!(
        seeds >= 1 && args.jobs >= 1,
        "need --seeds >= 1 and --jobs >= 1"
    );
    let steps = args.steps.unwrap_or(STEPS);
    let runs = args.runs.join(NAME);
    std::fs::create_dir_all(&runs)?;
    let tasks = tasks(args);
    if !args.collect_only {
        let mut jobs = Vec::new();
        for seed in 0..seeds {
            for task in &tasks {
                let dir = run_dir(&runs, task, seed);
                let (want, fresh) = seed_config(args, task, seed, steps, &dir)?;
                let label = format!("{task} {VARIANT} seed {seed}");
                let Some(a) =
                    run_args_of(&dir, &want, |t| TdRunConfig::parse(t, &[]), &label, fresh)?
                else {
                    continue;
                };
                jobs.push(Job {
                    program: None,
                    label,
                    log: runs.join(format!("{task}-{VARIANT}-seed{seed}.log")),
                    dir,
                    args: a,
                    total: steps as u64,
                });
            }
        }
        run_jobs(NAME, "steps", jobs, args.jobs, |d| last_step(d) as u64)?;
    }
    collect(args, &runs, &tasks, seeds, steps)
}

/// Seconds of planning and of updates a run has logged so far, and its decisions.
fn costs(dir: &Path) -> (f64, f64, usize) {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap_or_default();
    let (mut p, mut u, mut step) = (0.0, 0.0, 0);
    for l in text.lines() {
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(l) {
            p += v["plan_seconds"].as_f64().unwrap_or(0.0);
            u += v["update_seconds"].as_f64().unwrap_or(0.0);
            step = v["step"].as_u64().unwrap_or(0) as usize;
        }
    }
    (p, u, step)
}

/// The authors' returns at `step` (one per seed), from the anchors.
fn published(task: &str, step: usize) -> Vec<f64> {
    let path = bsp_core::repo_root().join(format!("anchors/tdmpc2-results/tdmpc2/{task}.csv"));
    crate::experiment::csv_rows(&path, |l| {
        let f: Vec<&str> = l.split(',').collect();
        Ok((f[0].parse::<usize>()?, f[1].parse::<f64>()?))
    })
    .unwrap_or_default()
    .into_iter()
    .filter(|(s, _)| *s == step)
    .map(|(_, r)| r)
    .collect()
}

fn collect(
    args: &ExperimentArgs,
    runs: &Path,
    tasks: &[String],
    seeds: u64,
    steps: usize,
) -> Result<()> {
    let mut command = format!("bsp experiment {NAME} --seeds {seeds} --steps {steps}");
    if !args.tasks.is_empty() {
        command.push_str(&format!(" --tasks {}", args.tasks.join(",")));
    }
    for x in &args.sets {
        command.push_str(&format!(" --set {x}"));
    }
    command.push_str(&format!(" --results {}", args.results.display()));
    let staged = stage(&args.results.join(NAME), NAME, &command, args.force)?;
    let out = staged.dir.clone();
    let mut entries = Vec::new();
    let mut table = String::new();
    let mut partial = Vec::new();
    let mut cost_lines = Vec::new();
    let mut settings = String::new();
    let mut long = String::from("task,variant,seed,step,eval_return\n");
    for task in tasks {
        let mut curves: Vec<(u64, Vec<(usize, f64)>)> = Vec::new();
        for seed in 0..seeds {
            let dir = run_dir(runs, task, seed);
            // The run directory's evaluations, else the seed an earlier sitting committed with this
            // configuration (its CSV, its recorded configuration and its README's cost line).
            let old = args.results.join(NAME);
            let old_config = old.join(format!("config-{task}-seed{seed}.toml"));
            let from_run = read_evals(&dir.join("eval.csv"))
                .ok()
                .filter(|e| !e.is_empty());
            let carried = || -> Option<crate::experiment::Evals> {
                let want = seed_config(args, task, seed, steps, &dir).ok()?.0;
                let got =
                    TdRunConfig::parse(&std::fs::read_to_string(&old_config).ok()?, &[]).ok()?;
                (got == want)
                    .then(|| {
                        crate::experiment::read_result_csv(
                            &old.join(format!("{task}-{VARIANT}-seed{seed}.csv")),
                        )
                        .ok()
                    })
                    .flatten()
                    .filter(|e| !e.is_empty())
            };
            let (evals, config_file) = match from_run {
                Some(e) => (e, dir.join("config.toml")),
                None => match carried() {
                    Some(e) => (e, old_config.clone()),
                    None => continue,
                },
            };
            let mut csv = String::from("step,eval_return,episode_returns\n");
            for (step, mean, eps) in &evals {
                let e: Vec<String> = eps.iter().map(|x| format!("{x:.3}")).collect();
                csv.push_str(&format!("{step},{mean:.3},{}\n", e.join(" ")));
                long.push_str(&format!("{task},{VARIANT},{seed},{step},{mean:.3}\n"));
            }
            std::fs::write(out.join(format!("{task}-{VARIANT}-seed{seed}.csv")), csv)?;
            if settings.is_empty() {
                let cfg = TdRunConfig::parse(&std::fs::read_to_string(&config_file)?, &[])
                    .map_err(|e| anyhow::anyhow!("{}: {e}", config_file.display()))?;
                let t = &cfg.tdmpc2;
                settings = format!(
                    "model size {} ({} latent, MLPs {} wide, {} Q functions), plan = {}: MPPI {} iterations x {} \
                     samples, horizon {}, {} elites, {} policy-prior samples, std [{}, {}], temperature {}; batch \
                     {}, action repeat {}, eval {} episodes every {} steps",
                    t.model_size,
                    cfg.dims().latent_dim,
                    cfg.dims().mlp_dim,
                    cfg.dims().num_q,
                    t.plan,
                    t.iterations,
                    t.num_samples,
                    t.horizon,
                    t.num_elites,
                    t.num_pi_trajs,
                    t.min_std,
                    t.max_std,
                    t.temperature,
                    t.batch_size,
                    cfg.env.action_repeat,
                    cfg.eval.episodes,
                    cfg.eval.every
                );
                std::fs::copy(
                    &config_file,
                    out.join(format!("config-{task}-seed{seed}.toml")),
                )?;
            }
            let (p, u, at) = costs(&dir);
            if config_file == old_config {
                let head = format!("- {task} seed {seed}: ");
                cost_lines.extend(
                    std::fs::read_to_string(old.join("README.md"))
                        .unwrap_or_default()
                        .lines()
                        .filter_map(|l| {
                            l.strip_prefix(&head)
                                .map(|r| format!("{task} seed {seed}: {r}"))
                        })
                        .take(1),
                );
            } else if at > 0 {
                cost_lines.push(format!(
                    "{task} seed {seed}: {at} steps so far (the first {} of random actions), {:.2} h planning + \
                     {:.2} h updates, evaluations aside",
                    2 * recorded_config(&dir, |t| TdRunConfig::parse(t, &[]))?
                        .tdmpc2
                        .seed_steps
                        .unwrap_or(2500),
                    p / 3600.0,
                    u / 3600.0,
                ));
            }
            curves.push((seed, evals.iter().map(|e| (e.0, e.1)).collect()));
        }
        let mut steps_seen: Vec<usize> = curves
            .iter()
            .flat_map(|c| c.1.iter().map(|x| x.0))
            .collect();
        steps_seen.sort();
        steps_seen.dedup();
        let mut es = Vec::new();
        for s in steps_seen {
            let per: Vec<f64> = curves
                .iter()
                .filter_map(|(_, c)| c.iter().find(|x| x.0 == s).map(|x| x.1))
                .collect();
            if (per.len() as u64) < seeds {
                partial.push(format!("{task} at {s} ({} of {seeds} seeds)", per.len()));
            }
            es.push(Entry::new(task, VARIANT, s, per));
        }
        if es.is_empty() {
            partial.push(format!("{task} (0 of {seeds} seeds)"));
            continue;
        }
        let refs: Vec<&Entry> = es.iter().collect();
        let mut plotted = vec![Curve::from_entries("TD-MPC2 (bsp)", &refs, true)];
        let pubs = published(task, STEPS);
        if !pubs.is_empty() {
            let m = pubs.iter().sum::<f64>() / pubs.len() as f64;
            let lo = pubs.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = pubs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let start = published(task, 0);
            let m0 = start.iter().sum::<f64>() / start.len().max(1) as f64;
            plotted.push(Curve {
                label: "TD-MPC2 (authors, mean and range over seeds)".into(),
                points: vec![(0.0, m0, m0, m0), (STEPS as f64, m, lo, hi)],
                seeds: Vec::new(),
                // A line, as committed in results/tdmpc2-walker (re-collecting it would drop its cost table).
                markers: false,
            });
        }
        plot(
            &out.join(format!("learning_curve_{task}")),
            &format!("{task}: TD-MPC2 eval return (IQM, 95% CI)"),
            "eval return",
            &plotted,
        )?;
        table.push_str(&format!(
            "\n### {task}\n\n| step | seeds | IQM | 95% CI | per seed |\n|---:|---:|---:|---|---|\n"
        ));
        for e in &es {
            let ps: Vec<String> = e.per_seed.iter().map(|x| format!("{x:.0}")).collect();
            table.push_str(&format!(
                "| {} | {} | {:.1} | [{:.1}, {:.1}] | {} |\n",
                e.step,
                e.seeds,
                e.iqm,
                e.ci95[0],
                e.ci95[1],
                ps.join(", ")
            ));
        }
        if !pubs.is_empty() {
            let ps: Vec<String> = pubs.iter().map(|x| format!("{x:.1}")).collect();
            table.push_str(&format!(
                "\nThe authors at {STEPS} environment steps ({} seeds): {}.\n",
                pubs.len(),
                ps.join(", ")
            ));
        }
        entries.extend(es);
    }
    std::fs::write(out.join("eval_curves.csv"), long)?;
    write_summary(&out, NAME, &command, &entries)?;
    let status = if partial.is_empty() {
        "Complete.".to_string()
    } else {
        format!(
            "**Partial**: `{}` without `--collect-only` resumes the runs from their checkpoints, while their run \
             directories are there; cells with fewer seeds than planned: {}.",
            command.replace(" --collect-only", ""),
            partial.join("; ")
        )
    };
    let readme = format!(
        "# {NAME}\n\nTD-MPC2 from scratch (`bsp train --algo tdmpc2`, `configs/tdmpc2/<task>.toml`) on {tasks}, \
         {seeds} seeds x {steps} environment steps, beside the authors' published results \
         (`anchors/tdmpc2-results/tdmpc2`, environment steps).\n\nCommand: `{command}`\n\nSettings: {settings}.\n\n\
         {status}\n\nCost on this machine (one core per run), from each run's metrics.jsonl:\n\n{costs}\n{table}\n\
         Files: `<task>-tdmpc2-seedS.csv` (every evaluation of a seed, with its episode returns), `eval_curves.csv` \
         (long format), `summary.json`, `learning_curve_<task>.png`/`.svg` (IQM with its 95% band, thin lines: \
         seeds; the authors' mean and range at 0 and 100k), `config-<task>-seedS.toml`.\n",
        tasks = tasks.join(", "),
        costs = cost_lines
            .iter()
            .map(|l| format!("- {l}\n"))
            .collect::<String>(),
    );
    let out = staged.commit(readme)?;
    println!(
        "{NAME}: results in {} ({})",
        out.display(),
        if partial.is_empty() {
            "complete"
        } else {
            "partial"
        }
    );
    Ok(())
}
