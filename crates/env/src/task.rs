//! The task interface and the registry of tasks by name (dm_control's `control.Task` and `suite.load`).
use crate::error::EnvError;
use crate::physics::Physics;
use crate::tasks::{cheetah::Cheetah, humanoid::Humanoid, walker::Walker};
use bsp_core::rng::RandomState;
use mujoco_rs::prelude::MjModel;
use std::fmt;
use std::str::FromStr;

/// The most values [`Task::reward_inputs`] writes for any body.
pub const MAX_REWARD_INPUTS: usize = 5;

/// A robot body: one MuJoCo model shared by all of its tasks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Body {
    Walker,
    Humanoid,
    Cheetah,
}

impl Body {
    pub const ALL: [Body; 3] = [Body::Walker, Body::Humanoid, Body::Cheetah];

    /// The bodies' names, comma-separated (for error messages).
    pub fn names() -> String {
        Body::ALL.map(|b| b.name()).join(", ")
    }

    pub fn name(self) -> &'static str {
        match self {
            Body::Walker => "walker",
            Body::Humanoid => "humanoid",
            Body::Cheetah => "cheetah",
        }
    }

    /// The model file, relative to the model directory (dm_control's `suite/` layout).
    pub fn xml(self) -> &'static str {
        match self {
            Body::Walker => "suite/walker.xml",
            Body::Humanoid => "suite/humanoid.xml",
            Body::Cheetah => "suite/cheetah.xml",
        }
    }

    /// The tasks of this body, in registry order.
    pub fn tasks(self) -> &'static [TaskId] {
        match self {
            Body::Walker => &[TaskId::WalkerStand, TaskId::WalkerWalk, TaskId::WalkerRun],
            Body::Humanoid => &[
                TaskId::HumanoidStand,
                TaskId::HumanoidWalk,
                TaskId::HumanoidRun,
            ],
            Body::Cheetah => &[TaskId::CheetahRun],
        }
    }

    /// Named parts of the observation, in dm_control's order, with their sizes.
    pub fn obs_parts(self) -> &'static [(&'static str, usize)] {
        match self {
            Body::Walker => Walker::OBS_PARTS,
            Body::Humanoid => Humanoid::OBS_PARTS,
            Body::Cheetah => Cheetah::OBS_PARTS,
        }
    }

    /// Values of the body's flat observation (the sum of [`Body::obs_parts`]).
    pub fn obs_dim(self) -> usize {
        self.obs_parts().iter().map(|p| p.1).sum()
    }

    /// Actuators (action values) of the body's model.
    pub fn act_dim(self) -> usize {
        match self {
            Body::Walker => 6,
            Body::Humanoid => 21,
            Body::Cheetah => 6,
        }
    }

    /// Values of [`Task::reward_inputs`] per control step.
    pub fn reward_inputs(self) -> usize {
        match self {
            Body::Walker => Walker::REWARD_INPUTS,
            Body::Humanoid => Humanoid::REWARD_INPUTS,
            Body::Cheetah => Cheetah::REWARD_INPUTS,
        }
    }

    /// Physics steps per control step: dm_control's control timestep (0.025 s for walker and humanoid; the
    /// cheetah's environment sets none, so one physics step of 0.01 s) over the model's timestep.
    pub fn n_sub_steps(self) -> usize {
        match self {
            Body::Walker => 10,
            Body::Humanoid => 5,
            Body::Cheetah => 1,
        }
    }
}

impl fmt::Display for Body {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Body {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        Body::ALL
            .into_iter()
            .find(|b| b.name() == s)
            .ok_or_else(|| EnvError::UnknownBody {
                name: s.to_string(),
                known: Body::names(),
            })
    }
}

/// The seven tasks, registered by their names `walker-stand` ... `humanoid-run`, `cheetah-run`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TaskId {
    WalkerStand,
    WalkerWalk,
    WalkerRun,
    HumanoidStand,
    HumanoidWalk,
    HumanoidRun,
    CheetahRun,
}

impl TaskId {
    pub const ALL: [TaskId; 7] = [
        TaskId::WalkerStand,
        TaskId::WalkerWalk,
        TaskId::WalkerRun,
        TaskId::HumanoidStand,
        TaskId::HumanoidWalk,
        TaskId::HumanoidRun,
        TaskId::CheetahRun,
    ];

    pub fn name(self) -> &'static str {
        match self {
            TaskId::WalkerStand => "walker-stand",
            TaskId::WalkerWalk => "walker-walk",
            TaskId::WalkerRun => "walker-run",
            TaskId::HumanoidStand => "humanoid-stand",
            TaskId::HumanoidWalk => "humanoid-walk",
            TaskId::HumanoidRun => "humanoid-run",
            TaskId::CheetahRun => "cheetah-run",
        }
    }

    pub fn body(self) -> Body {
        match self {
            TaskId::WalkerStand | TaskId::WalkerWalk | TaskId::WalkerRun => Body::Walker,
            TaskId::HumanoidStand | TaskId::HumanoidWalk | TaskId::HumanoidRun => Body::Humanoid,
            TaskId::CheetahRun => Body::Cheetah,
        }
    }

    /// dm_control's task name within the domain (`stand`, `walk`, `run`).
    pub fn dm_task(self) -> &'static str {
        self.name()
            .split_once('-')
            .map(|(_, t)| t)
            .unwrap_or_default()
    }

    /// Target horizontal speed in m/s (0 for stand), the `move_speed` of dm_control's task constructors.
    pub fn move_speed(self) -> f64 {
        match self {
            TaskId::WalkerStand | TaskId::HumanoidStand => 0.0,
            TaskId::WalkerWalk | TaskId::HumanoidWalk => 1.0,
            TaskId::WalkerRun => 8.0,
            TaskId::HumanoidRun | TaskId::CheetahRun => 10.0,
        }
    }

    /// This task's reward of the state whose [`Task::reward_inputs`] (of any task of the body) are `inputs`: what
    /// the environment returns for the step that reached that state, to the bit. With action repeat, `inputs`
    /// holds one block per repeated control step and the rewards are summed in order, as the wrapper sums them.
    pub fn reward_of(self, inputs: &[f64]) -> f64 {
        let k = self.body().reward_inputs();
        assert!(
            !inputs.is_empty() && inputs.len() % k == 0,
            "{}: {} reward inputs, not a multiple of the body's {k}",
            self.name(),
            inputs.len()
        );
        let one = |x: &[f64]| match self.body() {
            Body::Walker => Walker::reward_of(self, x),
            Body::Humanoid => Humanoid::reward_of(self, x),
            Body::Cheetah => Cheetah::reward_of(self, x),
        };
        let mut blocks = inputs.chunks_exact(k);
        let first = one(blocks.next().expect("at least one block"));
        blocks.fold(first, |r, x| r + one(x))
    }

    /// Builds the task's reward and observation code against a loaded model of its body.
    pub fn build(self, model: &MjModel) -> Result<Box<dyn Task>, EnvError> {
        Ok(match self.body() {
            Body::Walker => Box::new(Walker::new(self, model)?),
            Body::Humanoid => Box::new(Humanoid::new(self, model)?),
            Body::Cheetah => Box::new(Cheetah::new(self, model)?),
        })
    }
}

impl fmt::Display for TaskId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TaskId {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        TaskId::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| EnvError::UnknownTask {
                name: s.to_string(),
                known: TaskId::ALL.map(|t| t.name()).join(", "),
            })
    }
}

/// What a task decides in dm_control's control loop (`rl/control.py`'s `Task`).
///
/// The environment calls, per episode, `initialize_episode` once, then per control step sets the controls,
/// advances the physics and reads `reward`, `observation` and `terminated` of the new state.
pub trait Task: Send {
    fn id(&self) -> TaskId;

    /// Randomises the initial state from `random` (dm_control's `initialize_episode`). The physics has just been
    /// reset; the environment runs `mj_forward` afterwards.
    fn initialize_episode(
        &mut self,
        physics: &mut Physics,
        random: &mut RandomState,
    ) -> Result<(), EnvError>;

    /// Writes the flattened observation, parts in `Body::obs_parts` order, into `out` (its length is the obs size).
    fn observation(&self, physics: &Physics, out: &mut [f64]);

    /// Writes into `out` (length [`Body::reward_inputs`]) the few quantities of the current state (and current
    /// controls) that the rewards of every task of the body read, some of which the observation lacks (walker's
    /// centre-of-mass velocity): with them [`TaskId::reward_of`] gives any task's reward without the physics, which
    /// is how stage 1's reward-free data are relabelled for a task.
    fn reward_inputs(&self, physics: &Physics, out: &mut [f64]);

    /// The task reward of the current state (and current controls).
    fn reward(&self, physics: &Physics) -> f64 {
        let mut x = [0.0; MAX_REWARD_INPUTS];
        let x = &mut x[..self.id().body().reward_inputs()];
        self.reward_inputs(physics, x);
        self.id().reward_of(x)
    }

    /// Whether the episode ends here for a reason other than the time limit (never, for the suite's tasks).
    fn terminated(&self, physics: &Physics) -> bool;
}
