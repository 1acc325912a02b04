//! `bsp experiment ablations-walker` (spec 6.3, 6.4a; issue 19): what the body-first framing and each stabilising
//! trick are worth. BSP against the full-observation DPT and one ablation at a time, everything else fixed, each
//! pretrained on walker by pretrain-explorers' PPO curiosity cell (160k steps, its own run per seed and variant)
//! and fine-tuned with the headline's best algorithm, SAC with the frozen DPT actor (`bsp finetune --algo sac`,
//! configs/finetune/sac/<task>.toml), on walker-stand and walker-walk, 5 seeds x 100k environment steps:
//! - `bsp`: the method (its pretraining runs are pretrain-explorers' `walker-ppo`, its fine-tuning runs
//!   finetune-walker's `sac-pretrained`: shared, and carried from results/finetune-walker and, for the pretraining
//!   metrics, results/pretrain-explorers when committed there);
//! - `full-obs`: the task reward as a state feature and in the explorer's reward (`env.reward_in_obs = true`,
//!   `intrinsic.task_reward_weight = 1`; fine-tuned with the feature);
//! - `simnorm-off`: `dpt.simnorm = false` (and the actor's DPT built the same);
//! - `smooth-off`: the explorer's smoothness penalty off (`ppo.smooth_coef = 0`);
//! - `hard-clip`: the explorer's log-std hard-clamped into the same bounds [-5, 2];
//! - `dead-end-off`: no dead-end truncation in pretraining.
//!
//! Fine-tuning's SAC has no smoothness term, no dead-end rule and SB3's hard clamp in every arm, so the last three
//! change pretraining only (ddpg-divergence compares SAC's head under both clips). Run across sittings (run
//! directories need not outlive a session; `--tasks` and `--sitting-seeds` choose a sitting's runs, the results
//! cover both tasks): a seed whose committed result CSV is whole and whose recorded configurations
//! (`config-<task>-<variant>.toml`, `config-pretrain-<variant>.toml`; BSP's also finetune-walker's) are this
//! invocation's is carried, not run again; `--collect-only` writes the results from what is there, marked partial.
use crate::aggregate::probability_of_improvement;
use crate::experiment::{
    ExperimentArgs, SeedRuns, commit_results, committed_seed_is, csv_rows, portable_pretrain,
    read_evals, read_result_csv, reading_placeholder, recorded_pretrain_is, run_phases, sac_job,
    seed_entries, write_result_csv,
};
use crate::experiment_pretrain::{Cell, cell_run, pretrain_job};
use crate::results::{Curve, Entry, plot, stage, write_summary};
use anyhow::{Context, Result};
use bsp_agents::sac::SacRunConfig;
use bsp_pipeline::pretrain::{Algo, PretrainConfig};
use std::path::{Path, PathBuf};

const NAME: &str = "ablations-walker";
const TASKS: [&str; 2] = ["walker-stand", "walker-walk"];
const STEPS: usize = 100_000;
const SEEDS: u64 = 5;
const PRETRAIN_STEPS: usize = 160_000;

/// A variant: its name, its pretraining cell, and its overrides of the SAC fine-tuning preset.
struct Variant {
    name: &'static str,
    cell: Cell,
    finetune: &'static [&'static str],
}

const VARIANTS: [Variant; 6] = [
    Variant {
        name: "bsp",
        cell: crate::experiment_pretrain::WALKER_PPO,
        finetune: &[],
    },
    Variant {
        name: "full-obs",
        cell: (
            "walker",
            Algo::Ppo,
            "ppo-full-obs",
            &["env.reward_in_obs=true", "intrinsic.task_reward_weight=1"],
        ),
        finetune: &["env.reward_in_obs=true"],
    },
    Variant {
        name: "simnorm-off",
        cell: (
            "walker",
            Algo::Ppo,
            "ppo-simnorm-off",
            &["dpt.simnorm=false"],
        ),
        finetune: &["actor.dpt.simnorm=false"],
    },
    Variant {
        name: "smooth-off",
        cell: (
            "walker",
            Algo::Ppo,
            "ppo-smooth-off",
            &["ppo.smooth_coef=0"],
        ),
        finetune: &[],
    },
    Variant {
        name: "hard-clip",
        cell: (
            "walker",
            Algo::Ppo,
            "ppo-hard-clip",
            &["ppo.log_std_bounds={ min = -5.0, max = 2.0, clip = \"hard\" }"],
        ),
        finetune: &[],
    },
    Variant {
        name: "dead-end-off",
        cell: (
            "walker",
            Algo::Ppo,
            "ppo-dead-end-off",
            &["env.dead_end.enabled=false"],
        ),
        finetune: &[],
    },
];

/// The fine-tuning run directory of a seed: BSP's is finetune-walker's `sac-pretrained` run.
fn run_dir(runs_root: &Path, task: &str, v: &Variant, seed: u64) -> PathBuf {
    if v.name == "bsp" {
        runs_root
            .join("finetune-walker")
            .join(format!("{task}-sac-pretrained-seed{seed}"))
    } else {
        runs_root
            .join(NAME)
            .join(format!("{task}-{}-seed{seed}", v.name))
    }
}

/// Where an earlier sitting may have committed seed `seed` of a cell: (per-seed CSV, recorded fine-tuning
/// configuration, recorded pretraining configuration) in this experiment's results and, for BSP, in
/// finetune-walker's too (its `sac-pretrained` runs are BSP's).
fn committed(args: &ExperimentArgs, task: &str, v: &Variant, seed: u64) -> Vec<[PathBuf; 3]> {
    let old = args.results.join(NAME);
    let mut out = vec![[
        old.join(format!("{task}-{}-seed{seed}.csv", v.name)),
        old.join(format!("config-{task}-{}.toml", v.name)),
        old.join(format!("config-pretrain-{}.toml", v.name)),
    ]];
    if v.name == "bsp" {
        let fw = args.results.join("finetune-walker");
        out.push([
            fw.join(format!("{task}-sac-pretrained-seed{seed}.csv")),
            fw.join(format!("config-{task}-sac-pretrained.toml")),
            fw.join("config-pretrain.toml"),
        ]);
    }
    out
}

/// Seed `seed` of a cell as an earlier sitting committed it, whole and with this invocation's configurations
/// (fine-tuning `want`, pretraining `pre`; seed and run paths aside): its CSV and recorded fine-tuning
/// configuration. Run directories need not outlive a session, so these CSVs are what the experiment accumulates
/// across sittings.
fn carried(
    args: &ExperimentArgs,
    task: &str,
    v: &Variant,
    seed: u64,
    steps: usize,
    want: &SacRunConfig,
    pre: &PretrainConfig,
) -> Option<(PathBuf, PathBuf)> {
    committed(args, task, v, seed)
        .into_iter()
        .find(|[csv, ft, pt]| committed_seed_is([csv, ft, pt], steps, want, pre))
        .map(|[csv, ft, _]| (csv, ft))
}

fn selected(args: &ExperimentArgs) -> Result<(Vec<&'static str>, Vec<&'static Variant>)> {
    for t in &args.tasks {
        anyhow::ensure!(
            TASKS.contains(&t.as_str()),
            "--tasks: {t} is not one of {}",
            TASKS.join(", ")
        );
    }
    let names: Vec<&str> = VARIANTS.iter().map(|v| v.name).collect();
    for v in &args.variants {
        anyhow::ensure!(
            names.contains(&v.as_str()),
            "--variants: {v} is not one of {}",
            names.join(", ")
        );
    }
    Ok((
        TASKS
            .iter()
            .copied()
            .filter(|t| args.tasks.is_empty() || args.tasks.iter().any(|x| x == t))
            .collect(),
        VARIANTS
            .iter()
            .filter(|v| args.variants.is_empty() || args.variants.iter().any(|x| x == v.name))
            .collect(),
    ))
}

/// The configuration of one fine-tuning run and the `bsp finetune` arguments that start it.
fn run_spec(
    args: &ExperimentArgs,
    dir: &Path,
    task: &str,
    v: &Variant,
    seed: u64,
    steps: usize,
    init: &str,
) -> Result<(SacRunConfig, Vec<String>)> {
    let mut sets = vec![
        format!("seed={seed}"),
        format!("total_steps={steps}"),
        "sac.threads=1".into(),
    ];
    sets.extend(v.finetune.iter().map(|s| s.to_string()));
    sets.extend(args.sac_sets.iter().cloned());
    let want = bsp_pipeline::finetune::sac_config(task, init, None, &sets)?;
    Ok((
        want,
        crate::experiment::finetune_args("sac", task, init, dir, sets),
    ))
}

/// [`SeedRuns`] of one seed of a cell on one task.
fn seed_runs(
    args: &ExperimentArgs,
    runs_root: &Path,
    task: &str,
    v: &Variant,
    seed: u64,
    steps: usize,
    pretrain_steps: usize,
) -> Result<SeedRuns> {
    SeedRuns::new(
        args,
        v.cell,
        seed,
        pretrain_steps,
        run_dir(runs_root, task, v, seed),
        |dir, init| run_spec(args, dir, task, v, seed, steps, init),
    )
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    anyhow::ensure!(
        !args.no_baseline && args.sets.is_empty() && args.cells.is_empty(),
        "{NAME} takes --tasks, --variants, --seeds, --sitting-seeds, --steps, --sac-set, --pretrain-steps, \
         --pretrain-set, --jobs and --collect-only"
    );
    let seeds = args.seeds.unwrap_or(SEEDS);
    anyhow::ensure!(
        seeds >= 1 && args.jobs >= 1 && args.sitting_seeds != Some(0),
        "need --seeds >= 1, --sitting-seeds >= 1 and --jobs >= 1"
    );
    let steps = args.steps.unwrap_or(STEPS);
    let pretrain_steps = args.pretrain_steps.unwrap_or(PRETRAIN_STEPS);
    let (tasks, variants) = selected(args)?;
    std::fs::create_dir_all(args.runs.join(NAME))?;
    let runs_root = std::path::absolute(&args.runs)?;
    if !args.collect_only {
        let sitting = seeds.min(args.sitting_seeds.unwrap_or(seeds));
        let mut phase1 = Vec::new();
        let mut phase2 = Vec::new();
        for seed in 0..sitting {
            for v in &variants {
                // The pretraining run, when some task's run of this seed still has to be made.
                let mut pretraining = None;
                for task in &tasks {
                    let r = seed_runs(args, &runs_root, task, v, seed, steps, pretrain_steps)?;
                    let label = format!("{task} {} seed {seed}", v.name);
                    if r.dir.join("final_eval.json").exists() {
                        println!("{label}: done earlier, kept");
                        continue;
                    }
                    if carried(args, task, v, seed, steps, &r.want, &r.pre.1).is_some() {
                        println!("{label}: in the committed results, kept");
                        continue;
                    }
                    phase2.extend(sac_job(&r.dir, &r.want, label, r.fresh, steps)?);
                    pretraining = Some(r.pre);
                }
                if let Some((pdir, pwant, sets, rounds)) = pretraining {
                    phase1.extend(pretrain_job(
                        &pdir,
                        &pwant,
                        "ppo",
                        &sets,
                        format!("pretrain {} seed {seed}", v.name),
                        rounds,
                    )?);
                }
            }
        }
        run_phases(NAME, phase1, phase2, args.jobs)?;
    }
    collect(args, &runs_root, &variants, seeds, steps, pretrain_steps)
}

/// The pretraining yardsticks of spec 6.3's table, from a run's last round.
const PRETRAIN_METRICS: [(&str, &str); 6] = [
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

/// The [`PRETRAIN_METRICS`] values from a round's logged values (`f` looks one up by its metrics.jsonl name).
fn yardsticks(f: impl Fn(&str) -> Result<f64>) -> Result<Vec<f64>> {
    Ok(vec![
        f("mlm_loss_heldout")?,
        f("next_state_error_heldout")? / f("copy_last_error_heldout")?,
        f("next_state_k_heldout")? / f("copy_last_k_heldout")?,
        f("intrinsic_mean")?,
        f("coverage_knn_entropy")?,
        f("action_saturation")?,
    ])
}

/// The last round of a pretraining run's metrics.jsonl as the [`PRETRAIN_METRICS`] values.
fn pretrain_values(dir: &Path) -> Result<Vec<f64>> {
    let p = dir.join("metrics.jsonl");
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    let last = text
        .lines()
        .rfind(|l| !l.trim().is_empty())
        .with_context(|| format!("{}: no round logged", p.display()))?;
    let v: serde_json::Value = serde_json::from_str(last)?;
    let f = |k: &str| -> Result<f64> {
        v[k].as_f64()
            .with_context(|| format!("{}: no {k}", p.display()))
    };
    yardsticks(f)
}

/// The last round of seed `seed` of `cell` as pretrain-explorers committed it under `dir` (its
/// `<body>-<variant>-seedS.csv`, read by column name), as the [`PRETRAIN_METRICS`] values, when the cell's
/// recorded `config-<body>-<variant>.toml` is `want` (seed aside) and the CSV's last round is the run's last
/// (`want.rounds`). A cell pretrain-explorers does not run (every ablation's own) has no such files.
fn explorers_values(dir: &Path, cell: Cell, seed: u64, want: &PretrainConfig) -> Option<Vec<f64>> {
    let (body, _, variant, _) = cell;
    if !recorded_pretrain_is(&dir.join(format!("config-{body}-{variant}.toml")), want) {
        return None;
    }
    let text =
        std::fs::read_to_string(dir.join(format!("{body}-{variant}-seed{seed}.csv"))).ok()?;
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let head: Vec<&str> = lines.next()?.split(',').collect();
    let last: Vec<&str> = lines.last()?.split(',').collect();
    let f = |k: &str| -> Option<f64> {
        let i = head.iter().position(|h| *h == k)?;
        last.get(i)?.parse().ok()
    };
    if f("round")? as usize != want.rounds {
        return None;
    }
    yardsticks(|k| f(k).with_context(|| format!("no {k}"))).ok()
}

/// `100k` for 100000 steps; the number itself when it is not a whole thousand.
pub(crate) fn steps_label(steps: usize) -> String {
    if steps % 1000 == 0 {
        format!("{}k", steps / 1000)
    } else {
        steps.to_string()
    }
}

fn fmt_entry(e: Option<&Entry>) -> String {
    e.map_or("-".into(), |e| {
        format!(
            "{:.1} [{:.1}, {:.1}] ({})",
            e.iqm, e.ci95[0], e.ci95[1], e.seeds
        )
    })
}

/// The results of both tasks (a sitting's `--tasks` chooses what it runs; the other's committed seeds are carried),
/// for the chosen variants.
fn collect(
    args: &ExperimentArgs,
    runs_root: &Path,
    variants: &[&Variant],
    seeds: u64,
    steps: usize,
    pretrain_steps: usize,
) -> Result<()> {
    let tasks = TASKS;
    let old = args.results.join(NAME);
    let mut command = format!("bsp experiment {NAME} --seeds {seeds} --steps {steps}");
    if let Some(p) = args.pretrain_steps {
        command.push_str(&format!(" --pretrain-steps {p}"));
    }
    if !args.tasks.is_empty() {
        command.push_str(&format!(" --tasks {}", args.tasks.join(",")));
    }
    if !args.variants.is_empty() {
        command.push_str(&format!(" --variants {}", args.variants.join(",")));
    }
    for x in &args.sac_sets {
        command.push_str(&format!(" --sac-set {x}"));
    }
    for x in &args.pretrain_sets {
        command.push_str(&format!(" --pretrain-set {x}"));
    }
    command.push_str(&format!(" --results {}", args.results.display()));
    let staged = stage(&args.results.join(NAME), NAME, &command, args.force)?;
    let out = staged.dir.clone();
    let mut entries: Vec<Entry> = Vec::new();
    let mut partial = Vec::new();
    // Pretraining: the last round of each variant's runs (carried from the committed pretrain CSV when the run
    // directory is gone).
    let mut pre_table = format!(
        "| variant | seeds | {} |\n|---|---:|{}\n",
        PRETRAIN_METRICS.map(|m| m.1).join(" | "),
        "---|".repeat(PRETRAIN_METRICS.len())
    );
    let mut pre_csv = format!("variant,seed,{}\n", PRETRAIN_METRICS.map(|m| m.0).join(","));
    for v in variants {
        let mut per: Vec<Vec<f64>> = Vec::new();
        for seed in 0..seeds {
            let (dir, want, ..) = cell_run(
                &args.runs,
                v.cell,
                seed,
                pretrain_steps,
                &args.pretrain_sets,
            )?;
            let got = if dir.join("buffer.json").exists() {
                pretrain_values(&dir).ok()
            } else {
                None
            };
            let recorded = old.join(format!("config-pretrain-{}.toml", v.name));
            let got = got.or_else(|| {
                if !recorded_pretrain_is(&recorded, &want) {
                    return None;
                }
                let p = old.join("pretrain.csv");
                csv_rows(&p, |l| {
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
                .ok()?
                .into_iter()
                .find(|r| r.0 == v.name && r.1 == seed)
                .map(|r| r.2)
            });
            // A cell pretrain-explorers ran (BSP's walker-ppo) is carried from its committed per-seed CSVs.
            let got = got.or_else(|| {
                explorers_values(
                    &args.results.join("pretrain-explorers"),
                    v.cell,
                    seed,
                    &want,
                )
            });
            if let Some(vals) = got {
                if per.is_empty() {
                    std::fs::write(
                        out.join(format!("config-pretrain-{}.toml", v.name)),
                        portable_pretrain(&want).to_toml(),
                    )?;
                }
                let s: Vec<String> = vals.iter().map(|x| format!("{x:.5}")).collect();
                pre_csv.push_str(&format!("{},{seed},{}\n", v.name, s.join(",")));
                per.push(vals);
            }
        }
        let cells: Vec<String> = (0..PRETRAIN_METRICS.len())
            .map(|k| {
                let xs: Vec<f64> = per.iter().map(|p| p[k]).collect();
                if xs.is_empty() {
                    "-".into()
                } else {
                    let e = Entry::new("walker", v.name, pretrain_steps, xs);
                    format!("{:.3} [{:.3}, {:.3}]", e.iqm, e.ci95[0], e.ci95[1])
                }
            })
            .collect();
        pre_table.push_str(&format!(
            "| {} | {} | {} |\n",
            v.name,
            per.len(),
            cells.join(" | ")
        ));
    }
    std::fs::write(out.join("pretrain.csv"), pre_csv)?;
    // Fine-tuning.
    let mut ft_table = String::new();
    let mut eval_at = String::new();
    for task in tasks {
        let mut curves = Vec::new();
        let mut by_variant: Vec<(&str, Vec<Entry>)> = Vec::new();
        for v in variants {
            let mut evals = Vec::new();
            let config = out.join(format!("config-{task}-{}.toml", v.name));
            for seed in 0..seeds {
                let SeedRuns {
                    pre: (_, pwant, ..),
                    dir,
                    want,
                    ..
                } = seed_runs(args, runs_root, task, v, seed, steps, pretrain_steps)?;
                let ev = if dir.join("final_eval.json").exists() {
                    if !config.exists() {
                        std::fs::copy(dir.join("config.toml"), &config)?;
                    }
                    read_evals(&dir.join("eval.csv"))?
                } else if let Some((csv, ft)) = carried(args, task, v, seed, steps, &want, &pwant) {
                    if !config.exists() {
                        std::fs::copy(ft, &config)?;
                    }
                    read_result_csv(&csv)?
                } else {
                    partial.push(format!("{task} {} seed {seed}", v.name));
                    continue;
                };
                eval_at = format!(
                    ", evaluated every {} steps on {} episodes",
                    want.eval.every, want.eval.episodes
                );
                write_result_csv(&out.join(format!("{task}-{}-seed{seed}.csv", v.name)), &ev)?;
                evals.push(ev);
            }
            let es = seed_entries(task, v.name, &evals);
            if !es.is_empty() {
                curves.push(Curve::from_entries(
                    v.name,
                    &es.iter().collect::<Vec<_>>(),
                    true,
                ));
            }
            by_variant.push((v.name, es));
        }
        if curves.is_empty() {
            continue;
        }
        plot(
            &out.join(format!("learning_curve_{task}")),
            &format!("{task}: SAC fine-tuning by pretraining variant (IQM, 95% CI)"),
            "eval return",
            &curves,
        )?;
        let at = |es: &[Entry], s: usize| es.iter().find(|e| e.step >= s).cloned();
        let bsp = by_variant
            .iter()
            .find(|(n, _)| *n == "bsp")
            .map(|x| x.1.clone())
            .unwrap_or_default();
        ft_table.push_str(&format!(
            "\n### {task}\n\n| variant | 30k | 50k | {end} | P(variant > bsp) at 30k / 50k / {end} |\n\
             |---|---|---|---|---|\n",
            end = steps_label(steps)
        ));
        for (name, es) in &by_variant {
            let poi: Vec<String> = [30_000, 50_000, steps]
                .iter()
                .map(|&s| match (at(es, s), at(&bsp, s)) {
                    (Some(a), Some(b)) if *name != "bsp" => {
                        let (p, ci) =
                            probability_of_improvement(&a.per_seed, &b.per_seed, s as u32);
                        format!("{p:.2} [{:.2}, {:.2}]", ci[0], ci[1])
                    }
                    _ => "-".into(),
                })
                .collect();
            ft_table.push_str(&format!(
                "| {name} | {} | {} | {} | {} |\n",
                fmt_entry(at(es, 30_000).as_ref()),
                fmt_entry(at(es, 50_000).as_ref()),
                fmt_entry(at(es, steps).as_ref()),
                poi.join(" / ")
            ));
        }
        for (_, es) in by_variant {
            entries.extend(es);
        }
    }
    write_summary(&out, NAME, &command, &entries)?;
    let status = if partial.is_empty() {
        "Complete.".to_string()
    } else {
        format!(
            "**Partial**: `{}` without `--collect-only` runs the rest (`--tasks` and `--sitting-seeds` choose a \
             sitting's; finished and committed seeds of this configuration are kept; unfinished runs resume from \
             their checkpoints while their run directories are there); not finished: {}.",
            command.replace(" --collect-only", ""),
            partial.join("; ")
        )
    };
    let keep = reading_placeholder(&staged);
    let variant_list: Vec<String> = VARIANTS
        .iter()
        .map(|v| {
            let pre = if v.cell.3.is_empty() {
                "the preset".to_string()
            } else {
                v.cell
                    .3
                    .iter()
                    .map(|s| format!("`{s}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let ft = if v.finetune.is_empty() {
                String::new()
            } else {
                format!(
                    "; fine-tuned with {}",
                    v.finetune
                        .iter()
                        .map(|s| format!("`{s}`"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            };
            format!("- `{}`: pretrained with {pre}{ft}\n", v.name)
        })
        .collect();
    let readme = format!(
        "# {NAME}\n\nSpec 6.3 and 6.4a: BSP against the full-observation DPT and each stabilising trick turned off \
         alone, each pretrained on walker (PPO curiosity, {pretrain_steps} steps, one run per seed and variant) and \
         fine-tuned with SAC and the frozen DPT actor (`bsp finetune --algo sac`) on {tasks}; {seeds} seeds x \
         {steps} environment steps{eval_at}.\n\nCommand: `{command}`\n\nVariants:\n\n\
         {variants}\nBSP's runs are finetune-walker's `sac-pretrained` (the same configuration). Fine-tuning's SAC \
         has no smoothness term, no dead-end rule and SB3's hard log-std clamp in every arm, so `smooth-off`, \
         `hard-clip` and `dead-end-off` change pretraining only.\n\n{status}\n\n## Pretraining (last round, IQM \
         [95% CI] over seeds)\n\n{pre_table}\n## Fine-tuning (eval return IQM [95% CI] (seeds); probability of \
         improvement over BSP as rliable reports it)\n{ft_table}\nFiles: `<task>-<variant>-seedS.csv` \
         (evaluations), `pretrain.csv` (each pretraining run's last round), `summary.json` (eval return), \
         `learning_curve_<task>.png`/`.svg`, `config-<task>-<variant>.toml` and `config-pretrain-<variant>.toml` \
         (the recorded configurations: a later sitting carries a committed seed only when they are its own, seed \
         and run paths aside).\n{keep}",
        tasks = tasks.join(" and "),
        variants = variant_list.concat(),
    );
    commit_results(staged, readme, NAME, partial.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every variant's pretraining and fine-tuning configurations parse, BSP's are the method's own (the shared
    /// runs), and each other variant changes its pretraining configuration from BSP's.
    #[test]
    fn every_variant_resolves_and_bsp_is_the_shared_configuration() {
        let root = Path::new("/tmp/bsp-ablations-test");
        let bsp = cell_run(root, VARIANTS[0].cell, 0, 16_000, &[]).unwrap();
        assert!(bsp.0.ends_with("pretrain-explorers/walker-ppo-seed0"));
        for v in &VARIANTS {
            let (dir, want, ..) = cell_run(root, v.cell, 0, 16_000, &[]).unwrap();
            if v.name != "bsp" {
                assert_ne!(want, bsp.1, "{}", v.name);
                assert_ne!(dir, bsp.0);
            }
            let mut sets: Vec<String> = v.finetune.iter().map(|s| s.to_string()).collect();
            sets.push("seed=0".into());
            for task in TASKS {
                bsp_pipeline::finetune::sac_config(task, "random", None, &sets).unwrap();
            }
        }
        assert!(
            run_dir(root, "walker-stand", &VARIANTS[0], 3)
                .ends_with("finetune-walker/walker-stand-sac-pretrained-seed3")
        );
    }

    /// BSP's pretraining metrics come from pretrain-explorers' committed walker-ppo CSV (by column name, last
    /// round) only when its recorded configuration is this one and the last round is the run's last.
    #[test]
    fn bsp_pretraining_metrics_are_carried_from_pretrain_explorers() {
        let dir =
            std::env::temp_dir().join(format!("bsp-ablations-explorers-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let root = Path::new("/tmp/bsp-ablations-test");
        let (_, want, ..) = cell_run(root, VARIANTS[0].cell, 1, 16_000, &[]).unwrap();
        let rounds = want.rounds;
        let head = "body,variant,seed,round,step,mlm_loss_heldout,next_state_error_heldout,copy_last_error_heldout,\
                    next_state_k_heldout,copy_last_k_heldout,intrinsic_mean,action_saturation,coverage_knn_entropy";
        let row =
            |round: usize, mlm: f64| format!("walker,ppo,1,{round},0,{mlm},2,8,5,20,3,0.25,40\n");
        let csv = dir.join("walker-ppo-seed1.csv");
        std::fs::write(&csv, format!("{head}\n{}{}", row(1, 9.0), row(rounds, 0.5))).unwrap();
        // No recorded configuration: nothing carried.
        assert_eq!(explorers_values(&dir, VARIANTS[0].cell, 1, &want), None);
        std::fs::write(
            dir.join("config-walker-ppo.toml"),
            portable_pretrain(&want).to_toml(),
        )
        .unwrap();
        assert_eq!(
            explorers_values(&dir, VARIANTS[0].cell, 1, &want),
            Some(vec![0.5, 0.25, 0.25, 3.0, 40.0, 0.25])
        );
        assert_eq!(
            explorers_values(&dir, VARIANTS[0].cell, 2, &want),
            None,
            "no CSV of seed 2"
        );
        // A run cut short (its last round is not the configuration's last) is not carried.
        std::fs::write(&csv, format!("{head}\n{}", row(rounds - 1, 0.5))).unwrap();
        assert_eq!(explorers_values(&dir, VARIANTS[0].cell, 1, &want), None);
        // Another configuration (the simnorm-off cell's) is not carried either.
        std::fs::write(&csv, format!("{head}\n{}", row(rounds, 0.5))).unwrap();
        let (_, other, ..) = cell_run(root, VARIANTS[2].cell, 1, 16_000, &[]).unwrap();
        assert_eq!(explorers_values(&dir, VARIANTS[0].cell, 1, &other), None);
        // And a cell pretrain-explorers does not run finds no files, even with this configuration.
        assert_eq!(explorers_values(&dir, VARIANTS[2].cell, 1, &want), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
