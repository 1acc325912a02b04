//! One episode, stored as flat `f32` arrays: memory per transition is its floats and nothing else.
use crate::record::DataError;
use bsp_env::{EndReason, TaskId};

#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub task: TaskId,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `steps + 1` observations, `[steps + 1, obs_dim]` row-major: s_0 ... s_T.
    pub obs: Vec<f32>,
    /// `steps` actions, `[steps, act_dim]`: a_t was taken in s_t.
    pub actions: Vec<f32>,
    /// `steps` environment rewards r_t (kept for diagnostics and baselines; stage 1 never reads them).
    pub rewards: Vec<f32>,
    /// Why it ended; `None` when the recording stopped mid-episode.
    pub end: Option<EndReason>,
}

impl Episode {
    /// An episode that starts in `first_obs`; extend it with [`Episode::push`].
    pub fn new(task: TaskId, first_obs: &[f64], act_dim: usize) -> Self {
        Self {
            task,
            obs_dim: first_obs.len(),
            act_dim,
            obs: first_obs.iter().map(|&x| x as f32).collect(),
            actions: Vec::new(),
            rewards: Vec::new(),
            end: None,
        }
    }

    /// Appends one transition: `action` taken, `reward` received, `next_obs` reached.
    pub fn push(&mut self, action: &[f64], reward: f64, next_obs: &[f64]) {
        assert_eq!(
            action.len(),
            self.act_dim,
            "Episode::push: action of the wrong size"
        );
        assert_eq!(
            next_obs.len(),
            self.obs_dim,
            "Episode::push: observation of the wrong size"
        );
        self.actions.extend(action.iter().map(|&x| x as f32));
        self.rewards.push(reward as f32);
        self.obs.extend(next_obs.iter().map(|&x| x as f32));
    }

    /// Number of transitions (actions taken).
    pub fn steps(&self) -> usize {
        self.rewards.len()
    }

    pub fn obs_at(&self, t: usize) -> &[f32] {
        &self.obs[t * self.obs_dim..(t + 1) * self.obs_dim]
    }

    pub fn action_at(&self, t: usize) -> &[f32] {
        &self.actions[t * self.act_dim..(t + 1) * self.act_dim]
    }

    /// Bytes of the stored floats.
    pub fn bytes(&self) -> usize {
        (self.obs.capacity() + self.actions.capacity() + self.rewards.capacity())
            * std::mem::size_of::<f32>()
    }

    /// Checks the arrays agree with each other.
    pub fn validate(&self) -> Result<(), DataError> {
        let t = self.rewards.len();
        if self.actions.len() != t * self.act_dim {
            return Err(DataError::Invalid(format!(
                "{} action values for {t} steps of {} dims",
                self.actions.len(),
                self.act_dim
            )));
        }
        if self.obs.len() != (t + 1) * self.obs_dim {
            return Err(DataError::Invalid(format!(
                "{} observation values for {} states of {} dims",
                self.obs.len(),
                t + 1,
                self.obs_dim
            )));
        }
        Ok(())
    }
}
