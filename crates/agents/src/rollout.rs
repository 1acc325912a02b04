//! Experience from a vector env as episodes: every env's stretch of a collection recorded as a [`Segment`] (raw
//! observations, the actions applied after clipping, the task rewards, the end reason), the one recorder that PPO's
//! rollouts and the other collectors share, and the collector for policies without a rollout buffer of their own
//! (random actions, DDPG).
use crate::error::AgentError;
use bsp_core::{ObsNormalizer, RandomState};
use bsp_data::Episode;
use bsp_env::{EnvSpec, TaskId, VecEnv, VecStep};

/// One env's stretch of a collection as an episode, with the collection row of each of its transitions
/// (`row = t * n_envs + env`); `episode.end` is None where the collection ended first.
#[derive(Clone, Debug)]
pub struct Segment {
    pub episode: Episode,
    pub rows: Vec<usize>,
}

/// The open segment of every env of a collection.
pub struct Recorder {
    open: Vec<Segment>,
    obs_dim: usize,
    act_dim: usize,
}

impl Recorder {
    /// One segment per env, starting at its observation in `obs` (`[n, obs_dim]`, raw) of task `tasks[env]`.
    pub fn start(obs: &[f64], tasks: &[TaskId], obs_dim: usize, act_dim: usize) -> Self {
        let open = tasks
            .iter()
            .enumerate()
            .map(|(e, &task)| Segment {
                episode: Episode::new(task, &obs[e * obs_dim..(e + 1) * obs_dim], act_dim),
                rows: Vec::new(),
            })
            .collect();
        Self {
            open,
            obs_dim,
            act_dim,
        }
    }

    /// Records step `t` of the collection: `actions` (`[n, act_dim]`) as applied, and what `step` returned. A
    /// segment whose episode ended goes to `closed` (in env order) and a new one opens at the next episode's first
    /// observation.
    pub fn push(&mut self, t: usize, actions: &[f64], step: &VecStep, closed: &mut Vec<Segment>) {
        let (n, ds, da) = (self.open.len(), self.obs_dim, self.act_dim);
        for e in 0..n {
            let done = step.terminated[e] || step.truncated[e];
            let next = match &step.final_obs[e] {
                Some(f) if done => f.as_slice(),
                _ => &step.obs[e * ds..(e + 1) * ds],
            };
            let seg = &mut self.open[e];
            seg.episode
                .push(&actions[e * da..(e + 1) * da], step.reward[e], next);
            seg.episode.push_reward_inputs(&step.reward_inputs[e]);
            seg.rows.push(t * n + e);
            if done {
                let fresh = Segment {
                    episode: Episode::new(step.task[e], &step.obs[e * ds..(e + 1) * ds], da),
                    rows: Vec::new(),
                };
                let mut seg = std::mem::replace(&mut self.open[e], fresh);
                seg.episode.end = step.info[e].end;
                closed.push(seg);
            }
        }
    }

    /// Closes the collection: every open segment with at least one step goes to `closed`.
    pub fn finish(self, closed: &mut Vec<Segment>) {
        closed.extend(self.open.into_iter().filter(|s| !s.rows.is_empty()));
    }
}

/// `rows` action vectors drawn uniformly within the action bounds, `[rows, act_dim]` row-major.
pub fn random_actions(spec: &EnvSpec, rows: usize, rng: &mut RandomState) -> Vec<f64> {
    (0..rows * spec.act_dim)
        .map(|i| {
            rng.uniform(
                spec.action_low[i % spec.act_dim],
                spec.action_high[i % spec.act_dim],
            )
        })
        .collect()
}

/// Steps `envs` from a reset for `n_steps` with `act` (normalised observations `[n, obs_dim]` to actions
/// `[n, act_dim]`), updating `normalizer` with every observation, and returns the episodes as segments (task
/// reward kept in the segment for the caller to drop).
pub fn collect_segments(
    envs: &mut VecEnv,
    n_steps: usize,
    normalizer: &mut ObsNormalizer,
    mut act: impl FnMut(&[f32]) -> Vec<f64>,
) -> Result<Vec<Segment>, AgentError> {
    let (ds, da) = (envs.spec().obs_dim, envs.spec().act_dim);
    let (mut obs, tasks) = envs.reset()?;
    let mut recorder = Recorder::start(&obs, &tasks, ds, da);
    let mut out = Vec::new();
    for row in obs.chunks(ds) {
        normalizer.update(row);
    }
    for t in 0..n_steps {
        let mut norm = obs.clone();
        for row in norm.chunks_mut(ds) {
            normalizer.normalize(row);
        }
        let norm: Vec<f32> = norm.into_iter().map(|v| v as f32).collect();
        let action = act(&norm);
        let step = envs.step(&action)?;
        recorder.push(t, &action, &step, &mut out);
        for row in step.obs.chunks(ds) {
            normalizer.update(row);
        }
        obs = step.obs;
    }
    recorder.finish(&mut out);
    Ok(out)
}
