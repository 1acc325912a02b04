//! The wrappers the method uses (spec 4, 4.1, 4.3) and the environment section of a run's configuration.
pub mod action_repeat;
pub mod cycle;
pub mod dead_end;
pub mod normalize;
pub mod reward_obs;

pub use action_repeat::ActionRepeat;
pub use cycle::TaskCycling;
pub use dead_end::{DeadEndConfig, DeadEndTruncation};
pub use normalize::{NormalizeObservation, ObsNormalizer, Welford};
pub use reward_obs::RewardInObs;

use crate::control::{ControlEnv, Env};
use crate::error::EnvError;
use crate::task::{Body, TaskId};
use mujoco_rs::prelude::MjModel;
use std::sync::Arc;

/// The `[env]` section of a run's configuration.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// A task (`walker-stand`), or a body (`walker`) to cycle its tasks uniformly, one per episode.
    pub task: String,
    /// Times each action is applied (1: none).
    pub action_repeat: usize,
    /// Dead-end truncation (spec 4.3).
    pub dead_end: DeadEndConfig,
    /// The reward of the step that led to each observation as one more observation component (0 at a reset): the
    /// full-observation ablation of spec 6.4a ([`RewardInObs`]). Off (and left out of a written configuration)
    /// by default.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub reward_in_obs: bool,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            task: "walker-stand".into(),
            action_repeat: 1,
            dead_end: DeadEndConfig {
                enabled: false,
                ..Default::default()
            },
            reward_in_obs: false,
        }
    }
}

impl EnvConfig {
    /// The body and the tasks this configuration runs (one task, or all of a body's when cycling).
    pub fn tasks(&self) -> Result<(Body, Vec<TaskId>), EnvError> {
        if let Ok(body) = self.task.parse::<Body>() {
            return Ok((body, body.tasks().to_vec()));
        }
        let task: TaskId = self.task.parse().map_err(|e| match e {
            EnvError::UnknownTask { name, known } => EnvError::UnknownTask {
                name,
                known: format!("{known} (or a body to cycle: {})", Body::names()),
            },
            other => other,
        })?;
        Ok((task.body(), vec![task]))
    }

    /// Observation components of this configuration's environment: the body's, plus one with `reward_in_obs`.
    pub fn obs_dim(&self) -> Result<usize, EnvError> {
        Ok(self.tasks()?.0.obs_dim() + self.reward_in_obs as usize)
    }

    pub fn validate(&self) -> Result<(), EnvError> {
        self.tasks()?;
        if self.action_repeat == 0 {
            return Err(EnvError::Config(
                "env.action_repeat must be at least 1".into(),
            ));
        }
        if self.dead_end.enabled {
            self.dead_end.validate()?;
        }
        Ok(())
    }

    /// Builds the environment on a loaded model of the body: control env, task cycling if a body was named,
    /// dead-end truncation if enabled, action repeat, then the reward as a state feature if asked (outermost, so
    /// that the dead-end rule reads the body's state alone and the feature is the repeated step's summed reward).
    pub fn build(&self, model: Arc<MjModel>, seed: u32) -> Result<Box<dyn Env>, EnvError> {
        self.validate()?;
        let (body, tasks) = self.tasks()?;
        let base = ControlEnv::with_model(model, tasks[0], seed)?;
        let env: Box<dyn Env> = if self.task == body.name() {
            Box::new(TaskCycling::new(base, &tasks, seed)?)
        } else {
            Box::new(base)
        };
        let env: Box<dyn Env> = if self.dead_end.enabled {
            Box::new(DeadEndTruncation::new(env, self.dead_end.clone())?)
        } else {
            env
        };
        let env: Box<dyn Env> = if self.action_repeat > 1 {
            Box::new(ActionRepeat::new(env, self.action_repeat)?)
        } else {
            env
        };
        Ok(if self.reward_in_obs {
            Box::new(RewardInObs::new(env))
        } else {
            env
        })
    }
}
