//! MuJoCo physics with dm_control's stepping and reset semantics (`dm_control/mujoco/engine.py`).
//!
//! One [`MjModel`] per body is loaded once and shared (`Arc`) by every environment and thread; each environment
//! owns its `MjData`. Warnings that MuJoCo raises during a step (which make it silently reset the data) become
//! [`EnvError::Physics`], as dm_control's `check_invalid_state` turns them into `PhysicsError`.
use crate::error::EnvError;
use crate::task::{Body, Suite};
use mujoco_rs::mujoco_c::{mjtState, mjtWarning};
use mujoco_rs::prelude::{MjData, MjLogMessage, MjModel, MjtLogLevel, MjtObjBase, set_log_handler};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Once};

const N_WARNING: usize = mjtWarning::mjNWARNING as usize;
const WARNING_NAMES: [&str; N_WARNING] = [
    "mjWARN_INERTIA",
    "mjWARN_CONTACTFULL",
    "mjWARN_CNSTRFULL",
    "mjWARN_BADQPOS",
    "mjWARN_BADQVEL",
    "mjWARN_BADQACC",
    "mjWARN_BADCTRL",
];

/// The directory holding `suite/{walker,humanoid,cheetah}.xml` and `suite/common/`: `$BSP_MODEL_DIR` if set,
/// else the repository's `.cache/mujoco/models` that `scripts/setup.py` fills.
pub fn model_dir() -> PathBuf {
    std::env::var_os("BSP_MODEL_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("BSP_DEFAULT_MODEL_DIR")))
}

/// MuJoCo's default message handler prints and appends to `MUJOCO_LOG.TXT` in the working directory; warnings
/// already reach the caller as [`EnvError::Physics`], so they only go to stderr here (debug and info messages, such
/// as compile timings, are dropped), and no file is left behind.
fn log_to_stderr(message: &MjLogMessage) {
    if matches!(
        message.level(),
        MjtLogLevel::mjLOG_WARNING | MjtLogLevel::mjLOG_ERROR
    ) {
        eprintln!(
            "MuJoCo {:?}: {} {}",
            message.level(),
            message.subject(),
            message.body().unwrap_or_default()
        );
    }
}

/// Loads the body's model from `dir` (see [`model_dir`]), failing clearly when the file is missing or invalid.
pub fn load_model(body: Body, dir: &Path) -> Result<Arc<MjModel>, EnvError> {
    static HANDLER: Once = Once::new();
    // SAFETY: runs before the first model of the process exists, so no thread can be simulating yet.
    HANDLER.call_once(|| unsafe { set_log_handler(log_to_stderr) });
    let path = dir.join(body.xml());
    if !path.is_file() {
        return Err(EnvError::MissingModel { path });
    }
    let mut model = MjModel::from_xml(&path).map_err(|e| EnvError::ModelLoad {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    if let Some(dt) = body.timestep() {
        // SAFETY: a plain f64 option of a model no data or thread uses yet.
        unsafe { model.ffi_mut().opt.timestep = dt };
    }
    Ok(Arc::new(model))
}

/// Looks up the id of a named model element, or says which task needed it.
pub(crate) fn element_id(
    model: &MjModel,
    kind: MjtObjBase,
    name: &str,
    task: &str,
) -> Result<usize, EnvError> {
    model
        .name_to_id(kind, name)
        .ok_or_else(|| EnvError::ModelMismatch {
            path: "loaded model".into(),
            kind: match kind {
                MjtObjBase::mjOBJ_BODY => "body",
                MjtObjBase::mjOBJ_SENSOR => "sensor",
                _ => "element",
            },
            name: name.to_string(),
            task: task.to_string(),
        })
}

/// One simulation: a shared model and this environment's data.
pub struct Physics {
    data: MjData<Arc<MjModel>>,
    n_sub_steps: usize,
    /// Whose stepping order a control step follows (see [`Physics::step`]).
    order: Suite,
}

impl Physics {
    pub fn new(model: Arc<MjModel>, n_sub_steps: usize, order: Suite) -> Self {
        assert!(n_sub_steps >= 1, "n_sub_steps must be at least 1");
        Self {
            data: MjData::new(model),
            n_sub_steps,
            order,
        }
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    pub fn data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }

    pub fn n_sub_steps(&self) -> usize {
        self.n_sub_steps
    }

    pub fn nu(&self) -> usize {
        self.model().ffi().nu as usize
    }

    fn warning_counts(&self) -> [i32; N_WARNING] {
        let w = self.data.warning();
        std::array::from_fn(|i| w[i].number)
    }

    /// Runs `f` and fails if it raised any MuJoCo warning (dm_control's `check_invalid_state`).
    fn checked(&mut self, f: impl FnOnce(&mut MjData<Arc<MjModel>>)) -> Result<(), EnvError> {
        let before = self.warning_counts();
        f(&mut self.data);
        let after = self.warning_counts();
        let raised: Vec<&str> = (0..N_WARNING)
            .filter(|&i| after[i] > before[i])
            .map(|i| WARNING_NAMES[i])
            .collect();
        if raised.is_empty() {
            Ok(())
        } else {
            Err(EnvError::Physics {
                warnings: raised.join(", "),
            })
        }
    }

    /// `Physics.reset()`: `mj_resetData` then `mj_forward`, warnings ignored (as dm_control's `reset_context` does).
    ///
    /// dm_control runs these forwards with actuation disabled; here the controls are zero after `mj_resetData` and
    /// both bodies' actuators are plain motors (gain x ctrl, no bias, no dynamics), so actuation contributes exactly
    /// nothing and the shared model need not be mutated. The parity tests check the resulting state bit for bit.
    pub fn reset(&mut self) {
        self.data.reset();
        self.data.forward();
    }

    /// `Physics.after_reset()`: `mj_forward` of the state the task set.
    pub fn forward(&mut self) -> Result<(), EnvError> {
        self.checked(|d| d.forward())
    }

    /// Sets the controls to `ctrl` and advances one control step. dm_control's order: `mj_step2`,
    /// `mj_step` x (n - 1), `mj_step1`, so positions, velocities and sensors are current for the new state.
    /// Playground's (`mjx_env.step`: `mjx.step` x n, each a forward pass then the integration): `mj_step` x n, so
    /// velocities are the new state's while positions (`xpos`, `xmat`) and sensors are those the last substep's
    /// forward pass computed, one substep old, which is what Playground's observations and rewards read.
    pub fn step(&mut self, ctrl: &[f64]) -> Result<(), EnvError> {
        self.data.ctrl_mut().copy_from_slice(ctrl);
        self.advance(self.n_sub_steps)
    }

    /// `n` physics steps with the current controls in this physics' order (dm_control's legacy
    /// `Physics.step(nstep=n)`: `mj_step2`, `mj_step` x (n - 1), `mj_step1`; Playground's: `mj_step` x n), failing
    /// on a MuJoCo warning: a control step, or a task's settling steps at reset.
    pub fn advance(&mut self, n: usize) -> Result<(), EnvError> {
        let order = self.order;
        self.checked(|d| match order {
            Suite::DmControl => {
                d.step2();
                for _ in 1..n {
                    d.step();
                }
                d.step1();
            }
            Suite::Playground => {
                for _ in 0..n {
                    d.step();
                }
            }
        })
    }

    /// Sets the simulation clock (`data.time`).
    pub fn set_time(&mut self, t: f64) {
        // SAFETY: a plain f64 field of mjData; nothing else holds a reference into it here.
        unsafe { self.data.ffi_mut().time = t };
    }

    /// Overwrites qpos and qvel (other state stays as the last reset left it); call [`Physics::forward`] next.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<(), EnvError> {
        let (nq, nv) = (self.data.qpos().len(), self.data.qvel().len());
        if qpos.len() != nq {
            return Err(EnvError::StateLength {
                what: "qpos",
                expected: nq,
                got: qpos.len(),
            });
        }
        if qvel.len() != nv {
            return Err(EnvError::StateLength {
                what: "qvel",
                expected: nv,
                got: qvel.len(),
            });
        }
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        Ok(())
    }

    /// MuJoCo's integration state (`mj_getState(mjSTATE_INTEGRATION)`), everything a step reads.
    pub fn state(&self) -> Vec<f64> {
        self.data
            .state(mjtState::mjSTATE_INTEGRATION as u32)
            .into_vec()
    }

    /// Puts back a [`Physics::state`] and recomputes what the last step's `mj_step1` left in the data (positions,
    /// velocities, sensors: functions of the state alone), so the next [`Physics::step`] gives the same bits as it
    /// would have on the original. (In Playground's order the next step starts with a whole `mj_step`, which
    /// recomputes all of that from the state itself.)
    pub fn restore(&mut self, state: &[f64]) -> Result<(), EnvError> {
        let want = self
            .model()
            .state_size(mjtState::mjSTATE_INTEGRATION as u32);
        if state.len() != want {
            return Err(EnvError::StateLength {
                what: "integration state",
                expected: want,
                got: state.len(),
            });
        }
        if state.iter().any(|v| !v.is_finite()) {
            return Err(EnvError::Config(
                "the checkpointed physics state holds a NaN or infinity".into(),
            ));
        }
        self.data
            .set_state(state, mjtState::mjSTATE_INTEGRATION as u32)
            .map_err(|e| EnvError::Config(format!("cannot restore the physics state: {e}")))?;
        self.data.step1();
        Ok(())
    }

    /// Bare physics for the benchmark ceiling: controls, then `mj_step` x n, no observation or reward.
    pub fn step_bare(&mut self, ctrl: &[f64]) {
        self.data.ctrl_mut().copy_from_slice(ctrl);
        for _ in 0..self.n_sub_steps {
            self.data.step();
        }
    }
}
