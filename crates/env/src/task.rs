//! The task interface and the registry of tasks by name (dm_control's `control.Task` and `suite.load`).
use crate::error::EnvError;
use crate::physics::Physics;
use crate::tasks::{cheetah::Cheetah, humanoid::Humanoid, walker::Walker};
use bsp_core::rng::RandomState;
use mujoco_rs::prelude::MjModel;
use std::fmt;
use std::str::FromStr;

/// The name whose presets a task or body takes: its dm_control twin's (`playground-walker-run` -> `walker-run`,
/// `playground-walker` -> `walker`): Playground's tasks are the same robots and goals on other physics settings.
pub fn preset_name(name: &str) -> &str {
    name.strip_prefix("playground-").unwrap_or(name)
}

/// The most values [`Task::reward_inputs`] writes for any body.
pub const MAX_REWARD_INPUTS: usize = 5;

/// Which port of the DeepMind Control Suite a body comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Suite {
    /// dm_control 1.0.50, step for step (its model files, stepping order, observations, resets).
    DmControl,
    /// MuJoCo Playground 0.2.0's re-port (`mujoco_playground/_src/dm_control_suite/`): its own model files
    /// (cheaper solver settings, Euler damping off, the humanoid's touch sensors removed), the simulation timestep its
    /// config sets over the file's, plain `mj_step` x n per control step (MJX's order: the kinematics and sensors an
    /// observation reads are those of the last substep's start), its observations and its resets.
    Playground,
}

/// A robot body: one MuJoCo model shared by all of its tasks. Playground's walker, humanoid and cheetah are bodies
/// of their own (another model and other dynamics), with the same observation layout, actions and rewards as
/// dm_control's.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Body {
    Walker,
    Humanoid,
    Cheetah,
    PlaygroundWalker,
    PlaygroundHumanoid,
    PlaygroundCheetah,
}

impl Body {
    pub const ALL: [Body; 6] = [
        Body::Walker,
        Body::Humanoid,
        Body::Cheetah,
        Body::PlaygroundWalker,
        Body::PlaygroundHumanoid,
        Body::PlaygroundCheetah,
    ];

    /// dm_control's three.
    pub const DM_CONTROL: [Body; 3] = [Body::Walker, Body::Humanoid, Body::Cheetah];

    /// The bodies' names, comma-separated (for error messages).
    pub fn names() -> String {
        Body::ALL.map(|b| b.name()).join(", ")
    }

    pub fn name(self) -> &'static str {
        match self {
            Body::Walker => "walker",
            Body::Humanoid => "humanoid",
            Body::Cheetah => "cheetah",
            Body::PlaygroundWalker => "playground-walker",
            Body::PlaygroundHumanoid => "playground-humanoid",
            Body::PlaygroundCheetah => "playground-cheetah",
        }
    }

    pub fn suite(self) -> Suite {
        match self {
            Body::Walker | Body::Humanoid | Body::Cheetah => Suite::DmControl,
            _ => Suite::Playground,
        }
    }

    /// dm_control's body of the same robot: the one whose observation layout, actions and rewards this body shares.
    pub fn robot(self) -> Body {
        match self {
            Body::Walker | Body::PlaygroundWalker => Body::Walker,
            Body::Humanoid | Body::PlaygroundHumanoid => Body::Humanoid,
            Body::Cheetah | Body::PlaygroundCheetah => Body::Cheetah,
        }
    }

    /// The model file, relative to the model directory (dm_control's `suite/` layout; Playground's `xmls/` as
    /// `playground/`).
    pub fn xml(self) -> &'static str {
        match self {
            Body::Walker => "suite/walker.xml",
            Body::Humanoid => "suite/humanoid.xml",
            Body::Cheetah => "suite/cheetah.xml",
            Body::PlaygroundWalker => "playground/walker.xml",
            Body::PlaygroundHumanoid => "playground/humanoid.xml",
            Body::PlaygroundCheetah => "playground/cheetah.xml",
        }
    }

    /// The simulation timestep set over the model file's, as Playground's configs do (`sim_dt`: the walker's file
    /// says 0.005, its config 0.0025); dm_control keeps the file's.
    pub fn timestep(self) -> Option<f64> {
        match self {
            Body::PlaygroundWalker => Some(0.0025),
            Body::PlaygroundHumanoid => Some(0.005),
            Body::PlaygroundCheetah => Some(0.01),
            _ => None,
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
            Body::PlaygroundWalker => &[
                TaskId::PlaygroundWalkerStand,
                TaskId::PlaygroundWalkerWalk,
                TaskId::PlaygroundWalkerRun,
            ],
            Body::PlaygroundHumanoid => &[
                TaskId::PlaygroundHumanoidStand,
                TaskId::PlaygroundHumanoidWalk,
                TaskId::PlaygroundHumanoidRun,
            ],
            Body::PlaygroundCheetah => &[TaskId::PlaygroundCheetahRun],
        }
    }

    /// Named parts of the observation, in dm_control's order, with their sizes (Playground's are the same; its
    /// walker's `height` holds the torso's upright component instead of its height).
    pub fn obs_parts(self) -> &'static [(&'static str, usize)] {
        match self.robot() {
            Body::Walker => Walker::OBS_PARTS,
            Body::Humanoid => Humanoid::OBS_PARTS,
            _ => Cheetah::OBS_PARTS,
        }
    }

    /// Values of the body's flat observation (the sum of [`Body::obs_parts`]).
    pub fn obs_dim(self) -> usize {
        self.obs_parts().iter().map(|p| p.1).sum()
    }

    /// Actuators (action values) of the body's model.
    pub fn act_dim(self) -> usize {
        match self.robot() {
            Body::Walker => 6,
            Body::Humanoid => 21,
            _ => 6,
        }
    }

    /// Values of [`Task::reward_inputs`] per control step.
    pub fn reward_inputs(self) -> usize {
        match self.robot() {
            Body::Walker => Walker::REWARD_INPUTS,
            Body::Humanoid => Humanoid::REWARD_INPUTS,
            _ => Cheetah::REWARD_INPUTS,
        }
    }

    /// Physics steps per control step: dm_control's control timestep (0.025 s for walker and humanoid; the
    /// cheetah's environment sets none, so one physics step of 0.01 s) over the model's timestep. Playground's
    /// `ctrl_dt / sim_dt` are the same (0.025 / 0.0025, 0.025 / 0.005, 0.01 / 0.01).
    pub fn n_sub_steps(self) -> usize {
        match self.robot() {
            Body::Walker => 10,
            Body::Humanoid => 5,
            _ => 1,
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

/// The fourteen tasks, registered by their names: dm_control's `walker-stand` ... `humanoid-run`, `cheetah-run`,
/// and Playground's `playground-walker-stand` ... `playground-cheetah-run`.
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
    PlaygroundWalkerStand,
    PlaygroundWalkerWalk,
    PlaygroundWalkerRun,
    PlaygroundHumanoidStand,
    PlaygroundHumanoidWalk,
    PlaygroundHumanoidRun,
    PlaygroundCheetahRun,
}

impl TaskId {
    /// dm_control's seven tasks.
    pub const DM_CONTROL: [TaskId; 7] = [
        TaskId::WalkerStand,
        TaskId::WalkerWalk,
        TaskId::WalkerRun,
        TaskId::HumanoidStand,
        TaskId::HumanoidWalk,
        TaskId::HumanoidRun,
        TaskId::CheetahRun,
    ];

    /// Playground's seven, in the same order.
    pub const PLAYGROUND: [TaskId; 7] = [
        TaskId::PlaygroundWalkerStand,
        TaskId::PlaygroundWalkerWalk,
        TaskId::PlaygroundWalkerRun,
        TaskId::PlaygroundHumanoidStand,
        TaskId::PlaygroundHumanoidWalk,
        TaskId::PlaygroundHumanoidRun,
        TaskId::PlaygroundCheetahRun,
    ];

    /// dm_control's seven, then Playground's.
    pub const ALL: [TaskId; 14] = {
        let mut all = [TaskId::WalkerStand; 14];
        let mut i = 0;
        while i < 7 {
            all[i] = TaskId::DM_CONTROL[i];
            all[i + 7] = TaskId::PLAYGROUND[i];
            i += 1;
        }
        all
    };

    pub fn name(self) -> &'static str {
        match self {
            TaskId::WalkerStand => "walker-stand",
            TaskId::WalkerWalk => "walker-walk",
            TaskId::WalkerRun => "walker-run",
            TaskId::HumanoidStand => "humanoid-stand",
            TaskId::HumanoidWalk => "humanoid-walk",
            TaskId::HumanoidRun => "humanoid-run",
            TaskId::CheetahRun => "cheetah-run",
            TaskId::PlaygroundWalkerStand => "playground-walker-stand",
            TaskId::PlaygroundWalkerWalk => "playground-walker-walk",
            TaskId::PlaygroundWalkerRun => "playground-walker-run",
            TaskId::PlaygroundHumanoidStand => "playground-humanoid-stand",
            TaskId::PlaygroundHumanoidWalk => "playground-humanoid-walk",
            TaskId::PlaygroundHumanoidRun => "playground-humanoid-run",
            TaskId::PlaygroundCheetahRun => "playground-cheetah-run",
        }
    }

    pub fn body(self) -> Body {
        match self {
            TaskId::WalkerStand | TaskId::WalkerWalk | TaskId::WalkerRun => Body::Walker,
            TaskId::HumanoidStand | TaskId::HumanoidWalk | TaskId::HumanoidRun => Body::Humanoid,
            TaskId::CheetahRun => Body::Cheetah,
            TaskId::PlaygroundWalkerStand
            | TaskId::PlaygroundWalkerWalk
            | TaskId::PlaygroundWalkerRun => Body::PlaygroundWalker,
            TaskId::PlaygroundHumanoidStand
            | TaskId::PlaygroundHumanoidWalk
            | TaskId::PlaygroundHumanoidRun => Body::PlaygroundHumanoid,
            TaskId::PlaygroundCheetahRun => Body::PlaygroundCheetah,
        }
    }

    /// dm_control's task of the same robot and goal (itself for a dm_control task): the reward and the observation
    /// layout a Playground task shares with it.
    pub fn twin(self) -> TaskId {
        match TaskId::PLAYGROUND.iter().position(|&t| t == self) {
            Some(i) => TaskId::DM_CONTROL[i],
            None => self,
        }
    }

    /// dm_control's task name within the domain (`stand`, `walk`, `run`).
    pub fn dm_task(self) -> &'static str {
        self.twin()
            .name()
            .split_once('-')
            .map(|(_, t)| t)
            .unwrap_or_default()
    }

    /// Target horizontal speed in m/s (0 for stand), the `move_speed` of dm_control's task constructors.
    pub fn move_speed(self) -> f64 {
        match self.twin() {
            TaskId::WalkerStand | TaskId::HumanoidStand => 0.0,
            TaskId::WalkerWalk | TaskId::HumanoidWalk => 1.0,
            TaskId::WalkerRun => 8.0,
            TaskId::HumanoidRun | TaskId::CheetahRun => 10.0,
            _ => unreachable!("a twin is a dm_control task"),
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
        let one = |x: &[f64]| match self.body().robot() {
            Body::Walker => Walker::reward_of(self, x),
            Body::Humanoid => Humanoid::reward_of(self, x),
            _ => Cheetah::reward_of(self, x),
        };
        let mut blocks = inputs.chunks_exact(k);
        let first = one(blocks.next().expect("at least one block"));
        blocks.fold(first, |r, x| r + one(x))
    }

    /// Builds the task's reward and observation code against a loaded model of its body.
    pub fn build(self, model: &MjModel) -> Result<Box<dyn Task>, EnvError> {
        Ok(match self.body().robot() {
            Body::Walker => Box::new(Walker::new(self, model)?),
            Body::Humanoid => Box::new(Humanoid::new(self, model)?),
            _ => Box::new(Cheetah::new(self, model)?),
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
