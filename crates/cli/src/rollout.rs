//! `bsp rollout`: uniform-random-policy episodes of every task, with returns and speed.
use anyhow::Result;
use bsp_core::{RandomState, derive_seed};
use bsp_env::{ControlEnv, Env, TaskId};
use clap::Args;
use std::time::Instant;

#[derive(Args)]
pub struct RolloutArgs {
    /// Episodes per task.
    #[arg(long, default_value_t = 1)]
    episodes: usize,
    /// Root seed (each task's env and action stream derive from it).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Only these tasks (default: all six).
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
        let mut env = ControlEnv::new(task, derive_seed(args.seed, "rollout-env", i as u64))?;
        let mut policy = RandomState::new(derive_seed(args.seed, "rollout-policy", i as u64));
        let act_dim = env.spec().act_dim;
        let mut action = vec![0.0; act_dim];
        let mut returns = Vec::with_capacity(args.episodes);
        let (mut steps, start) = (0usize, Instant::now());
        for _ in 0..args.episodes {
            env.reset(None)?;
            let mut ret = 0.0;
            loop {
                action
                    .iter_mut()
                    .for_each(|a| *a = policy.uniform(-1.0, 1.0));
                let t = env.step(&action)?;
                ret += t.reward;
                steps += 1;
                if t.done() {
                    break;
                }
            }
            returns.push(ret);
        }
        let secs = start.elapsed().as_secs_f64();
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        let min = returns.iter().copied().fold(f64::INFINITY, f64::min);
        println!(
            "{:<16} {:>12.2} {:>12.2} {:>14.0}",
            task.name(),
            mean,
            min,
            steps as f64 / secs
        );
    }
    Ok(())
}
