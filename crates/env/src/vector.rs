//! N environments stepped in parallel on worker threads, auto-resetting, sharing one `MjModel`.
//!
//! Every environment owns its random stream, so what each one does depends only on its seed and its actions:
//! results are identical whatever the number of threads.
use crate::control::{Env, EnvSnapshot, EnvSpec, Info};
use crate::error::EnvError;
use crate::physics::{load_model, model_dir};
use crate::pool::Pool;
use crate::task::TaskId;
use crate::wrappers::EnvConfig;
use bsp_core::rng::derive_seed;

/// The result of one step of every environment. Arrays are env-major: `obs[i * obs_dim..(i + 1) * obs_dim]`.
#[derive(Clone, Debug)]
pub struct VecStep {
    /// The observation to act on next: the first of a new episode where one ended.
    pub obs: Vec<f64>,
    pub reward: Vec<f64>,
    /// Each env's [`crate::Transition::reward_inputs`] of this step.
    pub reward_inputs: Vec<Vec<f64>>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// The last observation of an episode that ended at this step (to bootstrap truncations from).
    pub final_obs: Vec<Option<Vec<f64>>>,
    /// The info of this step (its task and, at an episode's end, why it ended).
    pub info: Vec<Info>,
    /// The task of each environment's current episode (the new one after an auto-reset).
    pub task: Vec<TaskId>,
}

pub struct VecEnv<E: Env = Box<dyn Env>> {
    envs: Vec<E>,
    pool: Pool,
    spec: EnvSpec,
    started: bool,
}

struct OneStep {
    reward: f64,
    reward_inputs: Vec<f64>,
    terminated: bool,
    truncated: bool,
    final_obs: Option<Vec<f64>>,
    info: Info,
    task: TaskId,
}

impl VecEnv<Box<dyn Env>> {
    /// `n` environments of `cfg` on one shared model; environment i has seed `derive_seed(root_seed, "env", i)`.
    pub fn from_config(
        cfg: &EnvConfig,
        n: usize,
        root_seed: u64,
        threads: usize,
    ) -> Result<Self, EnvError> {
        let (body, _) = cfg.tasks()?;
        let model = load_model(body, &model_dir())?;
        let envs = (0..n)
            .map(|i| cfg.build(model.clone(), derive_seed(root_seed, "env", i as u64)))
            .collect::<Result<Vec<_>, _>>()?;
        Self::new(envs, threads)
    }
}

impl<E: Env> VecEnv<E> {
    /// Steps `envs` on `threads` worker threads (1: on the calling thread).
    pub fn new(envs: Vec<E>, threads: usize) -> Result<Self, EnvError> {
        let spec = envs
            .first()
            .ok_or_else(|| EnvError::Config("a vector env needs at least one env".into()))?
            .spec()
            .clone();
        if envs
            .iter()
            .any(|e| e.spec().obs_dim != spec.obs_dim || e.spec().act_dim != spec.act_dim)
        {
            return Err(EnvError::Config(
                "all envs of a vector env must share observation and action sizes".into(),
            ));
        }
        if threads == 0 {
            return Err(EnvError::Config("threads must be at least 1".into()));
        }
        let pool = Pool::new(threads)
            .map_err(|e| EnvError::Config(format!("cannot start {threads} env threads: {e}")))?;
        Ok(Self {
            envs,
            pool,
            spec,
            started: false,
        })
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Resets every environment (continuing each one's stream) and returns the stacked first observations
    /// and each episode's task.
    pub fn reset(&mut self) -> Result<(Vec<f64>, Vec<TaskId>), EnvError> {
        let resets = self
            .pool
            .map_mut(&mut self.envs, |_, env| env.reset(None))
            .into_iter()
            .collect::<Result<Vec<_>, _>>()?;
        self.started = true;
        let tasks = resets.iter().map(|r| r.info.task).collect();
        Ok((resets.into_iter().flat_map(|r| r.obs).collect(), tasks))
    }

    /// Every environment's state and whether the vector has started ([`Env::snapshot`]).
    pub fn snapshot(&self) -> Result<(Vec<EnvSnapshot>, bool), EnvError> {
        let snaps = self
            .envs
            .iter()
            .map(|e| e.snapshot())
            .collect::<Result<_, _>>()?;
        Ok((snaps, self.started))
    }

    /// Puts back a [`VecEnv::snapshot`] of a vector env of the same configuration and size.
    pub fn restore(&mut self, snaps: &[EnvSnapshot], started: bool) -> Result<(), EnvError> {
        if snaps.len() != self.envs.len() {
            return Err(EnvError::Config(format!(
                "the checkpoint holds {} environments, this run has {}",
                snaps.len(),
                self.envs.len()
            )));
        }
        for (e, s) in self.envs.iter_mut().zip(snaps) {
            e.restore(s)?;
        }
        self.started = started;
        Ok(())
    }

    /// Steps every environment with its slice of `actions` (`len() * act_dim` values), resetting those whose
    /// episode ended.
    pub fn step(&mut self, actions: &[f64]) -> Result<VecStep, EnvError> {
        if !self.started {
            return Err(EnvError::NeedsReset);
        }
        let expected = self.envs.len() * self.spec.act_dim;
        if actions.len() != expected {
            return Err(EnvError::Config(format!(
                "vector env step takes {} envs x {} actions = {expected} values, got {}",
                self.envs.len(),
                self.spec.act_dim,
                actions.len()
            )));
        }
        let (n, obs_dim, act) = (self.envs.len(), self.spec.obs_dim, self.spec.act_dim);
        // Each env writes its observation straight into its slice of the output, on the thread that stepped it.
        let mut obs = vec![0.0; n * obs_dim];
        let mut items: Vec<(&mut E, &mut [f64])> =
            self.envs.iter_mut().zip(obs.chunks_mut(obs_dim)).collect();
        let steps = self.pool.map_mut(
            &mut items,
            |i, (env, obs_out)| -> Result<OneStep, EnvError> {
                let t = env.step(&actions[i * act..(i + 1) * act])?;
                let (final_obs, task) = if t.done() {
                    let r = env.reset(None)?;
                    obs_out.copy_from_slice(&r.obs);
                    (Some(t.obs), r.info.task)
                } else {
                    obs_out.copy_from_slice(&t.obs);
                    (None, t.info.task)
                };
                Ok(OneStep {
                    reward: t.reward,
                    reward_inputs: t.reward_inputs,
                    terminated: t.terminated,
                    truncated: t.truncated,
                    final_obs,
                    info: t.info,
                    task,
                })
            },
        );
        drop(items);
        let steps = steps
            .into_iter()
            .collect::<Result<Vec<_>, _>>()
            .inspect_err(|_| self.started = false)?;
        let reward = steps.iter().map(|s| s.reward).collect();
        let terminated = steps.iter().map(|s| s.terminated).collect();
        let truncated = steps.iter().map(|s| s.truncated).collect();
        let info = steps.iter().map(|s| s.info).collect();
        let task = steps.iter().map(|s| s.task).collect();
        let (final_obs, reward_inputs) = steps
            .into_iter()
            .map(|s| (s.final_obs, s.reward_inputs))
            .unzip();
        Ok(VecStep {
            obs,
            reward,
            reward_inputs,
            terminated,
            truncated,
            final_obs,
            info,
            task,
        })
    }
}
