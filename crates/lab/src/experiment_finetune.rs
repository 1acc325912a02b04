//! `bsp experiment finetune-walker` (spec 5.4, Figure 6): for each walker task, the DPT actor fine-tuned with PPO
//! from a pretrained backbone (`pretrained`) and from a random one (`random`), and the PPO-MLP baseline (`ppo-mlp`,
//! `configs/ppo/<task>.toml` at the same budget); 5 seeds each. Seed S of `pretrained` loads the pretraining run of
//! seed S, pretrain-explorers' `walker-ppo-seedS` (the walker preset, shared with that experiment). Runs go to `runs/experiments/finetune-walker/`, finished ones are
//! kept (if their configuration is this invocation's), unfinished pretraining runs resume from their checkpoint,
//! unfinished fine-tuning runs restart. Results in `results/finetune-walker/`.
use crate::experiment::{ExperimentArgs, csv_rows, last_step, read_evals};
use crate::experiment_pretrain::{WALKER_PPO, cell_run, pretrain_job, rounds_done};
use crate::jobs::{Job, run_jobs};
use crate::results::{Curve, Entry, plot, stage, write_summary};
use anyhow::{Context, Result};
use bsp_agents::RunConfig;
use std::path::{Path, PathBuf};

pub const NAME: &str = "finetune-walker";
const STEPS: usize = 100_000;
/// pretrain-explorers' budget, so its walker-ppo runs are these backbones.
const PRETRAIN_STEPS: usize = 160_000;
const TASKS: [&str; 3] = ["walker-stand", "walker-walk", "walker-run"];
/// Variants in plotting order (colours: blue, red, green).
const VARIANTS: [&str; 3] = ["random", "ppo-mlp", "pretrained"];

/// Return thresholds per task for the steps-to-threshold table.
fn thresholds(task: &str) -> [f64; 3] {
    match task {
        "walker-stand" => [500.0, 700.0, 900.0],
        "walker-walk" => [300.0, 500.0, 700.0],
        _ => [150.0, 250.0, 350.0],
    }
}

/// The pretraining run seed `seed` of `pretrained` loads.
fn pretrain_dir(args: &ExperimentArgs, seed: u64) -> Result<PathBuf> {
    let steps = args.pretrain_steps.unwrap_or(PRETRAIN_STEPS);
    Ok(cell_run(&args.runs, WALKER_PPO, seed, steps, &args.pretrain_sets)?.0)
}

fn args_with_sets(mut a: Vec<String>, sets: &[String]) -> Vec<String> {
    for s in sets {
        a.push("--set".into());
        a.push(s.clone());
    }
    a
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    let seeds = args.seeds.unwrap_or(5);
    anyhow::ensure!(
        seeds >= 1 && args.jobs >= 1,
        "need --seeds >= 1 and --jobs >= 1"
    );
    let steps = args.steps.unwrap_or(STEPS);
    let pretrain_steps = args.pretrain_steps.unwrap_or(PRETRAIN_STEPS);
    let tasks: Vec<String> = if args.tasks.is_empty() {
        TASKS.iter().map(|t| t.to_string()).collect()
    } else {
        args.tasks.clone()
    };
    for t in &tasks {
        anyhow::ensure!(
            TASKS.contains(&t.as_str()),
            "--tasks: {t} is not a walker task ({})",
            TASKS.join(", ")
        );
    }
    let runs = args.runs.join(NAME);
    std::fs::create_dir_all(&runs)?;
    let runs = runs.canonicalize()?;
    // Phase 1: one pretraining run per seed, pretrain-explorers' walker-ppo run of that seed (shared: a run one
    // experiment finished is kept by the other).
    let mut phase1 = Vec::new();
    for seed in 0..seeds {
        let (dir, want, sets, rounds) = cell_run(
            &args.runs,
            WALKER_PPO,
            seed,
            pretrain_steps,
            &args.pretrain_sets,
        )?;
        phase1.extend(pretrain_job(
            &dir,
            &want,
            "ppo",
            &sets,
            format!("pretrain seed {seed}"),
            rounds,
        )?);
    }
    run_jobs(
        &format!("{NAME} pretraining"),
        "rounds",
        phase1,
        args.jobs,
        rounds_done,
    )?;
    // Phase 2: fine-tuning from both inits, and the baseline.
    let mut phase2 = Vec::new();
    for task in &tasks {
        for seed in 0..seeds {
            for variant in VARIANTS {
                if variant == "ppo-mlp" && args.no_baseline {
                    continue;
                }
                let dir = runs.join(format!("{task}-{variant}-seed{seed}"));
                let label = format!("{task} {variant} seed {seed}");
                let (want, fresh) = run_spec(args, &runs, task, variant, seed, steps)?;
                if let Some(a) = crate::jobs::run_args(&dir, &want, &label, fresh)? {
                    phase2.push(Job {
                        label,
                        log: runs.join(format!("{task}-{variant}-seed{seed}.log")),
                        dir,
                        args: a,
                        total: steps as u64,
                    });
                }
            }
        }
    }
    run_jobs(
        &format!("{NAME} fine-tuning"),
        "steps",
        phase2,
        args.jobs,
        |d| last_step(d) as u64,
    )?;
    aggregate(args, &runs, &tasks, seeds, steps, pretrain_steps)
}

/// The configuration of one fine-tuning run of this experiment and the `bsp` arguments that make it.
fn run_spec(
    args: &ExperimentArgs,
    runs: &Path,
    task: &str,
    variant: &str,
    seed: u64,
    steps: usize,
) -> Result<(RunConfig, Vec<String>)> {
    let dir = runs.join(format!("{task}-{variant}-seed{seed}"));
    let common = vec![
        format!("seed={seed}"),
        format!("total_steps={steps}"),
        "ppo.threads=1".into(),
    ];
    let mut sets = common.clone();
    sets.extend(args.sets.iter().cloned());
    Ok(match variant {
        "ppo-mlp" => {
            // The baseline keeps its own preset; only the budget and the seed are the experiment's (no --set).
            let mut base = vec![format!("env.task={task:?}")];
            base.extend(common.iter().cloned());
            let preset = bsp_agents::config::preset(task).context("task has no PPO preset")?;
            let want = RunConfig::parse(preset, &base)?;
            let a = vec!["train", "--algo", "ppo", "--task", task, "--log", "--out"];
            let mut a: Vec<String> = a.into_iter().map(String::from).collect();
            a.push(dir.display().to_string());
            (want, args_with_sets(a, &common))
        }
        _ => {
            let init = if variant == "random" {
                "random".to_string()
            } else {
                pretrain_dir(args, seed)?.display().to_string()
            };
            let want = bsp_pipeline::finetune::config(task, &init, None, &sets)?;
            let a = vec![
                "finetune", "--task", task, "--init", &init, "--log", "--out",
            ];
            let mut a: Vec<String> = a.into_iter().map(String::from).collect();
            a.push(dir.display().to_string());
            (want, args_with_sets(a, &sets))
        }
    })
}

/// Whether `task`'s results are in `out` from an earlier sitting (this invocation does not run it): every
/// variant's seed CSVs there, and the recorded configurations (fine-tuning, up to where the pretraining run lay,
/// and pretraining) this invocation's.
fn carried(
    args: &ExperimentArgs,
    runs: &Path,
    out: &Path,
    task: &str,
    variants: &[&str],
    seeds: u64,
    steps: usize,
) -> Result<bool> {
    let recorded = std::fs::read_to_string(out.join("config-pretrain.toml")).ok();
    if recorded.is_none()
        || recorded != std::fs::read_to_string(pretrain_dir(args, 0)?.join("config.toml")).ok()
    {
        return Ok(false);
    }
    for &v in variants {
        if (0..seeds).any(|s| !out.join(format!("{task}-{v}-seed{s}.csv")).exists()) {
            return Ok(false);
        }
        let text = std::fs::read_to_string(out.join(format!("config-{task}-{v}.toml")))
            .unwrap_or_default();
        let Ok(mut got) = RunConfig::parse(&text, &[]) else {
            return Ok(false);
        };
        let (mut want, _) = run_spec(args, runs, task, v, 0, steps)?;
        got.finetune.init = None;
        want.finetune.init = None;
        if got != want {
            return Ok(false);
        }
    }
    Ok(true)
}

/// A results CSV written by [`aggregate`]: `step,eval_return,episode_returns` (returns space-separated).
fn read_result_csv(path: &Path) -> Result<Vec<(usize, f64, Vec<f64>)>> {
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

/// Per variant, per seed: (step, mean eval return) of every evaluation.
type Curves = Vec<(String, Vec<Vec<(usize, f64)>>)>;

fn aggregate(
    args: &ExperimentArgs,
    runs: &Path,
    tasks: &[String],
    seeds: u64,
    steps: usize,
    pretrain_steps: usize,
) -> Result<()> {
    let old: PathBuf = args.results.join(NAME);
    let mut command = format!(
        "bsp experiment {NAME} --seeds {seeds} --steps {steps} --pretrain-steps {pretrain_steps}"
    );
    if args.no_baseline {
        command.push_str(" --no-baseline");
    }
    for x in &args.pretrain_sets {
        command.push_str(&format!(" --pretrain-set {x}"));
    }
    for x in &args.sets {
        command.push_str(&format!(" --set {x}"));
    }
    let staged = stage(&old, NAME, &command, args.force)?;
    let out = staged.dir.clone();
    let mut long = String::from("task,variant,seed,step,eval_return\n");
    let mut entries = Vec::new();
    let mut by_task: Vec<(String, Curves)> = Vec::new();
    let variants: Vec<&str> = VARIANTS
        .iter()
        .copied()
        .filter(|v| !(args.no_baseline && *v == "ppo-mlp"))
        .collect();
    // Tasks this invocation did not run whose results an earlier sitting left in `out` (same configuration) are
    // carried over from their CSVs, so that the summary, plots and tables cover every task done so far.
    let mut all: Vec<String> = Vec::new();
    for t in TASKS {
        let here = tasks.iter().any(|x| x == t);
        if here {
            all.push(t.to_string());
        } else if !args.force && carried(args, runs, &old, t, &variants, seeds, steps)? {
            println!(
                "{t}: results of an earlier sitting in {}, carried over",
                out.display()
            );
            all.push(t.to_string());
        }
    }
    for task in &all {
        let here = tasks.contains(task);
        let mut curves: Curves = Vec::new();
        for &variant in &variants {
            let mut per_seed = Vec::new();
            for seed in 0..seeds {
                let dir = runs.join(format!("{task}-{variant}-seed{seed}"));
                let csv_name = format!("{task}-{variant}-seed{seed}.csv");
                let evals = if here {
                    read_evals(&dir.join("eval.csv"))?
                } else {
                    read_result_csv(&old.join(&csv_name))?
                };
                let mut csv = String::from("step,eval_return,episode_returns\n");
                for (step, mean, eps) in &evals {
                    let e: Vec<String> = eps.iter().map(|x| format!("{x:.3}")).collect();
                    csv.push_str(&format!("{step},{mean:.3},{}\n", e.join(" ")));
                    long.push_str(&format!("{task},{variant},{seed},{step},{mean:.3}\n"));
                }
                std::fs::write(out.join(&csv_name), csv)?;
                if seed == 0 {
                    let name = format!("config-{task}-{variant}.toml");
                    let from = if here {
                        dir.join("config.toml")
                    } else {
                        old.join(&name)
                    };
                    std::fs::copy(from, out.join(name))?;
                }
                per_seed.push(evals.iter().map(|e| (e.0, e.1)).collect::<Vec<_>>());
            }
            let n = per_seed.iter().map(Vec::len).min().unwrap_or(0);
            anyhow::ensure!(n > 0, "{task} {variant}: no evaluations");
            for i in 0..n {
                let step = per_seed[0][i].0;
                anyhow::ensure!(
                    per_seed.iter().all(|c| c[i].0 == step),
                    "{task} {variant}: seeds were evaluated at different steps"
                );
                entries.push(Entry::new(
                    task,
                    variant,
                    step,
                    per_seed.iter().map(|c| c[i].1).collect(),
                ));
            }
            curves.push((variant.to_string(), per_seed));
        }
        by_task.push((task.clone(), curves));
    }
    std::fs::copy(
        pretrain_dir(args, 0)?.join("config.toml"),
        out.join("config-pretrain.toml"),
    )?;
    std::fs::write(out.join("eval_curves.csv"), long)?;
    if all.len() != TASKS.len() {
        command.push_str(&format!(" --tasks {}", all.join(",")));
    }
    command.push_str(&format!(" --results {}", args.results.display()));
    write_summary(&out, NAME, &command, &entries)?;
    let mut table = String::from(
        "| task | variant | IQM at 50k | IQM at 100k | IQM at the final step | per seed (final) |\n|---|---|---|---|---|---|\n",
    );
    let mut thresh = String::from(
        "| task | variant | threshold | seeds reaching it | median steps to reach it (of those) |\n|---|---|---:|---:|---:|\n",
    );
    let first = RunConfig::parse(
        &std::fs::read_to_string(out.join(format!("config-{}-random.toml", all[0])))?,
        &[],
    )?;
    let (every, episodes) = (first.eval.every, first.eval.episodes);
    for (task, curves) in &by_task {
        let of = |v: &str| -> Vec<&Entry> {
            entries
                .iter()
                .filter(|e| &e.task == task && e.variant == v)
                .collect()
        };
        let drawn: Vec<Curve> = curves
            .iter()
            .map(|(v, _)| Curve::from_entries(v, &of(v), true))
            .collect();
        plot(
            &out.join(format!("learning_curve_{task}")),
            &format!("{task}: eval return (IQM, 95% CI, {seeds} seeds)"),
            &format!("eval return ({episodes} deterministic episodes)"),
            &drawn,
        )?;
        for (v, per_seed) in curves {
            let es = of(v);
            let at = |k: usize| {
                es.iter()
                    .find(|e| e.step >= k)
                    .map_or("-".to_string(), |e| {
                        format!("{:.1} [{:.1}, {:.1}]", e.iqm, e.ci95[0], e.ci95[1])
                    })
            };
            let last = es.last().expect("entries");
            let ps: Vec<String> = last.per_seed.iter().map(|x| format!("{x:.0}")).collect();
            table.push_str(&format!(
                "| {task} | {v} | {} | {} | {} (step {}) | {} |\n",
                at(50_000),
                at(100_000),
                format_args!("{:.1} [{:.1}, {:.1}]", last.iqm, last.ci95[0], last.ci95[1]),
                last.step,
                ps.join(", ")
            ));
            for th in thresholds(task) {
                let mut reached: Vec<f64> = per_seed
                    .iter()
                    .filter_map(|c| c.iter().find(|(_, r)| *r >= th).map(|(s, _)| *s as f64))
                    .collect();
                reached.sort_by(f64::total_cmp);
                let med = if reached.is_empty() {
                    "-".to_string()
                } else {
                    format!("{:.0}", reached[reached.len() / 2])
                };
                thresh.push_str(&format!(
                    "| {task} | {v} | {th:.0} | {}/{seeds} | {med} |\n",
                    reached.len()
                ));
            }
        }
    }
    let readme = format!(
        "# {NAME}\n\nSpec 5.4 / Figure 6: PPO with the DPT as the actor backbone, from a pretrained backbone \
         (`pretrained`: seed S loads `bsp pretrain --body walker` seed S, {pretrain_steps} reward-free steps) and \
         from a random one (`random`), with identical fine-tuning hyperparameters (`configs/finetune/<task>.toml`; \
         resolved: `config-<task>-<variant>.toml`, `config-pretrain.toml`), and the PPO-MLP baseline (`ppo-mlp`, \
         `configs/ppo/<task>.toml` at the same budget). {seeds} seed(s) x {steps} environment steps per run, \
         evaluated every {every} steps (0: at the start and the end only) on {episodes} deterministic episodes.\n\nCommand: `{command}`\n\nIQM over seeds with 95% bootstrap \
         intervals:\n\n{table}\nSteps to reach a return threshold (first evaluation at or above it):\n\n{thresh}\n\
         Files: `<task>-<variant>-seedS.csv` (every evaluation, with the {episodes} episode returns), `eval_curves.csv` (all, \
         long format), `summary.json` (task x variant x eval step), `learning_curve_<task>.png/.svg` (IQM with its \
         95% band, thin lines: seeds). `bsp report results/{NAME}` draws them with the published anchors.\n"
    );
    let out = staged.commit(readme)?;
    println!("{NAME}: results in {}", out.display());
    Ok(())
}
