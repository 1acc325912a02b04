//! `bsp experiment body-reuse` (issue 39): stage 2 that reuses what stage 1 learnt, on tasks with room to gain
//! (walker-run, cheetah-run, walker-walk), against SAC from scratch with the observation normaliser. Arms:
//! - `sac-mlp-norm`: SAC at SB3's defaults with Welford-normalised observations (`configs/sac/<task>.toml` with
//!   `sac.obs_norm = true`), the strongest from-scratch baseline measured here;
//! - `critic-features` / `critic-features-random`: SAC with the frozen DPT (pretrained / random-init) whose
//!   features [`FEATURES`] feed the critics too (`sac.critic_features = true`), not only the actor;
//! - `data` / `data-random`: `sac-mlp-norm` whose replay starts with stage 1's 160k transitions relabelled by the
//!   task's reward (`finetune.replay_init`): the curiosity explorer's, or as many of stage 1's random control's
//!   (`random.actions = "gaussian"`), so that curiosity's data is compared with data;
//! - `model` / `model-random`: `sac-mlp-norm` with the pretraining run's DPT as a body model imagining half of
//!   every batch (`finetune.model`, one-step rollouts, [`MODEL_LR`] on the task's transitions), pretrained /
//!   random-init weights (same architecture and normaliser).
//!
//! Seed S of a pretrained arm reads the pretraining run of seed S (the body's preset, 160k reward-free steps shared
//! by every task of the body: pretrain-explorers' `walker-ppo` runs, cheetah-autoconfig's `cheetah-ppo`). Every
//! run evaluates every 10k steps on 10 deterministic episodes; the tables read 10k, 20k, 30k, 50k and 100k. A seed
//! an earlier sitting committed whole with this invocation's recorded configurations is carried, not run again.
use crate::aggregate::probability_of_improvement;
use crate::experiment::{
    ExperimentArgs, command_tail, commit_results, complete, finetune_args, portable_pretrain,
    portable_sac, read_evals, read_result_csv, reading_placeholder, recorded_pretrain_is,
    recorded_sac_is, run_phases, sac_job, seed_entries, write_result_csv,
};
use crate::experiment_pretrain::{Cell, cell_run, pretrain_job};
use crate::results::{Curve, Entry, plot, stage, write_summary};
use anyhow::{Context, Result, bail};
use bsp_agents::sac::SacRunConfig;
use bsp_pipeline::pretrain::Algo;
use std::path::{Path, PathBuf};

pub(crate) const NAME: &str = "body-reuse";
const TASKS: [&str; 3] = ["walker-run", "cheetah-run", "walker-walk"];
const STEPS: usize = 100_000;
/// The screening's seeds per arm (issue 39: 2, then 5 of the final arms).
const SEEDS: u64 = 2;
/// The final stage (issue 39, declared after the screening): `bsp-full` (the `data` arm), its random-init twin
/// and the baseline get [`FINAL_SEEDS`] seeds; the other arms keep the screening's [`SEEDS`].
const FINAL: [&str; 3] = ["sac-mlp-norm", "data", "data-random"];
const FINAL_SEEDS: u64 = 5;

/// Seeds planned for `variant`: `--seeds` for every arm when given, else the declared plan.
fn planned(args: &ExperimentArgs, variant: &str) -> u64 {
    args.seeds.unwrap_or(if FINAL.contains(&variant) {
        FINAL_SEEDS
    } else {
        SEEDS
    })
}
const PRETRAIN_STEPS: usize = 160_000;
const AT: [usize; 5] = [10_000, 20_000, 30_000, 50_000, 100_000];
/// The DPT outputs the feature arms read (`sac.features`): the current state's token and the masked action's,
/// the outputs SAC's DPT actor read before issue 39.
const FEATURES: &str = "[\"state\", \"action\"]";
pub(crate) const VARIANTS: [&str; 7] = [
    "sac-mlp-norm",
    "critic-features",
    "critic-features-random",
    "data",
    "data-random",
    "model",
    "model-random",
];
/// The model arms' learning rate for the body model on the task's transitions (`finetune.model_lr`, 25 updates of
/// 64 windows per generation of 5000 one-step rollouts every 250 transitions, the defaults): kept training so
/// that the random-init twin can learn the body too, at 0.3x stage 1's rate (1e-3), which is 8x as many updates
/// per transition.
const MODEL_LR: &str = "3e-4";
/// What issue 39's experiment asks for that is not built yet (said in the README).
const UNBUILT: &str = "`bsp-full` under its own name (declared in the Reading after the screening as the `data` \
    arm, twin `data-random`)";
/// (x, y) pairs whose probability of improvement the results report.
const PAIRS: [(&str, &str); 8] = [
    ("critic-features", "sac-mlp-norm"),
    ("critic-features", "critic-features-random"),
    ("critic-features-random", "sac-mlp-norm"),
    ("data", "sac-mlp-norm"),
    ("data", "data-random"),
    ("model", "sac-mlp-norm"),
    ("model", "model-random"),
    ("model-random", "sac-mlp-norm"),
];

/// The body's PPO-curiosity pretraining (the backbone and the `data` arm's transitions).
fn curiosity(task: &str) -> Cell {
    if task.starts_with("cheetah") {
        ("cheetah", Algo::Ppo, "ppo", &[])
    } else {
        ("walker", Algo::Ppo, "ppo", &[])
    }
}

/// The body's random-control pretraining run (`data-random`'s transitions).
fn random_control(task: &str) -> Cell {
    const GAUSSIAN: &[&str] = &["random.actions=\"gaussian\""];
    if task.starts_with("cheetah") {
        ("cheetah", Algo::Random, "random-gaussian", GAUSSIAN)
    } else {
        ("walker", Algo::Random, "random-gaussian", GAUSSIAN)
    }
}

/// One seed of one arm on one task: its pretraining run (none for `sac-mlp-norm`), its run and how to start it.
struct Spec {
    pre: Option<(
        Cell,
        PathBuf,
        bsp_pipeline::pretrain::PretrainConfig,
        Vec<String>,
        usize,
    )>,
    dir: PathBuf,
    want: SacRunConfig,
    args: Vec<String>,
}

fn run_dir(runs: &Path, task: &str, variant: &str, seed: u64) -> PathBuf {
    runs.join(NAME).join(format!("{task}-{variant}-seed{seed}"))
}

fn spec(
    args: &ExperimentArgs,
    runs: &Path,
    task: &str,
    variant: &str,
    seed: u64,
    steps: usize,
) -> Result<Spec> {
    let dir = run_dir(runs, task, variant, seed);
    let mut sets = vec![
        format!("seed={seed}"),
        format!("total_steps={steps}"),
        "sac.threads=1".to_string(),
    ];
    let cell = match variant {
        "sac-mlp-norm" => None,
        "critic-features" | "critic-features-random" | "data" | "model" | "model-random" => {
            Some(curiosity(task))
        }
        "data-random" => Some(random_control(task)),
        v => bail!("unknown variant {v}; the variants: {}", VARIANTS.join(", ")),
    };
    let pre = cell
        .map(|c| -> Result<_> {
            let steps = args.pretrain_steps.unwrap_or(PRETRAIN_STEPS);
            let (d, w, s, r) = cell_run(&args.runs, c, seed, steps, &args.pretrain_sets)?;
            Ok((c, d, w, s, r))
        })
        .transpose()?;
    let pdir = pre.as_ref().map(|p| p.1.display().to_string());
    let from_scratch = |mut sets: Vec<String>| -> Result<(SacRunConfig, Vec<String>)> {
        sets.push("sac.obs_norm=true".into());
        sets.extend(args.sac_sets.iter().cloned());
        let preset = bsp_agents::presets::preset("sac", task).context("task has no SAC preset")?;
        let mut all = vec![format!("env.task={task:?}")];
        all.extend(sets.iter().cloned());
        let want = SacRunConfig::parse(preset, &all)?;
        let mut a: Vec<String> = ["train", "--algo", "sac", "--task", task, "--log", "--out"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        a.push(dir.display().to_string());
        for s in sets {
            a.extend(["--set".into(), s]);
        }
        Ok((want, a))
    };
    let (want, a) = match variant {
        "sac-mlp-norm" => from_scratch(sets)?,
        "data" | "data-random" => {
            sets.push(format!(
                "finetune.replay_init={:?}",
                pdir.as_deref().expect("a pretraining run")
            ));
            from_scratch(sets)?
        }
        "model" | "model-random" => {
            sets.push(format!(
                "finetune.model={:?}",
                pdir.as_deref().expect("a pretraining run")
            ));
            sets.push(format!("finetune.model_lr={MODEL_LR}"));
            if variant == "model-random" {
                sets.push("finetune.model_init=\"random\"".into());
            }
            from_scratch(sets)?
        }
        _ => {
            let init = if variant.ends_with("-random") {
                "random".to_string()
            } else {
                pdir.clone().expect("a pretraining run")
            };
            sets.push("sac.critic_features=true".into());
            sets.push(format!("sac.features={FEATURES}"));
            sets.extend(args.sac_sets.iter().cloned());
            let want = bsp_pipeline::finetune::sac_config(task, &init, None, &sets)?;
            (want, finetune_args("sac", task, &init, &dir, sets))
        }
    };
    Ok(Spec {
        pre,
        dir,
        want,
        args: a,
    })
}

/// The run of `variant` seed `seed` on `task`: (directory, configuration, the arguments that start it).
pub(crate) fn spec_of(
    args: &ExperimentArgs,
    runs: &Path,
    task: &str,
    variant: &str,
    seed: u64,
    steps: usize,
) -> Result<(PathBuf, SacRunConfig, Vec<String>)> {
    let s = spec(args, runs, task, variant, seed, steps)?;
    Ok((s.dir, s.want, s.args))
}

/// A seed's committed CSV and its cell's recorded configurations (fine-tuning, pretraining).
fn committed(
    args: &ExperimentArgs,
    task: &str,
    variant: &str,
    seed: u64,
) -> (PathBuf, PathBuf, PathBuf) {
    let old = args.results.join(NAME);
    (
        old.join(format!("{task}-{variant}-seed{seed}.csv")),
        old.join(format!("config-{task}-{variant}.toml")),
        old.join(format!("config-pretrain-{task}-{variant}.toml")),
    )
}

/// Whether an earlier sitting committed this seed whole, with this invocation's configurations.
fn carried(
    args: &ExperimentArgs,
    task: &str,
    variant: &str,
    seed: u64,
    steps: usize,
    s: &Spec,
) -> bool {
    let (csv, ft, pt) = committed(args, task, variant, seed);
    complete(&csv, steps)
        && recorded_sac_is(&ft, &s.want)
        && s.pre
            .as_ref()
            .is_none_or(|p| recorded_pretrain_is(&pt, &p.2))
}

fn selected<'a>(list: &'a [String], all: &[&'a str], what: &str) -> Result<Vec<&'a str>> {
    for x in list {
        anyhow::ensure!(
            all.contains(&x.as_str()),
            "--{what}: {x} is not one of {}",
            all.join(", ")
        );
    }
    Ok(all
        .iter()
        .copied()
        .filter(|x| list.is_empty() || list.iter().any(|y| y == x))
        .collect())
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    anyhow::ensure!(
        !args.no_baseline && args.sets.is_empty() && args.cells.is_empty(),
        "{NAME} takes --tasks, --variants, --seeds, --sitting-seeds, --steps, --sac-set, --pretrain-set, --jobs and \
         --collect-only"
    );
    let seeds = args.seeds.unwrap_or(FINAL_SEEDS.max(SEEDS));
    anyhow::ensure!(
        seeds >= 1 && args.jobs >= 1 && args.sitting_seeds != Some(0),
        "need --seeds >= 1, --sitting-seeds >= 1 and --jobs >= 1"
    );
    let tasks = selected(&args.tasks, &TASKS, "tasks")?;
    let variants = selected(&args.variants, &VARIANTS, "variants")?;
    let steps = args.steps.unwrap_or(STEPS);
    std::fs::create_dir_all(args.runs.join(NAME))?;
    let runs = std::path::absolute(&args.runs)?;
    if !args.collect_only {
        let (mut phase1, mut phase2) = (Vec::new(), Vec::new());
        let mut pretraining = std::collections::BTreeSet::new();
        // Seed 0 of every chosen cell first, then seed 1, ...
        for seed in 0..seeds.min(args.sitting_seeds.unwrap_or(seeds)) {
            for &task in &tasks {
                for &variant in &variants {
                    if seed >= planned(args, variant) {
                        continue;
                    }
                    let s = spec(args, &runs, task, variant, seed, steps)?;
                    if s.dir.join("final_eval.json").exists()
                        || carried(args, task, variant, seed, steps, &s)
                    {
                        continue;
                    }
                    if let Some((c, d, w, sets, rounds)) = &s.pre
                        && pretraining.insert(d.clone())
                    {
                        phase1.extend(pretrain_job(
                            d,
                            w,
                            c.1.name(),
                            sets,
                            format!("pretrain {}-{} seed {seed}", c.0, c.2),
                            *rounds,
                        )?);
                    }
                    let label = format!("{task} {variant} seed {seed}");
                    phase2.extend(sac_job(&s.dir, &s.want, label, s.args.clone(), steps)?);
                }
            }
        }
        run_phases(NAME, phase1, phase2, args.jobs)?;
    }
    collect(args, &runs, &tasks, &variants, steps)
}

fn collect(
    args: &ExperimentArgs,
    runs: &Path,
    tasks: &[&str],
    variants: &[&str],
    steps: usize,
) -> Result<()> {
    let mut command = format!("bsp experiment {NAME}");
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
    let staged = stage(&args.results.join(NAME), NAME, &command, args.force)?;
    let out = staged.dir.clone();
    let mut entries: Vec<Entry> = Vec::new();
    let mut missing: Vec<(&str, &str, Vec<u64>)> = Vec::new();
    let mut tables = String::new();
    let mut poi_rows = Vec::new();
    let mut poi_md = String::from(
        "| task | x | y | step | P(x > y) [95% CI] | IQM x | IQM y |\n|---|---|---|---:|---|---:|---:|\n",
    );
    for &task in tasks {
        let mut curves = Vec::new();
        let mut by_variant: Vec<(&str, Vec<Entry>)> = Vec::new();
        for &variant in variants {
            let mut evals = Vec::new();
            for seed in 0..planned(args, variant) {
                let s = spec(args, runs, task, variant, seed, steps)?;
                let (csv, ft, pt) = committed(args, task, variant, seed);
                let config = out.join(format!("config-{task}-{variant}.toml"));
                let pconfig = out.join(format!("config-pretrain-{task}-{variant}.toml"));
                let ev = if s.dir.join("final_eval.json").exists() {
                    Some(read_evals(&s.dir.join("eval.csv"))?)
                } else if carried(args, task, variant, seed, steps, &s) {
                    if !config.exists() {
                        std::fs::copy(&ft, &config)?;
                        if s.pre.is_some() {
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
                std::fs::write(&config, portable_sac(&s.want).to_toml())?;
                if let Some(p) = &s.pre {
                    std::fs::write(&pconfig, portable_pretrain(&p.2).to_toml())?;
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
                &format!("{task}: reusing stage 1 (IQM, 95% CI)"),
                "eval return",
                &curves,
            )?;
        }
        let at = |es: &[Entry], s: usize| es.iter().find(|e| e.step == s).cloned();
        tables.push_str(&format!(
            "\n### {task}\n\n| variant | {} |\n|---|{}\n",
            AT.map(|s| format!("{}k", s / 1000)).join(" | "),
            "---|".repeat(AT.len())
        ));
        for (v, es) in &by_variant {
            let cells: Vec<String> = AT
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
        for (x, y) in PAIRS {
            let (Some(xs), Some(ys)) = (
                by_variant.iter().find(|v| v.0 == x),
                by_variant.iter().find(|v| v.0 == y),
            ) else {
                continue;
            };
            for s in [30_000, 50_000, 100_000] {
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
    write_summary(&out, NAME, &command, &entries)?;
    std::fs::write(
        out.join("comparisons.json"),
        serde_json::to_string_pretty(
            &serde_json::json!({ "probability_of_improvement": poi_rows }),
        )?,
    )?;
    let left_out: Vec<&str> = TASKS
        .iter()
        .chain(VARIANTS.iter())
        .copied()
        .filter(|x| !tasks.contains(x) && !variants.contains(x))
        .collect();
    let status = if missing.is_empty() && left_out.is_empty() {
        format!("Complete for its arms. Not built yet: {UNBUILT}.")
    } else {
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
        format!("{s}. Not built yet: {UNBUILT}.")
    };
    let keep = reading_placeholder(&staged);
    let plan = match args.seeds {
        Some(n) => format!("{n} (`--seeds`)"),
        None => format!(
            "{FINAL_SEEDS} for {} (the final stage: `data` is `bsp-full`), {SEEDS} for the other arms (the screening)",
            FINAL.map(|v| format!("`{v}`")).join(", ")
        ),
    };
    let pretrain_steps = args.pretrain_steps.unwrap_or(PRETRAIN_STEPS);
    let readme = format!(
        "# {NAME}\n\nIssue 39: stage 2 that reuses what stage 1 learnt, against SAC from scratch with the \
         observation normaliser (`sac-mlp-norm`). Stage 1: the body's preset, {pretrain_steps} reward-free steps \
         per seed, shared by every task of the body; stage 2: {steps} environment steps per run, evaluated every \
         10k steps on 10 deterministic episodes. Seeds per arm: {plan}.\n\n\
         Arms: `sac-mlp-norm` (SB3's SAC defaults, Welford-normalised observations); `critic-features` / \
         `critic-features-random`: the frozen DPT's features (`sac.features = {FEATURES}`) read by the actor and \
         the critics (`sac.critic_features = true`), pretrained / random-init backbone; `data` / `data-random`: \
         `sac-mlp-norm` whose replay starts with the pretraining run's {pretrain_steps} transitions relabelled by \
         the task's reward (`finetune.replay_init`), from the curiosity explorer / from stage 1's random control \
         (Gaussian actions); `model` / `model-random`: `sac-mlp-norm` with the pretraining run's DPT as a body \
         model imagining half of every batch (`finetune.model`: every 250 transitions, 5000 one-step rollouts \
         from real replay states under the current policy, rewards from a reward model learnt on the real \
         transitions; the DPT keeps training on them at `finetune.model_lr = {MODEL_LR}`), pretrained / \
         random-init weights.\n\nCommand: `{command}`\n\n{status}\n\n## Eval return, IQM [95% CI] (seeds)\n{tables}\n\
         ## Probability of improvement (rliable's, 95% bootstrap interval; also in `comparisons.json`)\n\n{poi_md}\n\
         Files: `<task>-<variant>-seedS.csv` (step, mean return, the 10 episodes' returns), `summary.json`, \
         `comparisons.json`, `learning_curve_<task>.png`/`.svg`, `config-<task>-<variant>.toml` and \
         `config-pretrain-<task>-<variant>.toml` (the recorded configurations, seed 0 and run paths left out: a \
         later sitting carries a committed seed only when they are its own).\n{keep}"
    );
    commit_results(staged, readme, NAME, missing.is_empty())
}
