//! Uniform-random-policy episodes of a task, with their returns and the env's speed (`bsp rollout`).
use anyhow::Result;
use bsp_core::{RandomState, derive_seed};
use bsp_env::{ControlEnv, Env, TaskId};
use std::time::Instant;

/// One task's random-policy episodes.
pub struct Rollouts {
    pub task: TaskId,
    pub returns: Vec<f64>,
    /// Control steps per second over all of them.
    pub steps_per_second: f64,
}

/// `episodes` episodes of `task` with actions uniform in [-1, 1]; the env's stream is `("rollout-env", index)`
/// and the policy's `("rollout-policy", index)` of `seed`.
pub fn random_rollouts(task: TaskId, index: u64, episodes: usize, seed: u64) -> Result<Rollouts> {
    anyhow::ensure!(episodes >= 1, "--episodes must be at least 1");
    let mut env = ControlEnv::new(task, derive_seed(seed, "rollout-env", index))?;
    let mut policy = RandomState::new(derive_seed(seed, "rollout-policy", index));
    let mut action = vec![0.0; env.spec().act_dim];
    let mut returns = Vec::with_capacity(episodes);
    let (mut steps, start) = (0usize, Instant::now());
    for _ in 0..episodes {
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
    Ok(Rollouts {
        task,
        returns,
        steps_per_second: steps as f64 / start.elapsed().as_secs_f64(),
    })
}
