//! The generic control environment (dm_control's `rl/control.py` `Environment`): a physics, a task, the task's
//! random stream and a time limit, behind the [`Env`] trait that the wrappers and the vector environment share.
use crate::error::EnvError;
use crate::physics::{Physics, load_model, model_dir};
use crate::task::{Body, Task, TaskId};
use bsp_core::rng::RandomState;
use mujoco_rs::prelude::MjModel;
use std::sync::Arc;

/// dm_control's suite time limit (25 s) in control steps of 0.025 s.
pub const TIME_LIMIT_STEPS: usize = 1000;

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// The task said so (`terminated`; agents do not bootstrap).
    Terminated,
    /// The time limit (`truncated`; agents bootstrap from the final observation).
    TimeLimit,
    /// Dead-end truncation (spec 4.3): no observation change and no reward for K steps (`truncated`).
    DeadEnd,
}

/// What comes with every observation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Info {
    /// The task of the current episode (changes per episode under task cycling).
    pub task: TaskId,
    /// `Some` on the last step of an episode.
    pub end: Option<EndReason>,
}

#[derive(Clone, Debug)]
pub struct Reset {
    pub obs: Vec<f64>,
    pub info: Info,
}

#[derive(Clone, Debug)]
pub struct Transition {
    pub obs: Vec<f64>,
    pub reward: f64,
    /// The state's [`crate::Task::reward_inputs`] (`reward` is [`TaskId::reward_of`] of them; with action repeat
    /// one block per repeated step).
    pub reward_inputs: Vec<f64>,
    /// The episode ended in a terminal state.
    pub terminated: bool,
    /// The episode was cut short (time limit or dead end); the state itself is not terminal.
    pub truncated: bool,
    pub info: Info,
}

impl Transition {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// What an environment takes and gives.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvSpec {
    pub body: Body,
    /// Named observation parts in order, with their sizes; the flat observation concatenates them.
    pub obs_parts: Vec<(&'static str, usize)>,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Per-actuator control range (`action_spec` bounds); actions outside it are clamped by MuJoCo.
    pub action_low: Vec<f64>,
    pub action_high: Vec<f64>,
    /// Seconds of simulated time per `step` call.
    pub control_timestep: f64,
    /// `step` calls per episode before the time limit truncates it.
    pub time_limit: usize,
}

impl EnvSpec {
    /// Splits a flat observation into its named parts.
    pub fn split_obs<'a>(&self, obs: &'a [f64]) -> Vec<(&'static str, &'a [f64])> {
        let mut at = 0;
        self.obs_parts
            .iter()
            .map(|&(name, n)| {
                let part = &obs[at..at + n];
                at += n;
                (name, part)
            })
            .collect()
    }
}

/// An environment's whole state between two steps, to checkpoint a run mid-episode: MuJoCo's integration state
/// (`mj_getState(mjSTATE_INTEGRATION)`: time, qpos, qvel, act, warm start, controls and applied forces), the random
/// streams, the step counter and each wrapper's own counters. Restoring it into an environment of the same
/// configuration and stepping gives the same bits as the original would have.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSnapshot {
    pub task: String,
    pub physics: Vec<f64>,
    pub random: RandomState,
    pub step_count: usize,
    pub needs_reset: bool,
    /// The task-cycling stream ([`crate::wrappers::TaskCycling`]).
    #[serde(default)]
    pub cycle: Option<RandomState>,
    /// The dead-end counters ([`crate::wrappers::DeadEndTruncation`]): last norm, run length, run reward, ended.
    #[serde(default)]
    pub dead_end: Option<(f64, usize, f64, bool)>,
}

/// An environment: the narrow interface every wrapper and agent sees.
pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;
    /// Starts an episode. `Some(seed)` reseeds the environment's random stream first (the first episode after
    /// `reset(Some(s))` equals dm_control's `suite.load(..., task_kwargs={"random": s}).reset()`); `None`
    /// continues the stream, as dm_control's later episodes do.
    fn reset(&mut self, seed: Option<u32>) -> Result<Reset, EnvError>;
    /// Applies `action` (length `act_dim`) for one step.
    fn step(&mut self, action: &[f64]) -> Result<Transition, EnvError>;
    /// The whole state, for a checkpoint (see [`EnvSnapshot`]); environments that cannot say refuse.
    fn snapshot(&self) -> Result<EnvSnapshot, EnvError> {
        Err(EnvError::Config(
            "this environment cannot be checkpointed (no snapshot)".into(),
        ))
    }
    /// Puts back a state [`Env::snapshot`] took from an environment of the same configuration.
    fn restore(&mut self, _snapshot: &EnvSnapshot) -> Result<(), EnvError> {
        Err(EnvError::Config(
            "this environment cannot be restored from a checkpoint".into(),
        ))
    }
}

impl<E: Env + ?Sized> Env for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }
    fn reset(&mut self, seed: Option<u32>) -> Result<Reset, EnvError> {
        (**self).reset(seed)
    }
    fn step(&mut self, action: &[f64]) -> Result<Transition, EnvError> {
        (**self).step(action)
    }
    fn snapshot(&self) -> Result<EnvSnapshot, EnvError> {
        (**self).snapshot()
    }
    fn restore(&mut self, snapshot: &EnvSnapshot) -> Result<(), EnvError> {
        (**self).restore(snapshot)
    }
}

/// One task of the suite on MuJoCo, stepped exactly as dm_control steps it.
pub struct ControlEnv {
    physics: Physics,
    task: Box<dyn Task>,
    random: RandomState,
    spec: EnvSpec,
    step_count: usize,
    needs_reset: bool,
}

impl ControlEnv {
    /// Loads the task's model from [`model_dir`] and makes an environment whose stream is `RandomState(seed)`.
    pub fn new(task: TaskId, seed: u32) -> Result<Self, EnvError> {
        Self::with_model(load_model(task.body(), &model_dir())?, task, seed)
    }

    /// An environment on an already loaded (shared) model of the task's body.
    pub fn with_model(model: Arc<MjModel>, task: TaskId, seed: u32) -> Result<Self, EnvError> {
        let body = task.body();
        let m = model.ffi();
        let (nu, nbody, nq, nv) = (
            m.nu as usize,
            m.nbody as usize,
            m.nq as usize,
            m.nv as usize,
        );
        let obs_dim = body.obs_dim();
        let expected_obs = match body.robot() {
            Body::Walker => 2 * (nbody - 1) + 1 + nv,
            Body::Humanoid => (nq - 7) + 1 + 12 + 3 + 3 + nv,
            _ => (nq - 1) + nv,
        };
        if obs_dim != expected_obs || nu != body.act_dim() {
            return Err(EnvError::ModelMismatch {
                path: body.xml().into(),
                kind: "layout",
                name: format!("nq {nq}, nv {nv}, nu {nu}, nbody {nbody}"),
                task: task.name().into(),
            });
        }
        let ranges = model.actuator_ctrlrange();
        let limited = model.actuator_ctrllimited();
        let (action_low, action_high) = (0..nu)
            .map(|i| {
                if limited[i] {
                    (ranges[i][0], ranges[i][1])
                } else {
                    (f64::NEG_INFINITY, f64::INFINITY)
                }
            })
            .unzip();
        let spec = EnvSpec {
            body,
            obs_parts: body.obs_parts().to_vec(),
            obs_dim,
            act_dim: nu,
            action_low,
            action_high,
            control_timestep: m.opt.timestep * body.n_sub_steps() as f64,
            time_limit: TIME_LIMIT_STEPS,
        };
        Ok(Self {
            task: task.build(&model)?,
            physics: Physics::new(model, body.n_sub_steps(), body.suite()),
            random: RandomState::new(seed),
            spec,
            step_count: 0,
            needs_reset: true,
        })
    }

    pub fn task(&self) -> TaskId {
        self.task.id()
    }

    /// Switches to another task of the same body; takes effect from the next `reset`.
    pub fn set_task(&mut self, task: TaskId) -> Result<(), EnvError> {
        if task.body() != self.spec.body {
            return Err(EnvError::WrongBody {
                task: task.name().into(),
                task_body: task.body().name().into(),
                body: self.spec.body.name().into(),
            });
        }
        if task != self.task.id() {
            self.task = task.build(self.physics.model())?;
        }
        self.needs_reset = true;
        Ok(())
    }

    pub fn physics(&self) -> &Physics {
        &self.physics
    }

    /// Direct access to the simulation, for benchmarks and diagnostics; stepping it bypasses the task.
    pub fn physics_mut(&mut self) -> &mut Physics {
        &mut self.physics
    }

    /// Starts an episode from a given state (e.g. one recorded from dm_control) instead of a random one:
    /// `mj_resetData`, then qpos/qvel, then `mj_forward`, as after dm_control's reset.
    pub fn reset_to_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Reset, EnvError> {
        self.physics.reset();
        self.physics.set_state(qpos, qvel)?;
        self.physics.forward()?;
        Ok(self.begin_episode())
    }

    fn begin_episode(&mut self) -> Reset {
        self.step_count = 0;
        self.needs_reset = false;
        Reset {
            obs: self.observation(),
            info: Info {
                task: self.task.id(),
                end: None,
            },
        }
    }

    fn observation(&self) -> Vec<f64> {
        let mut obs = vec![0.0; self.spec.obs_dim];
        self.task.observation(&self.physics, &mut obs);
        obs
    }
}

impl Env for ControlEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u32>) -> Result<Reset, EnvError> {
        if let Some(seed) = seed {
            self.random = RandomState::new(seed);
        }
        self.needs_reset = true;
        // dm_control: `with physics.reset_context(): task.initialize_episode(physics)`.
        self.physics.reset();
        self.task
            .initialize_episode(&mut self.physics, &mut self.random)?;
        self.physics.forward()?;
        Ok(self.begin_episode())
    }

    fn step(&mut self, action: &[f64]) -> Result<Transition, EnvError> {
        if self.needs_reset {
            return Err(EnvError::NeedsReset);
        }
        if action.len() != self.spec.act_dim {
            return Err(EnvError::ActionLength {
                task: self.task.id().name().into(),
                expected: self.spec.act_dim,
                got: action.len(),
            });
        }
        if let Err(e) = self.physics.step(action) {
            self.needs_reset = true;
            return Err(e);
        }
        let mut reward_inputs = vec![0.0; self.spec.body.reward_inputs()];
        self.task.reward_inputs(&self.physics, &mut reward_inputs);
        let reward = self.task.id().reward_of(&reward_inputs);
        let obs = self.observation();
        self.step_count += 1;
        let terminated = self.task.terminated(&self.physics);
        let truncated = !terminated && self.step_count >= self.spec.time_limit;
        let end = if terminated {
            Some(EndReason::Terminated)
        } else if truncated {
            Some(EndReason::TimeLimit)
        } else {
            None
        };
        self.needs_reset = end.is_some();
        Ok(Transition {
            obs,
            reward,
            reward_inputs,
            terminated,
            truncated,
            info: Info {
                task: self.task.id(),
                end,
            },
        })
    }

    fn snapshot(&self) -> Result<EnvSnapshot, EnvError> {
        Ok(EnvSnapshot {
            task: self.task.id().name().into(),
            physics: self.physics.state(),
            random: self.random.clone(),
            step_count: self.step_count,
            needs_reset: self.needs_reset,
            cycle: None,
            dead_end: None,
        })
    }

    fn restore(&mut self, s: &EnvSnapshot) -> Result<(), EnvError> {
        // Each wrapper takes its own part off on the way down; what is left belongs to a wrapper this stack lacks.
        if s.cycle.is_some() || s.dead_end.is_some() {
            return Err(EnvError::Config(format!(
                "the checkpointed environment had {}, this one does not: restore into the run's own [env] \
                 configuration",
                if s.cycle.is_some() {
                    "task cycling"
                } else {
                    "dead-end truncation"
                }
            )));
        }
        let task: TaskId = s.task.parse()?;
        if task.body() != self.spec.body {
            return Err(EnvError::Config(format!(
                "the checkpointed environment runs {}, a task of another body than {}",
                s.task, self.spec.body
            )));
        }
        if task != self.task.id() {
            self.task = task.build(self.physics.model())?;
        }
        self.physics.restore(&s.physics)?;
        self.random = s.random.clone();
        self.step_count = s.step_count;
        self.needs_reset = s.needs_reset;
        Ok(())
    }
}
