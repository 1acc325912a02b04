//! Evaluation episodes shared by the agents (PPO's, SAC's and TD-MPC2's `evaluate`): one deterministic episode per
//! evaluation env, and the DPT actor's history kept while they run.
use crate::error::AgentError;
use crate::history::History;
use bsp_core::derive_seed;
use bsp_env::VecEnv;
use bsp_env::wrappers::EnvConfig;

/// A run's training envs: `n` of `env` from the stream `("train-envs", 0)` of `seed`.
pub(crate) fn train_envs(
    env: &EnvConfig,
    n: usize,
    seed: u64,
    threads: usize,
) -> Result<VecEnv, AgentError> {
    Ok(VecEnv::from_config(
        env,
        n,
        derive_seed(seed, "train-envs", 0) as u64,
        threads,
    )?)
}

/// A run's evaluation envs: one per episode from the stream `("eval-envs", 0)` of `seed`; with `no_dead_end` the
/// dead-end truncation off (PPO's and SAC's evaluations; TD-MPC2 evaluates on the training envs' settings).
pub(crate) fn eval_envs(
    env: &EnvConfig,
    episodes: usize,
    seed: u64,
    threads: usize,
    no_dead_end: bool,
) -> Result<VecEnv, AgentError> {
    let mut cfg = env.clone();
    if no_dead_end {
        cfg.dead_end.enabled = false;
    }
    Ok(VecEnv::from_config(
        &cfg,
        episodes,
        derive_seed(seed, "eval-envs", 0) as u64,
        threads,
    )?)
}

/// One evaluation: deterministic policy, one episode per eval env.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct EvalResult {
    pub step: usize,
    pub returns: Vec<f64>,
    pub mean: f64,
}

/// One episode in each of a vector of evaluation envs, stepped by the caller (PPO's, SAC's and TD-MPC2's
/// `evaluate`): `start` resets the envs, `step` applies the actions of every env (a finished env's are stepped but
/// not counted) and `finish` gives the mean over the envs. The envs are passed to each call, not held, so that the
/// caller's policy can borrow the rest of the agent between steps.
pub(crate) struct EvalEpisodes {
    obs: Vec<f64>,
    returns: Vec<f64>,
    open: Vec<bool>,
}

impl EvalEpisodes {
    pub(crate) fn start(envs: &mut VecEnv) -> Result<Self, AgentError> {
        let k = envs.len();
        let (obs, _) = envs.reset()?;
        Ok(Self {
            obs,
            returns: vec![0.0; k],
            open: vec![true; k],
        })
    }

    /// Whether an episode is still running.
    pub(crate) fn running(&self) -> bool {
        self.open.iter().any(|&o| o)
    }

    /// Every env's current observation (`[k, obs_dim]`).
    pub(crate) fn obs(&self) -> &[f64] {
        &self.obs
    }

    /// Whether env `e`'s episode is still running.
    pub(crate) fn open(&self, e: usize) -> bool {
        self.open[e]
    }

    /// Steps every env with `actions` (`[k, act_dim]`, environment units).
    pub(crate) fn step(&mut self, envs: &mut VecEnv, actions: &[f64]) -> Result<(), AgentError> {
        let step = envs.step(actions)?;
        for e in 0..self.open.len() {
            if self.open[e] {
                self.returns[e] += step.reward[e];
                if step.terminated[e] || step.truncated[e] {
                    self.open[e] = false;
                }
            }
        }
        self.obs = step.obs;
        Ok(())
    }

    /// The evaluation at training step `step`.
    pub(crate) fn finish(self, step: usize) -> EvalResult {
        let k = self.returns.len();
        EvalResult {
            step,
            mean: self.returns.iter().sum::<f64>() / k as f64,
            returns: self.returns,
        }
    }
}

/// Pushes each running episode's normalised state and applied action (`[k, obs_dim]`, `[k, act_dim]`) onto the
/// actor's history windows during an evaluation.
pub(crate) fn push_running(
    history: &mut History,
    ev: &EvalEpisodes,
    norm: &[f32],
    actions: &[f64],
    ds: usize,
    da: usize,
) {
    for e in 0..norm.len() / ds {
        if ev.open(e) {
            let a: Vec<f32> = actions[e * da..(e + 1) * da]
                .iter()
                .map(|&v| v as f32)
                .collect();
            history.push(e, &norm[e * ds..(e + 1) * ds], &a);
        }
    }
}
