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
//!
//! Run across sittings (run directories need not outlive a session): `--tasks` chooses what a sitting runs, the
//! results always cover both tasks, and a seed whose committed CSV is whole, whose iterations are in the committed
//! `metrics.csv` and whose recorded configurations (`config-<task>-<variant>.toml`, `config-pretrain-<body>.toml`)
//! are this invocation's is carried, not run again.
use crate::experiment::{
    Evals, ExperimentArgs, SeedRuns, commit_results, committed_seed_is, csv_rows,
    portable_pretrain, read_evals, read_result_csv, reading_placeholder, run_phases, sac_job,
    seed_entries, write_result_csv,
};
use crate::experiment_pretrain::{Cell, HUMANOID_PPO, WALKER_PPO, pretrain_job};
use crate::experiment_spec::selected;
use crate::jobs::Job;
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
    Ok((
        want,
        crate::experiment::finetune_args(algo, task, init, dir, sets),
    ))
}

/// [`SeedRuns`] of one seed of a cell on one task.
fn seed_runs(
    args: &ExperimentArgs,
    runs: &Path,
    task: &str,
    variant: &str,
    seed: u64,
    steps: usize,
    pretrain_steps: usize,
) -> Result<SeedRuns> {
    SeedRuns::new(
        args,
        body_cell(task)?,
        seed,
        pretrain_steps,
        run_dir(runs, task, variant, seed),
        |dir, init| run_spec(args, dir, task, variant, seed, steps, init),
    )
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
    let old = args.results.join(NAME);
    let logs = committed_logs(&old);
    if !args.collect_only {
        // Seed-major (a sitting cut short leaves whole comparisons); a seed an earlier sitting committed with this
        // configuration is not run again, and a backbone no run of this sitting needs is not trained.
        let (mut phase1, mut phase2) = (Vec::new(), Vec::new());
        for seed in 0..seeds {
            for task in &tasks {
                let cell = body_cell(task)?;
                // The backbone, when some variant's run of this seed still has to be made.
                let mut pretraining = None;
                for variant in &variants {
                    let r = seed_runs(args, &runs, task, variant, seed, steps, pretrain_steps)?;
                    let label = format!("{task} {variant} seed {seed}");
                    if r.dir.join("final_eval.json").exists() {
                        println!("{label}: done earlier, kept");
                        continue;
                    }
                    let c = Committed {
                        old: &old,
                        logs: &logs,
                        pre: &r.pre.1,
                    };
                    if c.seed(task, variant, seed, steps, &r.want)?.is_some() {
                        println!("{label}: in the committed results, kept");
                        continue;
                    }
                    phase2.extend(sac_job(&r.dir, &r.want, label, r.fresh, steps)?);
                    pretraining = Some(r.pre);
                }
                if let Some((pdir, pwant, psets, rounds)) = pretraining
                    && !phase1.iter().any(|j: &Job| j.dir == pdir)
                {
                    phase1.extend(pretrain_job(
                        &pdir,
                        &pwant,
                        cell.2,
                        &psets,
                        format!("pretrain {} seed {seed}", cell.0),
                        rounds,
                    )?);
                }
            }
        }
        run_phases(NAME, phase1, phase2, args.jobs)?;
    }
    collect(args, &runs, &old, &logs, &variants, seeds, steps)
}

/// `config-pretrain-<body>.toml`: the recorded configuration of a task's backbones.
fn pretrain_config_name(task: &str) -> String {
    format!(
        "config-pretrain-{}.toml",
        task.split('-').next().unwrap_or(task)
    )
}

/// Every logged iteration an earlier sitting committed in `metrics.csv`, by (task, variant, seed); none when there
/// is no readable file.
type CommittedLogs = Vec<((String, String, u64), Logged)>;

fn committed_logs(old: &Path) -> CommittedLogs {
    csv_rows(&old.join("metrics.csv"), |l| {
        let f: Vec<&str> = l.split(',').collect();
        anyhow::ensure!(f.len() == 7, "malformed metrics.csv line {l:?}");
        Ok((
            (f[0].to_string(), f[1].to_string(), f[2].parse()?),
            Logged {
                step: f[3].parse()?,
                saturation: f[4].parse()?,
                q_mean: f[5].parse()?,
                grad_norm: f[6].parse()?,
            },
        ))
    })
    .unwrap_or_default()
}

/// What an earlier sitting committed (run directories need not outlive a session): per-seed evaluation CSVs,
/// `metrics.csv` and the recorded configurations, against which a seed counts only when it is this invocation's.
struct Committed<'a> {
    old: &'a Path,
    logs: &'a CommittedLogs,
    /// The backbones' pretraining configuration of this invocation (for the task's body).
    pre: &'a bsp_pipeline::pretrain::PretrainConfig,
}

impl Committed<'_> {
    /// Seed `seed` of a cell as committed: its evaluations and logged iterations, when its run was whole (an
    /// evaluation at `steps`), its iterations were logged, and the cell's recorded fine-tuning and pretraining
    /// configurations are `want` and this invocation's.
    fn seed(
        &self,
        task: &str,
        variant: &str,
        seed: u64,
        steps: usize,
        want: &SacRunConfig,
    ) -> Result<Option<(Evals, Vec<Logged>)>> {
        let csv = self.old.join(format!("{task}-{variant}-seed{seed}.csv"));
        let ft = self.old.join(format!("config-{task}-{variant}.toml"));
        let pt = self.old.join(pretrain_config_name(task));
        if !committed_seed_is([&csv, &ft, &pt], steps, want, self.pre) {
            return Ok(None);
        }
        let log: Vec<Logged> = self
            .logs
            .iter()
            .filter(|(k, _)| k.0 == task && k.1 == variant && k.2 == seed)
            .map(|(_, l)| *l)
            .collect();
        if log.is_empty() {
            return Ok(None);
        }
        Ok(Some((read_result_csv(&csv)?, log)))
    }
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

/// The results of every task (a sitting's `--tasks` chooses what it runs; the other task's committed seeds are
/// carried), for the chosen variants.
fn collect(
    args: &ExperimentArgs,
    runs: &Path,
    old: &Path,
    logs: &CommittedLogs,
    variants: &[&str],
    seeds: u64,
    steps: usize,
) -> Result<()> {
    let tasks = TASKS;
    let pretrain_steps = args.pretrain_steps.unwrap_or(PRETRAIN_STEPS);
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
        let mut pre_written = false;
        for variant in variants {
            let mut logs_here = Vec::new();
            let mut evals = Vec::new();
            let mut div = Vec::new();
            let mut config_written = false;
            for seed in 0..seeds {
                let SeedRuns {
                    pre: (_, pwant, ..),
                    dir,
                    want,
                    ..
                } = seed_runs(args, runs, task, variant, seed, steps, pretrain_steps)?;
                let c = Committed {
                    old,
                    logs,
                    pre: &pwant,
                };
                let config = out.join(format!("config-{task}-{variant}.toml"));
                let (ev, log) = if dir.join("final_eval.json").exists() {
                    if !config_written {
                        std::fs::copy(dir.join("config.toml"), &config)?;
                    }
                    (read_evals(&dir.join("eval.csv"))?, read_logged(&dir)?)
                } else if let Some(got) = c.seed(task, variant, seed, steps, &want)? {
                    if !config_written {
                        std::fs::copy(old.join(format!("config-{task}-{variant}.toml")), &config)?;
                    }
                    got
                } else {
                    partial.push(format!("{task} {variant} seed {seed}"));
                    continue;
                };
                config_written = true;
                if !pre_written {
                    std::fs::write(
                        out.join(pretrain_config_name(task)),
                        portable_pretrain(&pwant).to_toml(),
                    )?;
                    pre_written = true;
                }
                eval_at = format!(
                    "evaluated every {} steps on {} episodes",
                    want.eval.every, want.eval.episodes
                );
                write_result_csv(&out.join(format!("{task}-{variant}-seed{seed}.csv")), &ev)?;
                for l in &log {
                    long.push_str(&format!(
                        "{task},{variant},{seed},{},{:.4},{:.4},{:.5}\n",
                        l.step, l.saturation, l.q_mean, l.grad_norm
                    ));
                }
                div.push(diverged_at(&log));
                logs_here.push(log);
                evals.push(ev);
            }
            if logs_here.is_empty() {
                continue;
            }
            let logs = &logs_here;
            let es = seed_entries(task, variant, &evals);
            let sat = metric_entries(task, variant, logs, |l| l.saturation);
            let q = metric_entries(task, variant, logs, |l| l.q_mean);
            let g = metric_entries(task, variant, logs, |l| l.grad_norm);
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
            "**Partial**: `{}` without `--collect-only` runs the rest (`--tasks` chooses a sitting's; \
             committed seeds of this configuration are kept, unfinished runs resume from their checkpoints while \
             their run directories are there); not finished: {}.",
            command.replace(" --collect-only", ""),
            partial.join("; ")
        )
    };
    let keep = reading_placeholder(&staged);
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
         `config-<task>-<variant>.toml` (fine-tuning), `config-pretrain-<body>.toml` (the backbones, seed 0). A \
         later sitting carries a committed seed when both recorded configurations are its own (seed and run \
         paths aside).\n{keep}",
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
