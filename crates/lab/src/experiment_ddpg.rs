//! `bsp experiment ddpg-divergence`: spec 5.2's fine-tuning failure (DDPG on a pretrained DPT, every action
//! component pinned at +-1) reproduced, and what delays or prevents it. On humanoid-stand and walker-stand, with the
//! pretrained DPT actor (the frozen backbone of pretrain-explorers' `<body>-ppo` run of the same seed, 160k
//! reward-free steps; its features and the normalised state feed the actor's MLP), four settings:
//! - `ddpg`: `bsp finetune --algo ddpg` (configs/finetune/ddpg/<task>.toml: SB3's DDPG, exploration noise 0.1);
//! - `ddpg-noise-0.3`: the same with three times the exploration noise (the spec's "larger entropy" knob: a
//!   deterministic actor's only source of action spread);
//! - `sac-hard`: SAC's stochastic head (configs/finetune/sac/<task>.toml) with the log-std clamped into [-5, 2];
//! - `sac-soft`: the same with the soft clip of spec 4.5 in the same bounds (`sac.log_std_clip = "soft"`).
//!
//! 3 seeds x 50k environment steps by default (fixed before the runs), evaluated every 10k on 10 episodes. Each run
//! logs, per 1,000 transitions, the share of the policy's deterministic action components at |a| >= 0.99 on the
//! sampled batches' states (`action_saturation`), the mean Q on the batch (`q_mean`, the Q scale) and the actor's
//! gradient norm. A seed **diverged** at the first logged step from which its saturation stays >= 0.9 to the end of
//! the run (the definition fixed before the runs).
use crate::experiment::{
    ExperimentArgs, commit_results, kept_reading, last_step, read_evals, recorded_config, sac_job,
    seed_entries, write_result_csv,
};
use crate::experiment_pretrain::{
    Cell, HUMANOID_PPO, WALKER_PPO, cell_run, pretrain_job, rounds_done,
};
use crate::jobs::{Job, run_jobs};
use crate::results::{Curve, Entry, plot, stage, write_summary};
use anyhow::{Context, Result, bail};
use bsp_agents::sac::SacRunConfig;
use std::path::{Path, PathBuf};

const NAME: &str = "ddpg-divergence";
const TASKS: [&str; 2] = ["humanoid-stand", "walker-stand"];
const VARIANTS: [&str; 4] = ["ddpg", "ddpg-noise-0.3", "sac-hard", "sac-soft"];
const STEPS: usize = 50_000;
const SEEDS: u64 = 3;
/// The pretraining budget of the backbones (finetune-walker's).
const PRETRAIN_STEPS: usize = 160_000;
/// Saturation at or above this, to the end of the run, is divergence.
const DIVERGED: f64 = 0.9;

/// The pretraining cell whose runs give `task`'s backbones.
fn body_cell(task: &str) -> Result<Cell> {
    match task.split('-').next() {
        Some("humanoid") => Ok(HUMANOID_PPO),
        Some("walker") => Ok(WALKER_PPO),
        _ => bail!("{task}: no pretraining cell for its body"),
    }
}

/// The overrides of a variant on its algorithm's fine-tuning preset.
fn variant_sets(variant: &str) -> Result<(&'static str, Vec<String>)> {
    Ok(match variant {
        "ddpg" => ("ddpg", vec![]),
        "ddpg-noise-0.3" => ("ddpg", vec!["sac.action_noise=0.3".into()]),
        "sac-hard" => ("sac", vec!["sac.log_std_min=-5".into()]),
        "sac-soft" => (
            "sac",
            vec![
                "sac.log_std_min=-5".into(),
                "sac.log_std_clip=\"soft\"".into(),
            ],
        ),
        v => bail!("unknown variant {v} ({})", VARIANTS.join(", ")),
    })
}

fn run_dir(runs: &Path, task: &str, variant: &str, seed: u64) -> PathBuf {
    runs.join(format!("{task}-{variant}-seed{seed}"))
}

/// The configuration of one run and the `bsp finetune` arguments that start it.
fn run_spec(
    args: &ExperimentArgs,
    dir: &Path,
    task: &str,
    variant: &str,
    seed: u64,
    steps: usize,
    init: &str,
) -> Result<(SacRunConfig, Vec<String>)> {
    let (algo, extra) = variant_sets(variant)?;
    let mut sets = vec![
        format!("seed={seed}"),
        format!("total_steps={steps}"),
        "sac.threads=1".into(),
    ];
    sets.extend(extra);
    sets.extend(args.sets.iter().cloned());
    let want = match algo {
        "ddpg" => bsp_pipeline::finetune::ddpg_config(task, init, None, &sets)?,
        _ => bsp_pipeline::finetune::sac_config(task, init, None, &sets)?,
    };
    let mut a: Vec<String> = [
        "finetune", "--algo", algo, "--task", task, "--init", init, "--log", "--out",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.push(dir.display().to_string());
    for s in sets {
        a.extend(["--set".into(), s]);
    }
    Ok((want, a))
}

fn selected<'a>(given: &'a [String], all: &[&'a str], what: &str) -> Result<Vec<&'a str>> {
    for g in given {
        anyhow::ensure!(
            all.contains(&g.as_str()),
            "--{what}: {g} is not one of {}",
            all.join(", ")
        );
    }
    Ok(all
        .iter()
        .copied()
        .filter(|x| given.is_empty() || given.iter().any(|g| g == x))
        .collect())
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    anyhow::ensure!(
        !args.no_baseline
            && args.sitting_seeds.is_none()
            && args.sac_sets.is_empty()
            && args.cells.is_empty(),
        "{NAME} takes --tasks, --variants, --seeds, --steps, --set, --pretrain-steps, --pretrain-set, --jobs and \
         --collect-only"
    );
    let seeds = args.seeds.unwrap_or(SEEDS);
    anyhow::ensure!(
        seeds >= 1 && args.jobs >= 1,
        "need --seeds >= 1 and --jobs >= 1"
    );
    let steps = args.steps.unwrap_or(STEPS);
    let pretrain_steps = args.pretrain_steps.unwrap_or(PRETRAIN_STEPS);
    let tasks = selected(&args.tasks, &TASKS, "tasks")?;
    let variants = selected(&args.variants, &VARIANTS, "variants")?;
    let runs = args.runs.join(NAME);
    std::fs::create_dir_all(&runs)?;
    let runs = runs.canonicalize()?;
    if !args.collect_only {
        // Phase 1: the backbones (pretrain-explorers' runs, shared with it and with finetune-walker).
        let mut phase1 = Vec::new();
        for seed in 0..seeds {
            for task in &tasks {
                let cell = body_cell(task)?;
                let (dir, want, sets, rounds) =
                    cell_run(&args.runs, cell, seed, pretrain_steps, &args.pretrain_sets)?;
                if phase1.iter().any(|j: &Job| j.dir == dir) {
                    continue;
                }
                phase1.extend(pretrain_job(
                    &dir,
                    &want,
                    cell.2,
                    &sets,
                    format!("pretrain {} seed {seed}", cell.0),
                    rounds,
                )?);
            }
        }
        run_jobs(
            &format!("{NAME} pretraining"),
            "rounds",
            phase1,
            args.jobs,
            rounds_done,
        )?;
        // Phase 2: seed-major, so that a sitting cut short leaves whole comparisons.
        let mut phase2 = Vec::new();
        for seed in 0..seeds {
            for task in &tasks {
                let init = cell_run(
                    &args.runs,
                    body_cell(task)?,
                    seed,
                    pretrain_steps,
                    &args.pretrain_sets,
                )?
                .0
                .display()
                .to_string();
                for variant in &variants {
                    let dir = run_dir(&runs, task, variant, seed);
                    let label = format!("{task} {variant} seed {seed}");
                    let (want, fresh) = run_spec(args, &dir, task, variant, seed, steps, &init)?;
                    phase2.extend(sac_job(&dir, &want, label, fresh, steps)?);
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
    }
    collect(args, &runs, &tasks, &variants, seeds, steps)
}

/// One logged iteration of a run's metrics.jsonl.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Logged {
    pub step: usize,
    pub saturation: f64,
    pub q_mean: f64,
    pub grad_norm: f64,
}

fn read_logged(dir: &Path) -> Result<Vec<Logged>> {
    let p = dir.join("metrics.jsonl");
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    let mut out = Vec::new();
    for l in text.lines().filter(|l| !l.trim().is_empty()) {
        let v: serde_json::Value =
            serde_json::from_str(l).with_context(|| format!("corrupt line in {}", p.display()))?;
        let f = |k: &str| -> Result<f64> {
            v[k].as_f64()
                .with_context(|| format!("{}: a line without {k}", p.display()))
        };
        out.push(Logged {
            step: f("step")? as usize,
            saturation: f("action_saturation")?,
            q_mean: f("q_mean")?,
            grad_norm: f("actor_grad_norm")?,
        });
    }
    Ok(out)
}

/// The first logged step from which saturation stays >= [`DIVERGED`] to the last logged iteration (None: it does
/// not). Iterations before learning starts (no gradient step: saturation 0) count as below.
pub(crate) fn diverged_at(log: &[Logged]) -> Option<usize> {
    let mut at = None;
    for l in log {
        if l.saturation >= DIVERGED {
            at.get_or_insert(l.step);
        } else {
            at = None;
        }
    }
    at
}

/// IQM curves of one metric over seeds, at the steps every seed logged.
fn metric_entries(
    task: &str,
    variant: &str,
    logs: &[Vec<Logged>],
    f: fn(&Logged) -> f64,
) -> Vec<Entry> {
    let Some(first) = logs.first() else {
        return Vec::new();
    };
    first
        .iter()
        .map(|l| l.step)
        .filter_map(|s| {
            let per: Option<Vec<f64>> = logs
                .iter()
                .map(|log| log.iter().find(|x| x.step == s).map(f))
                .collect();
            per.map(|p| Entry::new(task, variant, s, p))
        })
        .collect()
}

fn refs(e: &[Entry]) -> Vec<&Entry> {
    e.iter().collect()
}

fn collect(
    args: &ExperimentArgs,
    runs: &Path,
    tasks: &[&str],
    variants: &[&str],
    seeds: u64,
    steps: usize,
) -> Result<()> {
    let mut command = format!("bsp experiment {NAME} --seeds {seeds} --steps {steps}");
    if let Some(p) = args.pretrain_steps {
        command.push_str(&format!(" --pretrain-steps {p}"));
    }
    for x in &args.pretrain_sets {
        command.push_str(&format!(" --pretrain-set {x}"));
    }
    if !args.tasks.is_empty() {
        command.push_str(&format!(" --tasks {}", args.tasks.join(",")));
    }
    if !args.variants.is_empty() {
        command.push_str(&format!(" --variants {}", args.variants.join(",")));
    }
    for x in &args.sets {
        command.push_str(&format!(" --set {x}"));
    }
    command.push_str(&format!(" --results {}", args.results.display()));
    let staged = stage(&args.results.join(NAME), NAME, &command, args.force)?;
    let out = staged.dir.clone();
    let mut entries = Vec::new();
    let mut partial = Vec::new();
    let mut eval_at = String::new();
    let mut long =
        String::from("task,variant,seed,step,action_saturation,q_mean,actor_grad_norm\n");
    let mut table = String::from(
        "| task | variant | seeds | eval return at the end, IQM [95% CI] | saturation at the end | diverged \
         (saturation >= 0.9 to the end), per seed | Q scale at the end | actor gradient norm at the end |\n\
         |---|---|---:|---|---|---|---|---|\n",
    );
    for task in tasks {
        let mut sat_curves = Vec::new();
        let mut q_curves = Vec::new();
        let mut g_curves = Vec::new();
        let mut ret_curves = Vec::new();
        for variant in variants {
            let mut logs = Vec::new();
            let mut evals = Vec::new();
            let mut div = Vec::new();
            for seed in 0..seeds {
                let dir = run_dir(runs, task, variant, seed);
                if !dir.join("final_eval.json").exists() {
                    partial.push(format!("{task} {variant} seed {seed}"));
                    continue;
                }
                let log = read_logged(&dir)?;
                let ev = read_evals(&dir.join("eval.csv"))?;
                write_result_csv(&out.join(format!("{task}-{variant}-seed{seed}.csv")), &ev)?;
                for l in &log {
                    long.push_str(&format!(
                        "{task},{variant},{seed},{},{:.4},{:.4},{:.5}\n",
                        l.step, l.saturation, l.q_mean, l.grad_norm
                    ));
                }
                if seed == 0 {
                    std::fs::copy(
                        dir.join("config.toml"),
                        out.join(format!("config-{task}-{variant}.toml")),
                    )?;
                    let c = recorded_config(&dir, |t| SacRunConfig::parse(t, &[]))?;
                    eval_at = format!(
                        "evaluated every {} steps on {} episodes",
                        c.eval.every, c.eval.episodes
                    );
                }
                div.push(diverged_at(&log));
                logs.push(log);
                evals.push(ev);
            }
            if logs.is_empty() {
                continue;
            }
            let es = seed_entries(task, variant, &evals);
            let sat = metric_entries(task, variant, &logs, |l| l.saturation);
            let q = metric_entries(task, variant, &logs, |l| l.q_mean);
            let g = metric_entries(task, variant, &logs, |l| l.grad_norm);
            let last = |e: &[Entry]| {
                e.last().map_or("-".to_string(), |x| {
                    format!("{:.3} [{:.3}, {:.3}]", x.iqm, x.ci95[0], x.ci95[1])
                })
            };
            let divs: Vec<String> = div
                .iter()
                .map(|d| d.map_or("no".to_string(), |s| format!("at {s}")))
                .collect();
            table.push_str(&format!(
                "| {task} | {variant} | {} | {} | {} | {} | {} | {} |\n",
                logs.len(),
                es.last().map_or("-".to_string(), |x| format!(
                    "{:.1} [{:.1}, {:.1}]",
                    x.iqm, x.ci95[0], x.ci95[1]
                )),
                last(&sat),
                divs.join(", "),
                last(&q),
                last(&g),
            ));
            sat_curves.push(Curve::from_entries(variant, &refs(&sat), true));
            q_curves.push(Curve::from_entries(variant, &refs(&q), true));
            g_curves.push(Curve::from_entries(variant, &refs(&g), true));
            ret_curves.push(Curve::from_entries(variant, &refs(&es), true));
            entries.extend(es);
        }
        if sat_curves.is_empty() {
            continue;
        }
        for (stem, title, y, curves) in [
            (
                "saturation",
                "action saturation (share of |a| >= 0.99)",
                "saturation",
                &sat_curves,
            ),
            ("q_mean", "Q scale (mean Q on the batch)", "Q", &q_curves),
            (
                "actor_grad_norm",
                "actor gradient norm",
                "gradient norm",
                &g_curves,
            ),
            ("learning_curve", "eval return", "eval return", &ret_curves),
        ] {
            plot(
                &out.join(format!("{stem}_{task}")),
                &format!("{task}: {title} (IQM, 95% CI)"),
                y,
                curves,
            )?;
        }
    }
    std::fs::write(out.join("metrics.csv"), long)?;
    write_summary(&out, NAME, &command, &entries)?;
    let status = if partial.is_empty() {
        "Complete.".to_string()
    } else {
        format!(
            "**Partial**: `{}` without `--collect-only` runs the rest (unfinished runs resume from their \
             checkpoints while their run directories are there); not finished: {}.",
            command.replace(" --collect-only", ""),
            partial.join("; ")
        )
    };
    let keep = kept_reading(&args.results.join(NAME).join("README.md"));
    let readme = format!(
        "# {NAME}\n\nSpec 5.2's fine-tuning failure: DDPG on the pretrained DPT actor (the frozen backbone of \
         pretrain-explorers' `<body>-ppo` run of the seed, {PRETRAIN_STEPS} reward-free steps) against a larger \
         exploration noise and SAC's stochastic head under the hard clamp and the soft log-std clip (both in \
         [-5, 2]), on {tasks}; {seeds} seeds x {steps} environment steps, {eval_at}.\n\n\
         Command: `{command}`\n\nVariants: `ddpg` (`bsp finetune --algo ddpg`, configs/finetune/ddpg/<task>.toml, \
         exploration noise 0.1), `ddpg-noise-0.3` (`--set sac.action_noise=0.3`), `sac-hard` (`bsp finetune --algo \
         sac`, `--set sac.log_std_min=-5`), `sac-soft` (the same with `--set sac.log_std_clip=\"soft\"`). \
         Divergence, fixed before the runs: saturation (the share of the policy's deterministic action components \
         with |a| >= 0.99 on the sampled batches' states, logged per 1,000 transitions) at or above {DIVERGED} \
         from some logged step to the end of the run.\n\n{status}\n\n{table}\nFiles: `<task>-<variant>-seedS.csv` \
         (evaluations), `metrics.csv` (every logged iteration: saturation, Q scale, actor gradient norm), \
         `summary.json` (eval return), plots `saturation_<task>` (Figure 5's failure mode), `q_mean_<task>`, \
         `actor_grad_norm_<task>`, `learning_curve_<task>` (IQM with its 95% band, thin lines: seeds), \
         `config-<task>-<variant>.toml`.\n\n## Reading\n{keep}",
        tasks = tasks.join(" and "),
    );
    commit_results(staged, readme, NAME, partial.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn log(sats: &[f64]) -> Vec<Logged> {
        sats.iter()
            .enumerate()
            .map(|(i, &s)| Logged {
                step: 1000 * (i + 1),
                saturation: s,
                q_mean: 0.0,
                grad_norm: 0.0,
            })
            .collect()
    }

    #[test]
    fn a_runs_log_sits_beside_it_whatever_dots_its_name_has() {
        let log = crate::experiment::log_beside(Path::new("/r/walker-stand-ddpg-noise-0.3-seed1"));
        assert_eq!(log, Path::new("/r/walker-stand-ddpg-noise-0.3-seed1.log"));
    }

    #[test]
    fn divergence_is_saturation_that_stays_to_the_end() {
        assert_eq!(diverged_at(&log(&[])), None);
        assert_eq!(diverged_at(&log(&[0.0, 0.2, 0.5])), None);
        assert_eq!(diverged_at(&log(&[0.0, 0.95, 0.99, 1.0])), Some(2000));
        // A spell at the bounds that recovers is not divergence; the last one that lasts is.
        assert_eq!(diverged_at(&log(&[0.95, 0.2, 0.9, 0.91])), Some(3000));
        assert_eq!(diverged_at(&log(&[0.95, 0.96, 0.5])), None);
    }

    #[test]
    fn every_variant_has_a_configuration_and_bad_names_are_refused() {
        for v in VARIANTS {
            let (algo, sets) = variant_sets(v).unwrap();
            let init = "random";
            for task in TASKS {
                let c = match algo {
                    "ddpg" => bsp_pipeline::finetune::ddpg_config(task, init, None, &sets),
                    _ => bsp_pipeline::finetune::sac_config(task, init, None, &sets),
                }
                .unwrap();
                assert_eq!(c.is_ddpg(), algo == "ddpg", "{v}");
                assert_eq!(c.env.task, task);
            }
        }
        assert!(variant_sets("sac").is_err());
        assert!(body_cell("cheetah-run").is_err());
        let e = selected(&["ddpg-x".to_string()], &VARIANTS, "variants").unwrap_err();
        assert!(e.to_string().contains("ddpg-noise-0.3"), "{e}");
    }
}
