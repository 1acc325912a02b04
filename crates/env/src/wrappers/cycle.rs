//! Task cycling for one body (spec, Implementation): every episode runs a task of the body drawn uniformly.
use crate::control::{ControlEnv, Env, EnvSnapshot, EnvSpec, Reset, Transition};
use crate::error::EnvError;
use crate::task::TaskId;
use bsp_core::rng::{RandomState, derive_seed};

/// Draws the task of each episode from its own stream, seeded from the environment's seed, so the physics stream
/// (and with it dm_control parity of the initial states for a given task) is untouched.
pub struct TaskCycling {
    env: ControlEnv,
    tasks: Vec<TaskId>,
    random: RandomState,
}

impl TaskCycling {
    pub fn new(mut env: ControlEnv, tasks: &[TaskId], seed: u32) -> Result<Self, EnvError> {
        if tasks.is_empty() {
            return Err(EnvError::Config(
                "task cycling needs at least one task".into(),
            ));
        }
        for &t in tasks {
            // Checks the body; the env's task is reset on the first episode anyway.
            env.set_task(t)?;
        }
        Ok(Self {
            env,
            tasks: tasks.to_vec(),
            random: Self::stream(seed),
        })
    }

    fn stream(seed: u32) -> RandomState {
        RandomState::new(derive_seed(seed as u64, "task-cycle", 0))
    }

    pub fn tasks(&self) -> &[TaskId] {
        &self.tasks
    }
}

impl Env for TaskCycling {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }

    fn reset(&mut self, seed: Option<u32>) -> Result<Reset, EnvError> {
        if let Some(s) = seed {
            self.random = Self::stream(s);
        }
        let task = self.tasks[self.random.below(self.tasks.len())];
        self.env.set_task(task)?;
        self.env.reset(seed)
    }

    fn step(&mut self, action: &[f64]) -> Result<Transition, EnvError> {
        self.env.step(action)
    }

    fn snapshot(&self) -> Result<EnvSnapshot, EnvError> {
        Ok(EnvSnapshot {
            cycle: Some(self.random.clone()),
            ..self.env.snapshot()?
        })
    }

    fn restore(&mut self, s: &EnvSnapshot) -> Result<(), EnvError> {
        let cycle = s.cycle.clone().ok_or_else(|| {
            EnvError::Config(
                "the checkpointed environment did not cycle tasks, this one does".into(),
            )
        })?;
        self.env.restore(&EnvSnapshot {
            cycle: None,
            ..s.clone()
        })?;
        self.random = cycle;
        Ok(())
    }
}
