//! bsp's environment layer: the DeepMind Control Suite walker, humanoid and cheetah tasks on the MuJoCo C library,
//! step-for-step identical to dm_control 1.0.50, with the wrappers the method uses (spec 4.1, 4.3) and a vector
//! environment. Knows nothing of networks or agents.
pub mod control;
pub mod error;
pub mod physics;
pub mod pool;
pub mod rewards;
pub mod task;
pub mod tasks;
pub mod trace;
pub mod vector;
pub mod wrappers;

pub use control::{
    ControlEnv, EndReason, Env, EnvSnapshot, EnvSpec, Info, Reset, TIME_LIMIT_STEPS, Transition,
};
pub use error::EnvError;
/// The MuJoCo model type, re-exported so callers that share models need not depend on mujoco-rs.
pub use mujoco_rs::prelude::MjModel;
pub use physics::{Physics, load_model, model_dir};
pub use task::{Body, MAX_REWARD_INPUTS, Suite, Task, TaskId, preset_name};
pub use vector::{VecEnv, VecStep};
