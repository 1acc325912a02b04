//! The planar walker (`dm_control/suite/walker.py`): stand, walk (1 m/s) and run (8 m/s).
use super::randomize_limited_and_rotational_joints;
use crate::error::EnvError;
use crate::physics::{Physics, element_id};
use crate::rewards::{DEFAULT_VALUE_AT_MARGIN, Sigmoid, tolerance};
use crate::task::{Suite, Task, TaskId};
use bsp_core::rng::RandomState;
use mujoco_rs::prelude::{MjModel, MjtObjBase};

const STAND_HEIGHT: f64 = 1.2;

pub struct Walker {
    id: TaskId,
    torso: usize,
    subtreelinvel_adr: usize,
    /// Playground's walker observes the torso's upright component (`xmat[torso, 2, 2]`) as its `height`.
    upright_as_height: bool,
}

impl Walker {
    /// orientations: `xmat[1:, (xx, xz)]` of the 7 bodies; height: torso z (Playground: the torso's `xmat zz`);
    /// velocity: qvel.
    pub const OBS_PARTS: &'static [(&'static str, usize)] =
        &[("orientations", 14), ("height", 1), ("velocity", 9)];

    pub fn new(id: TaskId, model: &MjModel) -> Result<Self, EnvError> {
        let torso = element_id(model, MjtObjBase::mjOBJ_BODY, "torso", id.name())?;
        let sensor = element_id(
            model,
            MjtObjBase::mjOBJ_SENSOR,
            "torso_subtreelinvel",
            id.name(),
        )?;
        Ok(Self {
            id,
            torso,
            subtreelinvel_adr: model.sensor_adr()[sensor] as usize,
            upright_as_height: id.body().suite() == Suite::Playground,
        })
    }

    fn torso_height(&self, physics: &Physics) -> f64 {
        physics.data().xpos()[self.torso][2]
    }

    /// Values of [`Task::reward_inputs`].
    pub const REWARD_INPUTS: usize = 3;

    /// The reward of `task` (stand, walk or run) from [`Task::reward_inputs`] of the state reached.
    pub fn reward_of(task: TaskId, inputs: &[f64]) -> f64 {
        let (height, upright_zz, horizontal_velocity) = (inputs[0], inputs[1], inputs[2]);
        let standing = tolerance(
            height,
            STAND_HEIGHT,
            f64::INFINITY,
            STAND_HEIGHT / 2.0,
            Sigmoid::Gaussian,
            DEFAULT_VALUE_AT_MARGIN,
        );
        let upright = (1.0 + upright_zz) / 2.0;
        let stand_reward = (3.0 * standing + upright) / 4.0;
        let move_speed = task.move_speed();
        if move_speed == 0.0 {
            return stand_reward;
        }
        let move_reward = tolerance(
            horizontal_velocity,
            move_speed,
            f64::INFINITY,
            move_speed / 2.0,
            Sigmoid::Linear,
            0.5,
        );
        stand_reward * (5.0 * move_reward + 1.0) / 6.0
    }
}

impl Task for Walker {
    fn id(&self) -> TaskId {
        self.id
    }

    /// dm_control's randomisation. Playground's draws the same (root pitch uniform in [-pi, pi], the six leg joints
    /// uniform in their ranges, root position 0) from JAX's RNG; here from the environment's stream.
    fn initialize_episode(
        &mut self,
        physics: &mut Physics,
        random: &mut RandomState,
    ) -> Result<(), EnvError> {
        randomize_limited_and_rotational_joints(physics, random)
    }

    fn observation(&self, physics: &Physics, out: &mut [f64]) {
        let d = physics.data();
        let xmat = d.xmat();
        for (i, m) in xmat[1..].iter().enumerate() {
            out[2 * i] = m[0];
            out[2 * i + 1] = m[2];
        }
        let k = 2 * (xmat.len() - 1);
        out[k] = if self.upright_as_height {
            xmat[self.torso][8]
        } else {
            self.torso_height(physics)
        };
        out[k + 1..].copy_from_slice(d.qvel());
    }

    /// torso height, torso upright (`xmat zz`), the torso subtree's horizontal velocity.
    fn reward_inputs(&self, physics: &Physics, out: &mut [f64]) {
        let d = physics.data();
        out[0] = self.torso_height(physics);
        out[1] = d.xmat()[self.torso][8];
        out[2] = d.sensordata()[self.subtreelinvel_adr];
    }

    fn terminated(&self, _physics: &Physics) -> bool {
        false
    }
}
