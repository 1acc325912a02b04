//! The planar cheetah (`dm_control/suite/cheetah.py`): run, rewarded linearly up to 10 m/s.
use crate::error::EnvError;
use crate::physics::{Physics, element_id};
use crate::rewards::{Sigmoid, tolerance};
use crate::task::{Task, TaskId};
use bsp_core::rng::RandomState;
use mujoco_rs::prelude::{MjModel, MjtObjBase};

/// Running speed above which the reward is 1 (`_RUN_SPEED`).
const RUN_SPEED: f64 = 10.0;
/// Physics steps that let the randomised pose settle before the episode starts (`physics.step(nstep=200)`).
const SETTLE_STEPS: usize = 200;

pub struct Cheetah {
    id: TaskId,
    subtreelinvel_adr: usize,
}

impl Cheetah {
    /// position: `qpos[1:]` (the horizontal root position left out); velocity: `qvel`.
    pub const OBS_PARTS: &'static [(&'static str, usize)] = &[("position", 8), ("velocity", 9)];

    pub fn new(id: TaskId, model: &MjModel) -> Result<Self, EnvError> {
        let sensor = element_id(
            model,
            MjtObjBase::mjOBJ_SENSOR,
            "torso_subtreelinvel",
            id.name(),
        )?;
        Ok(Self {
            id,
            subtreelinvel_adr: model.sensor_adr()[sensor] as usize,
        })
    }
}

impl Cheetah {
    /// Values of [`Task::reward_inputs`].
    pub const REWARD_INPUTS: usize = 1;

    /// The run reward from [`Task::reward_inputs`] of the state reached.
    pub fn reward_of(_task: TaskId, inputs: &[f64]) -> f64 {
        tolerance(
            inputs[0],
            RUN_SPEED,
            f64::INFINITY,
            RUN_SPEED,
            Sigmoid::Linear,
            0.0,
        )
    }
}

impl Task for Cheetah {
    fn id(&self) -> TaskId {
        self.id
    }

    /// The limited joints (every joint but the root's three) uniform in their range, drawn in joint order, then
    /// 200 physics steps with zero controls in dm_control's legacy order (`mj_step2` on the data the reset left,
    /// `mj_step` x 199, `mj_step1`) and the clock set back to 0.
    fn initialize_episode(
        &mut self,
        physics: &mut Physics,
        random: &mut RandomState,
    ) -> Result<(), EnvError> {
        let model = physics.model();
        let m = model.ffi();
        if m.nq != m.njnt {
            return Err(EnvError::Config(format!(
                "{}: the cheetah's reset assumes one degree of freedom per joint (nq {}, njnt {})",
                self.id, m.nq, m.njnt
            )));
        }
        let limited: Vec<(usize, [f64; 2])> = (0..m.njnt as usize)
            .filter(|&j| model.jnt_limited()[j])
            .map(|j| (model.jnt_qposadr()[j] as usize, model.jnt_range()[j]))
            .collect();
        let qpos = physics.data_mut().qpos_mut();
        for (adr, [lo, hi]) in limited {
            qpos[adr] = random.uniform(lo, hi);
        }
        physics.advance(SETTLE_STEPS)?;
        physics.set_time(0.0);
        Ok(())
    }

    fn observation(&self, physics: &Physics, out: &mut [f64]) {
        let d = physics.data();
        let nq = d.qpos().len();
        out[..nq - 1].copy_from_slice(&d.qpos()[1..]);
        out[nq - 1..].copy_from_slice(d.qvel());
    }

    /// The torso subtree's horizontal velocity.
    fn reward_inputs(&self, physics: &Physics, out: &mut [f64]) {
        out[0] = physics.data().sensordata()[self.subtreelinvel_adr];
    }

    fn terminated(&self, _physics: &Physics) -> bool {
        false
    }
}
