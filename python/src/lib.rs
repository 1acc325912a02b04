//! `bsp_gym._bsp`: the Rust side of the Python package. `Env` is one task of the suite (bsp's `ControlEnv`, the
//! same physics, seeding and observations as Python dm_control's `suite.load(...)`); `VecEnv` is bsp's vector
//! environment (threads inside Rust, the GIL released while it steps, episodes auto-reset in the step that ends
//! them). Observations come back as float64 NumPy arrays made from the Rust vectors without a copy (the vector's
//! buffer becomes the array's); actions are read from the caller's array in place when it is contiguous float64.
use bsp_env::control::Env as _;
use bsp_env::wrappers::EnvConfig;
use bsp_env::{ControlEnv, TaskId};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

fn err(e: impl std::fmt::Display) -> PyErr {
    PyRuntimeError::new_err(e.to_string())
}

fn task_of(name: &str) -> PyResult<TaskId> {
    name.parse::<TaskId>()
        .map_err(|e| PyValueError::new_err(e.to_string()))
}

/// The registered tasks' names.
#[pyfunction]
fn tasks() -> Vec<&'static str> {
    TaskId::ALL.iter().map(|t| t.name()).collect()
}

/// One task: `Env(task, seed=0)`; `reset(seed)` with a seed equals dm_control's
/// `suite.load(domain, task, task_kwargs={"random": seed}).reset()`, without one it continues the stream.
#[pyclass(unsendable)]
struct Env {
    env: ControlEnv,
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (task, seed = 0))]
    fn new(task: &str, seed: u32) -> PyResult<Self> {
        Ok(Self {
            env: ControlEnv::new(task_of(task)?, seed).map_err(err)?,
        })
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.env.spec().obs_dim
    }

    #[getter]
    fn act_dim(&self) -> usize {
        self.env.spec().act_dim
    }

    #[getter]
    fn action_low(&self) -> Vec<f64> {
        self.env.spec().action_low.clone()
    }

    #[getter]
    fn action_high(&self) -> Vec<f64> {
        self.env.spec().action_high.clone()
    }

    /// `step` calls per episode before the time limit truncates it.
    #[getter]
    fn time_limit(&self) -> usize {
        self.env.spec().time_limit
    }

    #[getter]
    fn control_timestep(&self) -> f64 {
        self.env.spec().control_timestep
    }

    /// The named observation parts in order, with their sizes (dm_control's observation dict, flattened).
    #[getter]
    fn obs_parts(&self) -> Vec<(&'static str, usize)> {
        self.env.spec().obs_parts.clone()
    }

    #[pyo3(signature = (seed = None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u32>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        Ok(self.env.reset(seed).map_err(err)?.obs.into_pyarray(py))
    }

    /// `(obs, reward, terminated, truncated)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64, bool, bool)> {
        let a = action.as_slice().map_err(err)?;
        if a.len() != self.env.spec().act_dim {
            return Err(PyValueError::new_err(format!(
                "action has {} values, the task takes {}",
                a.len(),
                self.env.spec().act_dim
            )));
        }
        let t = self.env.step(a).map_err(err)?;
        Ok((t.obs.into_pyarray(py), t.reward, t.terminated, t.truncated))
    }
}

/// `num_envs` environments of one task (or a body, to cycle its tasks), environment i seeded from `seed` as bsp's
/// runs seed theirs, stepped on `threads` Rust threads with the GIL released.
#[pyclass(unsendable)]
struct VecEnv {
    venv: bsp_env::VecEnv,
}

#[pymethods]
impl VecEnv {
    #[new]
    #[pyo3(signature = (task, num_envs, seed = 0, threads = 1))]
    fn new(task: &str, num_envs: usize, seed: u64, threads: usize) -> PyResult<Self> {
        let cfg = EnvConfig {
            task: task.into(),
            ..EnvConfig::default()
        };
        if num_envs == 0 || threads == 0 {
            return Err(PyValueError::new_err(
                "num_envs and threads must be at least 1",
            ));
        }
        Ok(Self {
            venv: bsp_env::VecEnv::from_config(&cfg, num_envs, seed, threads).map_err(err)?,
        })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.venv.len()
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.venv.spec().obs_dim
    }

    #[getter]
    fn act_dim(&self) -> usize {
        self.venv.spec().act_dim
    }

    #[getter]
    fn action_low(&self) -> Vec<f64> {
        self.venv.spec().action_low.clone()
    }

    #[getter]
    fn action_high(&self) -> Vec<f64> {
        self.venv.spec().action_high.clone()
    }

    /// The stacked first observations `[num_envs, obs_dim]` (each env continues its own stream).
    fn reset<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let venv = &mut self.venv;
        let (obs, _) = py.detach(|| venv.reset()).map_err(err)?;
        let (n, d) = (self.venv.len(), self.venv.spec().obs_dim);
        obs.into_pyarray(py).reshape([n, d]).map_err(err)
    }

    /// `(obs [n, d], reward [n], terminated [n], truncated [n], final_obs [n, d], has_final [n])`: an env whose
    /// episode ended at this step is already reset (`obs` is the new episode's first observation) and its last
    /// observation is in `final_obs` (rows of the others are 0).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<(
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray1<bool>>,
    )> {
        let (n, d, a) = (
            self.venv.len(),
            self.venv.spec().obs_dim,
            self.venv.spec().act_dim,
        );
        if actions.shape() != [n, a] {
            return Err(PyValueError::new_err(format!(
                "actions have shape {:?}, this vector env takes [{n}, {a}]",
                actions.shape()
            )));
        }
        let acts: Vec<f64> = match actions.as_slice() {
            Ok(s) => s.to_vec(),
            Err(_) => actions.as_array().iter().copied().collect(),
        };
        let venv = &mut self.venv;
        let s = py.detach(|| venv.step(&acts)).map_err(err)?;
        let mut fin = vec![0.0; n * d];
        let mut has = vec![false; n];
        for (e, f) in s.final_obs.iter().enumerate() {
            if let Some(f) = f {
                fin[e * d..(e + 1) * d].copy_from_slice(f);
                has[e] = true;
            }
        }
        Ok((
            s.obs.into_pyarray(py).reshape([n, d]).map_err(err)?,
            s.reward.into_pyarray(py),
            s.terminated.into_pyarray(py),
            s.truncated.into_pyarray(py),
            fin.into_pyarray(py).reshape([n, d]).map_err(err)?,
            has.into_pyarray(py),
        ))
    }
}

#[pymodule]
fn _bsp(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(tasks, m)?)?;
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    Ok(())
}
