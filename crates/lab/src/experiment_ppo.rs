//! `bsp experiment ppo-walker-stand`: PPO with the MLP actor on walker-stand, 5 seeds x 1M steps. Each seed is a
//! `bsp train` run of its own (`runs/experiments/ppo-walker-stand/seedS`); a seed whose run directory is gone is
//! carried from the committed results when their `config-seed0.toml` is this invocation's configuration.
use crate::experiment::{
    Evals, ExperimentArgs, any_job, bsp_args, last_step, read_evals, read_result_csv,
};
use crate::jobs::run_jobs;
use anyhow::{Context, Result};
use bsp_results::{Curve, Entry, plot, stage, write_summary};
use std::path::{Path, PathBuf};

struct Spec {
    name: &'static str,
    task: &'static str,
    variant: &'static str,
    steps: usize,
}

/// The experiment: PPO's MLP actor on walker-stand at 1M steps.
const SPEC: Spec = Spec {
    name: "ppo-walker-stand",
    task: "walker-stand",
    variant: "ppo-mlp",
    steps: 1_000_000,
};

pub(crate) fn run(args: &ExperimentArgs) -> Result<()> {
    anyhow::ensure!(
        args.tasks.is_empty()
            && args.pretrain_steps.is_none()
            && !args.no_baseline
            && args.variants.is_empty()
            && args.sitting_seeds.is_none()
            && args.sac_sets.is_empty()
            && args.pretrain_sets.is_empty(),
        "--tasks, --variants, --sitting-seeds, --pretrain-steps, --pretrain-set, --sac-set and --no-baseline are \
         options of finetune-walker"
    );
    let s = SPEC;
    let seeds = args.seeds.unwrap_or(5);
    anyhow::ensure!(
        seeds >= 1 && args.jobs >= 1,
        "need --seeds >= 1 and --jobs >= 1"
    );
    let steps = args.steps.unwrap_or(s.steps);
    let runs = args.runs.join(s.name);
    std::fs::create_dir_all(&runs)?;
    let preset =
        bsp_agents::presets::preset("ppo", s.task).context("experiment task has no preset")?;
    let mut jobs = Vec::new();
    for seed in 0..seeds {
        if args.collect_only {
            break;
        }
        let dir = runs.join(format!("seed{seed}"));
        let (want, fresh) = ppo_seed(&s, preset, args, seed, steps, &dir)?;
        let want = bsp_agents::AnyConfig::Ppo(want);
        jobs.extend(any_job(&dir, &want, format!("seed {seed}"), fresh, steps)?);
    }
    run_jobs(s.name, "steps", jobs, args.jobs, |d| last_step(d) as u64)?;
    aggregate(&s, &runs, args, seeds, steps)
}

/// Seed `seed`'s configuration in ppo-walker-stand and the `bsp train` arguments that start it in `dir`.
fn ppo_seed(
    s: &Spec,
    preset: &str,
    args: &ExperimentArgs,
    seed: u64,
    steps: usize,
    dir: &Path,
) -> Result<(bsp_agents::RunConfig, Vec<String>)> {
    let mut sets = vec![
        format!("seed={seed}"),
        format!("total_steps={steps}"),
        "ppo.threads=1".to_string(),
    ];
    sets.extend(args.sets.iter().cloned());
    let mut want_sets = vec![format!("env.task={:?}", s.task)];
    want_sets.extend(sets.iter().cloned());
    let want = bsp_agents::RunConfig::parse(preset, &want_sets)
        .with_context(|| format!("the configuration of seed {seed} (--set)"))?;
    let fresh = bsp_args(&["train", "--algo", "ppo", "--task", s.task], dir, sets);
    Ok((want, fresh))
}

/// A seed's evaluations and its configuration file: from its run directory, else the seed an earlier sitting
/// committed (`VARIANT-seedS.csv`) when the committed `config-seed0.toml` is this invocation's configuration
/// (seed aside).
fn ppo_seed_evals(
    s: &Spec,
    runs: &Path,
    args: &ExperimentArgs,
    seed: u64,
    steps: usize,
) -> Result<(Evals, PathBuf)> {
    let dir = runs.join(format!("seed{seed}"));
    if dir.join("eval.csv").exists() {
        return Ok((read_evals(&dir.join("eval.csv"))?, dir.join("config.toml")));
    }
    let old = args.results.join(s.name);
    let config = old.join("config-seed0.toml");
    let preset =
        bsp_agents::presets::preset("ppo", s.task).context("experiment task has no preset")?;
    let mut want = ppo_seed(s, preset, args, seed, steps, &dir)?.0;
    want.seed = 0;
    let same = std::fs::read_to_string(&config)
        .ok()
        .and_then(|t| bsp_agents::RunConfig::parse(&t, &[]).ok())
        .is_some_and(|c| c == want);
    let csv = old.join(format!("{}-seed{seed}.csv", s.variant));
    anyhow::ensure!(
        same && csv.exists(),
        "seed {seed}: no run directory ({}) and no committed seed of this configuration in {}",
        dir.display(),
        old.display()
    );
    Ok((read_result_csv(&csv)?, config))
}

fn aggregate(s: &Spec, runs: &Path, args: &ExperimentArgs, seeds: u64, steps: usize) -> Result<()> {
    let mut command = format!(
        "bsp experiment {} --seeds {} --steps {steps}",
        s.name, seeds
    );
    for x in &args.sets {
        command.push_str(&format!(" --set {x}"));
    }
    command.push_str(&format!(" --results {}", args.results.display()));
    let staged = stage(&args.results.join(s.name), s.name, &command, args.force)?;
    let out = staged.dir.clone();
    let mut curves: Vec<Vec<(usize, f64)>> = Vec::new();
    let mut long = String::from("variant,seed,step,eval_return\n");
    let mut config0 = None;
    for seed in 0..seeds {
        let (evals, config) = ppo_seed_evals(s, runs, args, seed, steps)?;
        let mut csv = String::from("step,eval_return,episode_returns\n");
        for (step, mean, eps) in &evals {
            let e: Vec<String> = eps.iter().map(|x| format!("{x:.3}")).collect();
            csv.push_str(&format!("{step},{mean:.3},{}\n", e.join(" ")));
            long.push_str(&format!("{},{seed},{step},{mean:.3}\n", s.variant));
        }
        std::fs::write(out.join(format!("{}-seed{seed}.csv", s.variant)), csv)?;
        curves.push(evals.iter().map(|e| (e.0, e.1)).collect());
        if seed == 0 {
            std::fs::copy(&config, out.join("config-seed0.toml"))?;
            config0 = Some(config);
        }
    }
    std::fs::write(out.join("eval_curves.csv"), long)?;
    let n = curves.iter().map(Vec::len).min().unwrap_or(0);
    for c in &curves {
        anyhow::ensure!(
            c.iter()
                .take(n)
                .map(|x| x.0)
                .eq(curves[0].iter().take(n).map(|x| x.0)),
            "seeds were evaluated at different steps; were they trained with different configs?"
        );
    }
    let entries: Vec<Entry> = (0..n)
        .map(|i| {
            Entry::new(
                s.task,
                s.variant,
                curves[0][i].0,
                curves.iter().map(|c| c[i].1).collect(),
            )
        })
        .collect();
    // What the README says of the schedule comes from the configuration the seeds ran.
    let config0 = config0.context("no seeds")?;
    let cfg = bsp_agents::RunConfig::parse(&std::fs::read_to_string(&config0)?, &[])
        .map_err(|e| anyhow::anyhow!("{}: {e}", config0.display()))?;
    let (every, episodes) = (cfg.eval.every, cfg.eval.episodes);
    write_summary(&out, s.name, &command, &entries)?;
    let refs: Vec<&Entry> = entries.iter().collect();
    plot(
        &out.join("learning_curve"),
        &format!(
            "{}: {} eval return (IQM, 95% CI, {} seeds)",
            s.task, s.variant, seeds
        ),
        &format!("eval return ({episodes} deterministic episodes)"),
        &[Curve::from_entries(s.variant, &refs, true)],
    )?;
    let last = entries.last().context("no evaluations")?;
    let at = |k: usize| entries.iter().find(|e| e.step >= k);
    let mut table = String::from("| step | IQM | 95% CI | per seed |\n|---:|---:|---|---|\n");
    for k in [100_000, 250_000, 500_000, 750_000, steps] {
        if let Some(e) = at(k) {
            let ps: Vec<String> = e.per_seed.iter().map(|x| format!("{x:.0}")).collect();
            table.push_str(&format!(
                "| {} | {:.1} | [{:.1}, {:.1}] | {} |\n",
                e.step,
                e.iqm,
                e.ci95[0],
                e.ci95[1],
                ps.join(", ")
            ));
        }
    }
    let tail: Vec<f64> = curves
        .iter()
        .map(|c| {
            let k = c.len().min(5);
            c[c.len() - k..].iter().map(|x| x.1).sum::<f64>() / k as f64
        })
        .collect();
    let tail_entry = Entry::new(s.task, s.variant, last.step, tail);
    let peak = entries
        .iter()
        .max_by(|a, b| a.iqm.total_cmp(&b.iqm))
        .context("no evaluations")?;
    let ps: Vec<String> = tail_entry
        .per_seed
        .iter()
        .map(|x| format!("{x:.0}"))
        .collect();
    let smooth = format!(
        "Each seed's mean over its last 5 evaluations (single evaluations swing by 100-200 between neighbours): IQM \
         {:.1} [{:.1}, {:.1}] (per seed {}). Peak IQM over the run: {:.1} at step {}.",
        tail_entry.iqm,
        tail_entry.ci95[0],
        tail_entry.ci95[1],
        ps.join(", "),
        peak.iqm,
        peak.step
    );
    let readme = format!(
        "# {name}\n\nPPO with the MLP actor (variant `{variant}`) on {task}, {seeds} seeds x {steps} environment \
         steps, evaluated every {every} steps (0: at the start and the end only) on {episodes} deterministic \
         episodes of separately seeded envs. Configuration: `configs/ppo/{task}.toml` (resolved: \
         `config-seed0.toml`).\n\nCommand: `{command}`\n\n\
         Final IQM over seeds: **{iqm:.1}** (95% bootstrap CI [{lo:.1}, {hi:.1}]) at step {step}; goal >= 600: \
         {verdict}. {smooth}\n\n{table}\nFiles: `{variant}-seedS.csv` (every evaluation of seed S, with the {episodes} \
         episode returns), `eval_curves.csv` (all seeds, long format), `summary.json` (one entry per eval step), \
         `learning_curve.png`/`.svg` (IQM with its 95% band, thin lines: seeds).\n",
        name = s.name,
        variant = s.variant,
        task = s.task,
        seeds = seeds,
        iqm = last.iqm,
        lo = last.ci95[0],
        hi = last.ci95[1],
        step = last.step,
        verdict = if last.iqm >= 600.0 { "met" } else { "not met" },
    );
    let out = staged.commit(readme)?;
    println!(
        "{}: final IQM {:.1} [{:.1}, {:.1}] over {} seeds; results in {}",
        s.name,
        last.iqm,
        last.ci95[0],
        last.ci95[1],
        seeds,
        out.display()
    );
    Ok(())
}
