//! `bsp env ...`: list the tasks, print a seeded reset, replay a dm_control trace.
use anyhow::Result;
use bsp_env::trace::replay;
use bsp_env::{ControlEnv, Env, TaskId};
use clap::Subcommand;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum EnvCommand {
    /// The registered tasks with their observation and action sizes.
    List,
    /// Print the state after `reset(seed)` as JSON: {"qpos": [...], "qvel": [...], "obs": [...]}.
    Reset {
        #[arg(long)]
        task: TaskId,
        #[arg(long, default_value_t = 0)]
        seed: u32,
    },
    /// Record trajectories of a policy into DIR (trajectories.safetensors + meta.json), the DPT's training data.
    Record(RecordArgs),
    /// Inject a dm_control trace's initial state, replay its actions, and report the largest differences;
    /// exits non-zero when any exceeds the tolerance.
    Replay {
        trace: PathBuf,
        #[arg(long, default_value_t = 1e-9)]
        tol: f64,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

/// Policies `bsp env record` can run.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum RecordPolicy {
    /// Actions uniform in the action bounds, independently every step.
    Random,
    /// A trained SAC run's MLP policy (`--model RUN_DIR`) on its own task, whole episodes (`--episodes`), actions
    /// sampled from its squashed Gaussian (`--mean`: its deterministic action).
    Sac,
}

#[derive(clap::Args)]
pub struct RecordArgs {
    /// A task (walker-walk), or a body (walker) to cycle its tasks per episode (random policy; a SAC policy runs
    /// its run's task).
    #[arg(long, required_if_eq("policy", "random"))]
    task: Option<String>,
    #[arg(long, value_enum, default_value = "random")]
    policy: RecordPolicy,
    /// Control steps to record in all (random policy; the last episode is cut short if it does not fit).
    #[arg(long, required_if_eq("policy", "random"))]
    steps: Option<usize>,
    /// The SAC run (`bsp train --algo sac --out DIR`) whose final weights act (`--policy sac`).
    #[arg(long, required_if_eq("policy", "sac"))]
    model: Option<PathBuf>,
    /// Whole episodes to record (`--policy sac`).
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// The policy's deterministic (mean) action instead of a sample (`--policy sac`).
    #[arg(long)]
    mean: bool,
    #[arg(long)]
    out: PathBuf,
    /// Root seed of the env's and the policy's streams.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn record(args: RecordArgs) -> Result<()> {
    if !bsp_core::rundir::is_empty_dir(&args.out)? {
        anyhow::bail!(
            "--out {}: the directory exists and is not empty; bsp env record does not overwrite, choose another",
            args.out.display()
        );
    }
    let dataset = match args.policy {
        RecordPolicy::Random => {
            let (task, steps) = (
                args.task.as_deref().expect("clap requires --task"),
                args.steps.expect("clap requires --steps"),
            );
            let bar = indicatif::ProgressBar::new(steps as u64).with_style(
                indicatif::ProgressStyle::with_template(
                    "recording {bar:40} {pos}/{len} steps (eta {eta})",
                )
                .expect("valid template"),
            );
            let d = bsp_data::record::record_random(task, steps, args.seed, |n| {
                bar.set_position(n as u64)
            })?;
            bar.finish_and_clear();
            d
        }
        RecordPolicy::Sac => {
            let run = args.model.as_deref().expect("clap requires --model");
            if args.task.is_some() || args.steps.is_some() {
                anyhow::bail!(
                    "--policy sac records whole episodes of the run's own task: give --episodes, not --task or --steps"
                );
            }
            anyhow::ensure!(args.episodes > 0, "--episodes must be at least 1");
            let mut sac = bsp_agents::sac::Sac::load_run(run)?;
            sac.record(args.episodes, args.seed, !args.mean)?
        }
    };
    let complete: Vec<f64> = dataset
        .episodes
        .iter()
        .filter(|e| e.end.is_some())
        .map(|e| e.rewards.iter().map(|&r| r as f64).sum())
        .collect();
    dataset.save(&args.out)?;
    println!(
        "recorded {} steps in {} episodes ({} complete, mean return {:.1}) to {}",
        dataset.episodes.iter().map(|e| e.steps()).sum::<usize>(),
        dataset.episodes.len(),
        complete.len(),
        complete.iter().sum::<f64>() / complete.len().max(1) as f64,
        args.out.display()
    );
    Ok(())
}

pub fn run(cmd: EnvCommand) -> Result<()> {
    match cmd {
        EnvCommand::Record(args) => record(args)?,
        EnvCommand::List => {
            println!(
                "{:<25} {:>4} {:>4}  observation parts",
                "task", "obs", "act"
            );
            for task in TaskId::ALL {
                let env = ControlEnv::new(task, 0)?;
                let s = env.spec();
                let parts: Vec<String> = s
                    .obs_parts
                    .iter()
                    .map(|(n, k)| format!("{n}({k})"))
                    .collect();
                println!(
                    "{:<25} {:>4} {:>4}  {}",
                    task.name(),
                    s.obs_dim,
                    s.act_dim,
                    parts.join(" ")
                );
            }
        }
        EnvCommand::Reset { task, seed } => {
            let mut env = ControlEnv::new(task, seed)?;
            let obs = env.reset(Some(seed))?.obs;
            let d = env.physics().data();
            let out = serde_json::json!({"qpos": d.qpos(), "qvel": d.qvel(), "obs": obs});
            println!("{out}");
        }
        EnvCommand::Replay { trace, tol, json } => {
            if !(tol.is_finite() && tol >= 0.0) {
                anyhow::bail!("--tol {tol}: give a finite tolerance >= 0 (e.g. 1e-9)");
            }
            let r = replay(&trace)?;
            let ok = r.max_diff() <= tol && r.episode_end_matches;
            if json {
                println!("{}", serde_json::json!({"report": r, "tol": tol, "ok": ok}));
            } else {
                println!(
                    "{}: {} steps; max |obs diff| {:.3e} (step {}), max |reward diff| {:.3e} (step {}), \
                     reset obs diff {:.3e}, reset state diff {:.3e}, episode end {}",
                    r.task,
                    r.steps,
                    r.max_obs_diff,
                    r.max_obs_diff_step,
                    r.max_reward_diff,
                    r.max_reward_diff_step,
                    r.reset_obs_diff,
                    r.reset_state_diff,
                    if r.episode_end_matches {
                        "matches"
                    } else {
                        "DIFFERS"
                    }
                );
            }
            if !ok {
                anyhow::bail!(
                    "replay of {} differs from dm_control beyond tolerance {tol:e}",
                    trace.display()
                );
            }
        }
    }
    Ok(())
}
