//! The suite's tasks, one file per body, ported from `dm_control/suite/{walker,humanoid,cheetah}.py`.
pub mod cheetah;
pub mod humanoid;
pub mod walker;

use crate::error::EnvError;
use crate::physics::Physics;
use bsp_core::rng::RandomState;
use mujoco_rs::mujoco_c::mjtJoint;

/// `randomizers.randomize_limited_and_rotational_joints`: limited hinges and slides uniform in their range,
/// unlimited hinges uniform in [-pi, pi], a free joint's quaternion from `rand(4)` normalised (position kept).
/// Draws from `random` in joint order, exactly as dm_control does.
pub(crate) fn randomize_limited_and_rotational_joints(
    physics: &mut Physics,
    random: &mut RandomState,
) -> Result<(), EnvError> {
    let model = physics.model();
    let joints: Vec<(mjtJoint, bool, [f64; 2], usize)> = (0..model.ffi().njnt as usize)
        .map(|j| {
            (
                model.jnt_type()[j],
                model.jnt_limited()[j],
                model.jnt_range()[j],
                model.jnt_qposadr()[j] as usize,
            )
        })
        .collect();
    let qpos = physics.data_mut().qpos_mut();
    for (kind, limited, [lo, hi], adr) in joints {
        match (kind, limited) {
            (mjtJoint::mjJNT_HINGE | mjtJoint::mjJNT_SLIDE, true) => {
                qpos[adr] = random.uniform(lo, hi)
            }
            (mjtJoint::mjJNT_HINGE, false) => {
                qpos[adr] = random.uniform(-std::f64::consts::PI, std::f64::consts::PI)
            }
            (mjtJoint::mjJNT_FREE, _) => {
                // dm_control keeps `rand(4)` here rather than `randn(4)` for benchmark continuity.
                let q: [f64; 4] = std::array::from_fn(|_| random.random_sample());
                // `np.linalg.norm` is `sqrt(q.dot(q))`, and numpy's OpenBLAS `ddot` accumulates left to right with
                // fused multiply-adds; the same order here gives the same bits (checked on 300 seeds).
                let dot = q[3].mul_add(q[3], q[2].mul_add(q[2], q[1].mul_add(q[1], q[0] * q[0])));
                let norm = dot.sqrt();
                for (i, v) in q.iter().enumerate() {
                    qpos[adr + 3 + i] = v / norm;
                }
            }
            (mjtJoint::mjJNT_BALL, _) => {
                return Err(EnvError::Config(
                    "ball joints are not randomised by this port (neither walker nor humanoid has one)".into(),
                ));
            }
            // Unlimited slides (the walker's root x and z) keep their reset value.
            _ => {}
        }
    }
    Ok(())
}
