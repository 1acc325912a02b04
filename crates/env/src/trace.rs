//! Replaying dm_control traces: the parity check between this port and the Python suite.
//!
//! A trace is JSON lines. The first line is the dm_control state right after `reset()`:
//! `{"task": "walker-stand", "seed": 0, "qpos": [...], "qvel": [...], "obs": [...]}` (obs flattened in dm_control's
//! order; `seed`, optional, the environment's `task_kwargs={"random": seed}`); then one line per step:
//! `{"action": [...], "reward": r, "obs": [...]}`.
//!
//! With a seed the replay resets by it (and checks that it reaches the trace's qpos and qvel), so the whole MuJoCo
//! state after reset is dm_control's, including what qpos and qvel do not hold: the solver's warm start that the
//! cheetah's 200 settling steps leave. Without one the state is injected (`mj_resetData`, qpos, qvel,
//! `mj_forward`), exact for walker and humanoid, whose reset takes no physics step.
use crate::control::{ControlEnv, Env};
use crate::error::EnvError;
use crate::task::TaskId;
use std::io::BufRead;
use std::path::Path;

#[derive(serde::Deserialize)]
struct Header {
    task: String,
    seed: Option<u32>,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    obs: Vec<f64>,
}

#[derive(serde::Deserialize)]
struct StepLine {
    action: Vec<f64>,
    reward: f64,
    obs: Vec<f64>,
}

/// Largest differences between the replay and the trace.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ReplayReport {
    pub task: String,
    pub steps: usize,
    /// max |obs difference| of the initial state (injected, or reached by the seeded reset).
    pub reset_obs_diff: f64,
    /// max |qpos, qvel difference| the seeded reset left from the trace's (0 when the state was injected).
    pub reset_state_diff: f64,
    /// max |obs difference| over all steps, and the first step where it occurred (1-based).
    pub max_obs_diff: f64,
    pub max_obs_diff_step: usize,
    pub max_reward_diff: f64,
    pub max_reward_diff_step: usize,
    /// Whether the port truncated the episode exactly at the trace's last step (a full 1000-step trace), or
    /// not before it (a shorter one).
    pub episode_end_matches: bool,
}

impl ReplayReport {
    pub fn max_diff(&self) -> f64 {
        self.reset_obs_diff
            .max(self.reset_state_diff)
            .max(self.max_obs_diff)
            .max(self.max_reward_diff)
    }
}

/// The largest |a - b| (a NaN on either side counts as infinitely far; the lengths are checked by the caller).
fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let d = (x - y).abs();
            if d.is_nan() { f64::INFINITY } else { d }
        })
        .fold(0.0, f64::max)
}

/// Injects the trace's initial state into a fresh environment of its task and replays its actions.
pub fn replay(path: &Path) -> Result<ReplayReport, EnvError> {
    let file_err = |reason: String| EnvError::File {
        path: path.to_path_buf(),
        reason,
    };
    let file =
        std::fs::File::open(path).map_err(|e| file_err(format!("cannot open trace: {e}")))?;
    let mut lines = std::io::BufReader::new(file).lines().enumerate();
    let (_, first) = lines.next().ok_or_else(|| file_err("empty trace".into()))?;
    let first = first.map_err(|e| file_err(e.to_string()))?;
    let header: Header = serde_json::from_str(&first)
        .map_err(|e| file_err(format!("line 1 is not a trace header: {e}")))?;
    let task: TaskId = header.task.parse()?;
    let (mut env, reset, reset_state_diff) = match header.seed {
        Some(seed) => {
            let mut env = ControlEnv::new(task, seed)?;
            let reset = env.reset(Some(seed))?;
            let d = env.physics().data();
            if d.qpos().len() != header.qpos.len() || d.qvel().len() != header.qvel.len() {
                return Err(file_err(format!(
                    "trace qpos/qvel have {}/{} values, {task} has {}/{}",
                    header.qpos.len(),
                    header.qvel.len(),
                    d.qpos().len(),
                    d.qvel().len()
                )));
            }
            let diff =
                max_abs_diff(d.qpos(), &header.qpos).max(max_abs_diff(d.qvel(), &header.qvel));
            (env, reset, diff)
        }
        None => {
            let mut env = ControlEnv::new(task, 0)?;
            let reset = env.reset_to_state(&header.qpos, &header.qvel)?;
            (env, reset, 0.0)
        }
    };
    if reset.obs.len() != header.obs.len() {
        return Err(file_err(format!(
            "trace obs has {} values, {task} has {}",
            header.obs.len(),
            reset.obs.len()
        )));
    }
    let mut report = ReplayReport {
        task: task.name().into(),
        steps: 0,
        reset_obs_diff: max_abs_diff(&reset.obs, &header.obs),
        reset_state_diff,
        max_obs_diff: 0.0,
        max_obs_diff_step: 0,
        max_reward_diff: 0.0,
        max_reward_diff_step: 0,
        episode_end_matches: true,
    };
    let mut ended_at = None;
    for (i, line) in lines {
        let line = line.map_err(|e| file_err(e.to_string()))?;
        if line.trim().is_empty() {
            continue;
        }
        let step: StepLine = serde_json::from_str(&line)
            .map_err(|e| file_err(format!("line {} is not a trace step: {e}", i + 1)))?;
        let (ds, da) = (env.spec().obs_dim, env.spec().act_dim);
        if step.obs.len() != ds || step.action.len() != da {
            return Err(file_err(format!(
                "line {}: a {task} step has {da} action and {ds} obs values, this one has {} and {}",
                i + 1,
                step.action.len(),
                step.obs.len()
            )));
        }
        if ended_at.is_some() {
            report.episode_end_matches = false;
            break;
        }
        let t = env.step(&step.action)?;
        report.steps += 1;
        let d_obs = max_abs_diff(&t.obs, &step.obs);
        if d_obs > report.max_obs_diff {
            (report.max_obs_diff, report.max_obs_diff_step) = (d_obs, report.steps);
        }
        let d_rew = max_abs_diff(&[t.reward], &[step.reward]);
        if d_rew > report.max_reward_diff || d_rew.is_nan() {
            (report.max_reward_diff, report.max_reward_diff_step) = (d_rew, report.steps);
        }
        if t.done() {
            ended_at = Some(report.steps);
        }
    }
    if report.steps == 0 {
        return Err(file_err(
            "the trace has a header but no steps: nothing to compare".into(),
        ));
    }
    if report.steps == env.spec().time_limit {
        report.episode_end_matches &= ended_at == Some(report.steps);
    }
    Ok(report)
}
