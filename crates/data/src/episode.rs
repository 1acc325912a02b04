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
    /// Per transition, the [`bsp_env::Task::reward_inputs`] of the state it reached (`[steps, k]` row-major, k
    /// values per step), from which [`bsp_env::TaskId::reward_of`] gives any task of the body's reward; empty
    /// where they were not recorded.
    pub reward_inputs: Vec<f64>,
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
            reward_inputs: Vec::new(),
        }
    }

    /// Appends the reward inputs of the transition just pushed (every transition's, or none at all).
    pub fn push_reward_inputs(&mut self, inputs: &[f64]) {
        self.reward_inputs.extend_from_slice(inputs);
    }

    /// Reward inputs per transition (0 where none were recorded).
    pub fn reward_inputs_width(&self) -> usize {
        if self.steps() == 0 {
            0
        } else {
            self.reward_inputs.len() / self.steps()
        }
    }

    /// The rewards `task` would have given on this episode's transitions, from its reward inputs: the
    /// environment's own rewards for that task on the same states, to the bit (as f64; the episode's own
    /// `rewards` are f32). An error when the episode has none or they belong to another body.
    pub fn relabel(&self, task: bsp_env::TaskId) -> Result<Vec<f64>, DataError> {
        let body = task.body();
        if body != self.task.body() {
            return Err(DataError::Invalid(format!(
                "cannot relabel a {} episode with {task}'s reward: another body",
                self.task.body()
            )));
        }
        let k = self.reward_inputs_width();
        if self.steps() > 0 && (k == 0 || self.reward_inputs.len() != k * self.steps()) {
            return Err(DataError::Invalid(format!(
                "the episode has {} reward input values for {} steps: it was recorded without them (re-record \
                 it with this version of bsp)",
                self.reward_inputs.len(),
                self.steps()
            )));
        }
        if k % body.reward_inputs() != 0 {
            return Err(DataError::Invalid(format!(
                "{k} reward inputs per step is not a multiple of {body}'s {}",
                body.reward_inputs()
            )));
        }
        Ok(self
            .reward_inputs
            .chunks_exact(k.max(1))
            .map(|x| task.reward_of(x))
            .collect())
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
            + self.reward_inputs.capacity() * std::mem::size_of::<f64>()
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
        if !self.reward_inputs.is_empty() && (t == 0 || self.reward_inputs.len() % t != 0) {
            return Err(DataError::Invalid(format!(
                "{} reward input values for {t} steps",
                self.reward_inputs.len()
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
