//! `bsp rollout`: uniform-random-policy episodes of every task, with returns and speed.
use anyhow::Result;
use bsp_env::TaskId;
use clap::Args;

#[derive(Args)]
pub struct RolloutArgs {
    /// Episodes per task.
    #[arg(long, default_value_t = 1)]
    episodes: usize,
    /// Root seed (each task's env and action stream derive from it).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Only these tasks (default: all of them).
    #[arg(long, value_delimiter = ',')]
    task: Vec<TaskId>,
}

pub fn run(args: RolloutArgs) -> Result<()> {
    anyhow::ensure!(args.episodes >= 1, "--episodes must be at least 1");
    let tasks = if args.task.is_empty() {
        TaskId::ALL.to_vec()
    } else {
        args.task
    };
    println!(
        "random-policy rollouts, {} episode(s) per task, root seed {}",
        args.episodes, args.seed
    );
    println!(
        "{:<16} {:>12} {:>12} {:>14}",
        "task", "mean return", "min return", "env steps/s"
    );
    for (i, &task) in tasks.iter().enumerate() {
        let r = bsp_lab::rollout::random_rollouts(task, i as u64, args.episodes, args.seed)?;
        let mean = r.returns.iter().sum::<f64>() / r.returns.len() as f64;
        let min = r.returns.iter().copied().fold(f64::INFINITY, f64::min);
        println!(
            "{:<16} {:>12.2} {:>12.2} {:>14.0}",
            task.name(),
            mean,
            min,
            r.steps_per_second
        );
    }
    Ok(())
}
