//! The 21-joint humanoid (`dm_control/suite/humanoid.py`): stand, walk (1 m/s) and run (10 m/s).
use super::randomize_limited_and_rotational_joints;
use crate::error::EnvError;
use crate::physics::{Physics, element_id};
use crate::rewards::{DEFAULT_VALUE_AT_MARGIN, Sigmoid, numpy_sum, tolerance};
use crate::task::{Suite, Task, TaskId};
use bsp_core::rng::RandomState;
use mujoco_rs::prelude::{MjModel, MjtObjBase};

const STAND_HEIGHT: f64 = 1.4;

pub struct Humanoid {
    id: TaskId,
    torso: usize,
    head: usize,
    /// left hand, left foot, right hand, right foot: dm_control's `extremities` order.
    limbs: [usize; 4],
    subtreelinvel_adr: usize,
}

impl Humanoid {
    pub const OBS_PARTS: &'static [(&'static str, usize)] = &[
        ("joint_angles", 21),
        ("head_height", 1),
        ("extremities", 12),
        ("torso_vertical", 3),
        ("com_velocity", 3),
        ("velocity", 27),
    ];

    pub fn new(id: TaskId, model: &MjModel) -> Result<Self, EnvError> {
        let body = |name: &str| element_id(model, MjtObjBase::mjOBJ_BODY, name, id.name());
        let sensor = element_id(
            model,
            MjtObjBase::mjOBJ_SENSOR,
            "torso_subtreelinvel",
            id.name(),
        )?;
        Ok(Self {
            id,
            torso: body("torso")?,
            head: body("head")?,
            limbs: [
                body("left_hand")?,
                body("left_foot")?,
                body("right_hand")?,
                body("right_foot")?,
            ],
            subtreelinvel_adr: model.sensor_adr()[sensor] as usize,
        })
    }

    fn com_velocity(&self, physics: &Physics) -> [f64; 3] {
        let s = &physics.data().sensordata()[self.subtreelinvel_adr..self.subtreelinvel_adr + 3];
        [s[0], s[1], s[2]]
    }
}

impl Humanoid {
    /// Values of [`Task::reward_inputs`].
    pub const REWARD_INPUTS: usize = 5;

    /// The reward of `task` (stand, walk or run) from [`Task::reward_inputs`] of the state reached.
    pub fn reward_of(task: TaskId, inputs: &[f64]) -> f64 {
        let (head_height, upright_zz, small_control, v) =
            (inputs[0], inputs[1], inputs[2], [inputs[3], inputs[4]]);
        let standing = tolerance(
            head_height,
            STAND_HEIGHT,
            f64::INFINITY,
            STAND_HEIGHT / 4.0,
            Sigmoid::Gaussian,
            DEFAULT_VALUE_AT_MARGIN,
        );
        let upright = tolerance(upright_zz, 0.9, f64::INFINITY, 1.9, Sigmoid::Linear, 0.0);
        let stand_reward = standing * upright;
        let move_speed = task.move_speed();
        if move_speed == 0.0 {
            let dont_move = (tolerance(
                v[0],
                0.0,
                0.0,
                2.0,
                Sigmoid::Gaussian,
                DEFAULT_VALUE_AT_MARGIN,
            ) + tolerance(
                v[1],
                0.0,
                0.0,
                2.0,
                Sigmoid::Gaussian,
                DEFAULT_VALUE_AT_MARGIN,
            )) / 2.0;
            small_control * stand_reward * dont_move
        } else {
            let com_speed = (v[0] * v[0] + v[1] * v[1]).sqrt();
            let mv = tolerance(
                com_speed,
                move_speed,
                f64::INFINITY,
                move_speed,
                Sigmoid::Linear,
                0.0,
            );
            let mv = (5.0 * mv + 1.0) / 6.0;
            small_control * stand_reward * mv
        }
    }
}

impl Task for Humanoid {
    fn id(&self) -> TaskId {
        self.id
    }

    /// Resamples until the initial configuration has no contacts, as dm_control does. Playground's humanoid starts
    /// every episode in the model's default pose (`qpos0`, standing), drawing nothing.
    fn initialize_episode(
        &mut self,
        physics: &mut Physics,
        random: &mut RandomState,
    ) -> Result<(), EnvError> {
        if self.id.body().suite() == Suite::Playground {
            return Ok(());
        }
        loop {
            randomize_limited_and_rotational_joints(physics, random)?;
            physics.forward()?;
            if physics.data().ffi().ncon == 0 {
                return Ok(());
            }
        }
    }

    fn observation(&self, physics: &Physics, out: &mut [f64]) {
        let d = physics.data();
        let (xpos, xmat) = (d.xpos(), d.xmat());
        out[..21].copy_from_slice(&d.qpos()[7..]);
        out[21] = xpos[self.head][2];
        // torso_to_limb.dot(torso_frame): the limb offset expressed in the torso frame, accumulated in OpenBLAS's
        // order (over rows, with fused multiply-adds) so it rounds as numpy's does.
        let (r, p) = (&xmat[self.torso], xpos[self.torso]);
        for (k, &limb) in self.limbs.iter().enumerate() {
            let v = [
                xpos[limb][0] - p[0],
                xpos[limb][1] - p[1],
                xpos[limb][2] - p[2],
            ];
            for j in 0..3 {
                out[22 + 3 * k + j] = v[2].mul_add(r[6 + j], v[1].mul_add(r[3 + j], v[0] * r[j]));
            }
        }
        out[34..37].copy_from_slice(&r[6..9]);
        out[37..40].copy_from_slice(&self.com_velocity(physics));
        out[40..].copy_from_slice(d.qvel());
    }

    /// head height, torso upright (`xmat zz`), the small-control factor `(4 + mean tolerance(ctrl)) / 5` of the
    /// raw controls, the centre of mass's x and y velocity.
    fn reward_inputs(&self, physics: &Physics, out: &mut [f64]) {
        let d = physics.data();
        out[0] = d.xpos()[self.head][2];
        out[1] = d.xmat()[self.torso][8];
        // Raw controls, not clamped to the control range.
        let ctrl = d.ctrl();
        let mut per_actuator = [0.0; 21];
        for (p, &c) in per_actuator.iter_mut().zip(ctrl) {
            *p = tolerance(c, 0.0, 0.0, 1.0, Sigmoid::Quadratic, 0.0);
        }
        let small_control = numpy_sum(&per_actuator[..ctrl.len()]) / ctrl.len() as f64;
        out[2] = (4.0 + small_control) / 5.0;
        let v = self.com_velocity(physics);
        out[3] = v[0];
        out[4] = v[1];
    }

    fn terminated(&self, _physics: &Physics) -> bool {
        false
    }
}
