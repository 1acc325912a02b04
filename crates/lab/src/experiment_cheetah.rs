//! `bsp experiment cheetah-autoconfig` (spec 7.3; issue 19 item 5): the auto-config on a body it was not anchored
//! on. On cheetah (one task, run), the whole method, pretraining (PPO curiosity, 160k steps) then SAC fine-tuning
//! with the frozen DPT actor (100k steps on cheetah-run), in two variants, 3 seeds each (fixed before the runs):
//! - `walker-presets`: walker's presets carried over unchanged but for the body and task
//!   (configs/pretrain/cheetah.toml, configs/finetune/sac/cheetah-run.toml);
//! - `auto-config`: the same with the `[pretrain]` and `[train-sac]` tables of `bsp probe --task cheetah-run`
//!   (5 episodes, seed 0; the probe file is written beside the runs and copied into the results) applied on top,
//!   as `--auto-config` applies them.
//!
//! Reported: whether each run was stable (no non-finite stop, `diverged.json`; no saturation collapse: the
//! explorer's last-round action saturation below 0.9), the pretraining yardsticks, the fine-tuning curves, IQM with
//! 95% intervals and the probability that auto-config beats the walker presets. A seed an earlier sitting committed
//! whole, with recorded configurations (`config-cheetah-run-<variant>.toml`, `config-pretrain-<variant>.toml`) that
//! are this invocation's, is carried rather than run again.
use crate::aggregate::probability_of_improvement;
use crate::experiment::{
    ExperimentArgs, command_tail, commit_results, committed_seed_is, csv_rows, portable_pretrain,
    read_evals, read_result_csv, reading_placeholder, recorded_pretrain_is, run_phases, sac_job,
    seed_entries, write_result_csv,
};
use crate::experiment_pretrain::{Cell, cell_run, pretrain_job};
use crate::results::{Curve, Entry, plot, stage, write_summary};
use anyhow::{Context, Result};
use bsp_agents::sac::SacRunConfig;
use bsp_pipeline::pretrain::Algo;
use std::path::{Path, PathBuf};

const NAME: &str = "cheetah-autoconfig";
const TASK: &str = "cheetah-run";
const STEPS: usize = 100_000;
const SEEDS: u64 = 3;
const PRETRAIN_STEPS: usize = 160_000;
/// A pretraining run whose explorer ends with saturation at or above this has collapsed.
const COLLAPSE: f64 = 0.9;
const VARIANTS: [(&str, Cell); 2] = [
    ("walker-presets", ("cheetah", Algo::Ppo, "ppo", &[])),
    (
        "auto-config",
        ("cheetah", Algo::Ppo, "ppo-auto-config", &[]),
    ),
];

/// The probe's preset, written once (the probe is deterministic; an existing file is kept).
fn probe_file(runs: &Path) -> Result<PathBuf> {
    let p = runs.join(NAME).join(format!("{TASK}-probe.toml"));
    if !p.exists() {
        std::fs::create_dir_all(p.parent().expect("a parent"))?;
        let probe = bsp_pipeline::autoconfig::measure(TASK.parse()?, 5, 0)?;
        let text = bsp_pipeline::autoconfig::preset_toml(
            &probe,
            &format!("bsp probe --task {TASK} --episodes 5 --seed 0"),
        );
        bsp_core::write_atomic(&p, text.as_bytes())
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(p)
}

/// The variant's settings for one command's table (none for the walker presets).
fn auto_sets(variant: &str, probe: &Path, table: &str, sets: &[String]) -> Result<Vec<String>> {
    Ok(if variant == "auto-config" {
        bsp_pipeline::autoconfig::with_auto_config(Some(probe), table, sets)?
    } else {
        sets.to_vec()
    })
}

fn run_dir(runs: &Path, variant: &str, seed: u64) -> PathBuf {
    runs.join(NAME).join(format!("{TASK}-{variant}-seed{seed}"))
}

fn committed_csv(args: &ExperimentArgs, variant: &str, seed: u64) -> PathBuf {
    args.results
        .join(NAME)
        .join(format!("{TASK}-{variant}-seed{seed}.csv"))
}

/// The pretraining run of a variant and seed: (dir, config, sets, rounds).
fn pretraining(
    args: &ExperimentArgs,
    variant: &str,
    cell: Cell,
    seed: u64,
    steps: usize,
    probe: &Path,
) -> Result<(
    PathBuf,
    bsp_pipeline::pretrain::PretrainConfig,
    Vec<String>,
    usize,
)> {
    let user = auto_sets(variant, probe, "pretrain", &args.pretrain_sets)?;
    cell_run(&args.runs, cell, seed, steps, &user)
}

/// The fine-tuning run of a variant and seed on the backbone in `pdir`: its configuration and the `bsp finetune`
/// arguments that start it in `dir`.
fn finetune_spec(
    args: &ExperimentArgs,
    variant: &str,
    seed: u64,
    steps: usize,
    probe: &Path,
    pdir: &Path,
    dir: &Path,
) -> Result<(SacRunConfig, Vec<String>)> {
    let init = pdir.display().to_string();
    let mut sets = vec![
        format!("seed={seed}"),
        format!("total_steps={steps}"),
        "sac.threads=1".into(),
    ];
    sets.extend(args.sac_sets.iter().cloned());
    let sets = auto_sets(variant, probe, "train-sac", &sets)?;
    let want = bsp_pipeline::finetune::sac_config(TASK, &init, None, &sets)?;
    Ok((
        want,
        crate::experiment::finetune_args("sac", TASK, &init, dir, sets),
    ))
}

/// The recorded configurations of a variant in the committed results: fine-tuning, pretraining.
fn committed_configs(args: &ExperimentArgs, variant: &str) -> (PathBuf, PathBuf) {
    let old = args.results.join(NAME);
    (
        old.join(format!("config-{TASK}-{variant}.toml")),
        old.join(format!("config-pretrain-{variant}.toml")),
    )
}

/// Whether an earlier sitting committed seed `seed` of a variant whole and with this invocation's configurations
/// (fine-tuning `want`, pretraining `pre`; seed and run paths aside).
fn carried(
    args: &ExperimentArgs,
    variant: &str,
    seed: u64,
    steps: usize,
    want: &SacRunConfig,
    pre: &bsp_pipeline::pretrain::PretrainConfig,
) -> bool {
    let (ft, pt) = committed_configs(args, variant);
    committed_seed_is(
        [&committed_csv(args, variant, seed), &ft, &pt],
        steps,
        want,
        pre,
    )
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    anyhow::ensure!(
        !args.no_baseline && args.sets.is_empty() && args.cells.is_empty() && args.tasks.is_empty(),
        "{NAME} takes --variants, --seeds, --sitting-seeds, --steps, --sac-set, --pretrain-steps, --pretrain-set, \
         --jobs and --collect-only"
    );
    let seeds = args.seeds.unwrap_or(SEEDS);
    anyhow::ensure!(
        seeds >= 1 && args.jobs >= 1 && args.sitting_seeds != Some(0),
        "need --seeds >= 1, --sitting-seeds >= 1 and --jobs >= 1"
    );
    for v in &args.variants {
        anyhow::ensure!(
            VARIANTS.iter().any(|x| x.0 == v),
            "--variants: {v} is not one of walker-presets, auto-config"
        );
    }
    let variants: Vec<(&str, Cell)> = VARIANTS
        .iter()
        .copied()
        .filter(|v| args.variants.is_empty() || args.variants.iter().any(|x| x == v.0))
        .collect();
    let steps = args.steps.unwrap_or(STEPS);
    let pretrain_steps = args.pretrain_steps.unwrap_or(PRETRAIN_STEPS);
    let runs = std::path::absolute(&args.runs)?;
    let probe = probe_file(&runs)?;
    if !args.collect_only {
        let (mut phase1, mut phase2) = (Vec::new(), Vec::new());
        for seed in 0..seeds.min(args.sitting_seeds.unwrap_or(seeds)) {
            for &(variant, cell) in &variants {
                let dir = run_dir(&runs, variant, seed);
                let (pdir, pwant, sets, rounds) =
                    pretraining(args, variant, cell, seed, pretrain_steps, &probe)?;
                let (want, a) = finetune_spec(args, variant, seed, steps, &probe, &pdir, &dir)?;
                if dir.join("final_eval.json").exists()
                    || carried(args, variant, seed, steps, &want, &pwant)
                {
                    continue;
                }
                phase1.extend(pretrain_job(
                    &pdir,
                    &pwant,
                    "ppo",
                    &sets,
                    format!("pretrain {variant} seed {seed}"),
                    rounds,
                )?);
                let label = format!("{TASK} {variant} seed {seed}");
                phase2.extend(sac_job(&dir, &want, label, a, steps)?);
            }
        }
        run_phases(NAME, phase1, phase2, args.jobs)?;
    }
    collect(args, &runs, &variants, seeds, steps, pretrain_steps, &probe)
}

/// A pretraining run's last round: (held-out 1-step error / copy-last, explorer saturation), and whether it stopped
/// on a non-finite value.
fn pretrain_summary(dir: &Path) -> Option<(f64, f64, bool)> {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).ok()?;
    let v: serde_json::Value =
        serde_json::from_str(text.lines().rfind(|l| !l.trim().is_empty())?).ok()?;
    Some((
        v["next_state_error_heldout"].as_f64()? / v["copy_last_error_heldout"].as_f64()?,
        v["action_saturation"].as_f64()?,
        dir.join("diverged.json").exists(),
    ))
}

fn collect(
    args: &ExperimentArgs,
    runs: &Path,
    variants: &[(&str, Cell)],
    seeds: u64,
    steps: usize,
    pretrain_steps: usize,
    probe: &Path,
) -> Result<()> {
    let mut command = format!("bsp experiment {NAME} --seeds {seeds} --steps {steps}");
    command.push_str(&command_tail(args));
    let staged = stage(&args.results.join(NAME), NAME, &command, args.force)?;
    let out = staged.dir.clone();
    std::fs::copy(probe, out.join(format!("{TASK}-probe.toml")))?;
    let old_pre = args.results.join(NAME).join("pretrain.csv");
    let mut pre_csv =
        String::from("variant,seed,next_state_vs_copy_last,action_saturation,diverged\n");
    let mut stability = String::from(
        "| variant | seed | pretraining: 1-step error / copy-last | explorer saturation | stopped non-finite | \
         fine-tuning: stopped non-finite | stable |\n|---|---:|---:|---:|---|---|---|\n",
    );
    let mut curves = Vec::new();
    let mut by_variant = Vec::new();
    let mut partial = Vec::new();
    for &(variant, cell) in variants {
        let mut evals = Vec::new();
        for seed in 0..seeds {
            let (pdir, pwant, ..) = pretraining(args, variant, cell, seed, pretrain_steps, probe)?;
            let dir = run_dir(runs, variant, seed);
            let (want, _) = finetune_spec(args, variant, seed, steps, probe, &pdir, &dir)?;
            let (ft_config, pt_config) = committed_configs(args, variant);
            let pre = pretrain_summary(&pdir).or_else(|| {
                if !recorded_pretrain_is(&pt_config, &pwant) {
                    return None;
                }
                csv_rows(&old_pre, |l| {
                    let f: Vec<&str> = l.split(',').collect();
                    Ok((
                        f[0].to_string(),
                        f[1].parse::<u64>()?,
                        (f[2].parse::<f64>()?, f[3].parse::<f64>()?, f[4] == "true"),
                    ))
                })
                .ok()?
                .into_iter()
                .find(|r| r.0 == variant && r.1 == seed)
                .map(|r| r.2)
            });
            let ft_nan = dir.join("diverged.json").exists();
            let config = out.join(format!("config-{TASK}-{variant}.toml"));
            let ev = if dir.join("final_eval.json").exists() {
                if !config.exists() {
                    std::fs::copy(dir.join("config.toml"), &config)?;
                }
                Some(read_evals(&dir.join("eval.csv"))?)
            } else if carried(args, variant, seed, steps, &want, &pwant) {
                if !config.exists() {
                    std::fs::copy(&ft_config, &config)?;
                }
                Some(read_result_csv(&committed_csv(args, variant, seed))?)
            } else {
                None
            };
            if let Some((err, sat, nan)) = pre {
                std::fs::write(
                    out.join(format!("config-pretrain-{variant}.toml")),
                    portable_pretrain(&pwant).to_toml(),
                )?;
                pre_csv.push_str(&format!("{variant},{seed},{err:.5},{sat:.5},{nan}\n"));
                stability.push_str(&format!(
                    "| {variant} | {seed} | {err:.3} | {sat:.3} | {} | {} | {} |\n",
                    if nan { "yes" } else { "no" },
                    if ft_nan { "yes" } else { "no" },
                    if !nan && !ft_nan && sat < COLLAPSE && ev.is_some() {
                        "yes"
                    } else if ev.is_none() && !ft_nan {
                        "(not finished)"
                    } else {
                        "no"
                    }
                ));
            }
            let Some(ev) = ev else {
                partial.push(format!("{variant} seed {seed}"));
                continue;
            };
            write_result_csv(&out.join(format!("{TASK}-{variant}-seed{seed}.csv")), &ev)?;
            evals.push(ev);
        }
        let es = seed_entries(TASK, variant, &evals);
        if !es.is_empty() {
            curves.push(Curve::from_entries(
                variant,
                &es.iter().collect::<Vec<_>>(),
                true,
            ));
        }
        by_variant.push((variant, es));
    }
    std::fs::write(out.join("pretrain.csv"), pre_csv)?;
    if !curves.is_empty() {
        plot(
            &out.join(format!("learning_curve_{TASK}")),
            &format!("{TASK}: walker presets vs auto-config (IQM, 95% CI)"),
            "eval return",
            &curves,
        )?;
    }
    let at = |es: &[Entry], s: usize| es.iter().find(|e| e.step >= s).cloned();
    let end = crate::experiment::steps_label(steps);
    let mut table = format!("| variant | 30k | 50k | {end} |\n|---|---|---|---|\n");
    let fmt = |e: Option<Entry>| {
        e.map_or("-".into(), |e| {
            format!(
                "{:.1} [{:.1}, {:.1}] ({})",
                e.iqm, e.ci95[0], e.ci95[1], e.seeds
            )
        })
    };
    for (v, es) in &by_variant {
        table.push_str(&format!(
            "| {v} | {} | {} | {} |\n",
            fmt(at(es, 30_000)),
            fmt(at(es, 50_000)),
            fmt(at(es, steps))
        ));
    }
    let mut poi = String::new();
    if let [(_, w), (_, a)] = &by_variant[..] {
        let ps: Vec<String> = [30_000, 50_000, steps]
            .iter()
            .filter_map(|&s| {
                let (x, y) = (at(a, s)?, at(w, s)?);
                let (p, ci) = probability_of_improvement(&x.per_seed, &y.per_seed, s as u32);
                Some(format!(
                    "{}k: {p:.2} [{:.2}, {:.2}]",
                    s / 1000,
                    ci[0],
                    ci[1]
                ))
            })
            .collect();
        poi = format!("\nP(auto-config > walker-presets): {}.\n", ps.join("; "));
    }
    let entries: Vec<Entry> = by_variant.into_iter().flat_map(|x| x.1).collect();
    write_summary(&out, NAME, &command, &entries)?;
    let status = if partial.is_empty() {
        "Complete.".to_string()
    } else {
        format!(
            "**Partial**: `{}` without `--collect-only` runs the rest; not finished: {}.",
            command.replace(" --collect-only", ""),
            partial.join("; ")
        )
    };
    let derived = std::fs::read_to_string(probe)?;
    let keep = reading_placeholder(&staged);
    let readme = format!(
        "# {NAME}\n\nSpec 7.3's auto-config on a body it was not anchored on: the whole method on cheetah \
         (PPO-curiosity pretraining, {pretrain_steps} steps; SAC fine-tuning with the frozen DPT actor on {TASK}, \
         {steps} steps), {seeds} seeds per variant: `walker-presets` (configs/pretrain/cheetah.toml and \
         configs/finetune/sac/cheetah-run.toml, walker's carried over unchanged but for the body) and `auto-config` \
         (the same with the probe's `[pretrain]` and `[train-sac]` tables on top).\n\nCommand: `{command}`\n\n\
         {status}\n\nStable: no non-finite stop in either stage and the explorer's last-round saturation below \
         {COLLAPSE}.\n\n{stability}\n## Fine-tuning (eval return IQM [95% CI] (seeds))\n\n{table}{poi}\n\
         ## The probe's preset\n\n```toml\n{derived}```\n\nFiles: `{TASK}-<variant>-seedS.csv`, `pretrain.csv`, \
         `summary.json`, `learning_curve_{TASK}.png`/`.svg`, `{TASK}-probe.toml`, `config-{TASK}-<variant>.toml` \
         and `config-pretrain-<variant>.toml` (the recorded configurations: a later sitting carries a committed \
         seed only when they are its own, seed and run paths aside).\n{keep}",
    );
    commit_results(staged, readme, NAME, partial.is_empty())
}
