//! Action repeat: each action is applied `repeat` times, rewards summed, stopping early if the episode ends.
use crate::control::{Env, EnvSnapshot, EnvSpec, Reset, Transition};
use crate::error::EnvError;

pub struct ActionRepeat<E: Env> {
    env: E,
    repeat: usize,
    /// The inner spec with the control timestep and time limit counted in repeated steps.
    spec: EnvSpec,
}

impl<E: Env> ActionRepeat<E> {
    pub fn new(env: E, repeat: usize) -> Result<Self, EnvError> {
        if repeat == 0 {
            return Err(EnvError::Config(
                "env.action_repeat must be at least 1".into(),
            ));
        }
        let mut spec = env.spec().clone();
        spec.control_timestep *= repeat as f64;
        spec.time_limit = spec.time_limit.div_ceil(repeat);
        Ok(Self { env, repeat, spec })
    }
}

impl<E: Env> Env for ActionRepeat<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: Option<u32>) -> Result<Reset, EnvError> {
        self.env.reset(seed)
    }
    fn step(&mut self, action: &[f64]) -> Result<Transition, EnvError> {
        let mut t = self.env.step(action)?;
        for _ in 1..self.repeat {
            if t.done() {
                break;
            }
            let mut next = self.env.step(action)?;
            let mut inputs = std::mem::take(&mut t.reward_inputs);
            inputs.append(&mut next.reward_inputs);
            t = Transition {
                reward: t.reward + next.reward,
                reward_inputs: inputs,
                ..next
            };
        }
        Ok(t)
    }
    fn snapshot(&self) -> Result<EnvSnapshot, EnvError> {
        self.env.snapshot()
    }
    fn restore(&mut self, s: &EnvSnapshot) -> Result<(), EnvError> {
        self.env.restore(s)
    }
}
