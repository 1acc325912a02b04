//! The reward as a state feature (`env.reward_in_obs`, the full-observation ablation of spec 6.4a): each
//! observation gets one more component, the reward of the step that led to it (0 at a reset). A DPT pretrained on
//! these states sees the task reward as part of the dynamics it predicts; everything downstream (normaliser,
//! windows, actors) reads the wider state unchanged. Stateless: the appended value comes with each transition, so
//! a snapshot is the inner environment's.
use crate::control::{Env, EnvSnapshot, EnvSpec, Reset, Transition};
use crate::error::EnvError;

pub struct RewardInObs<E: Env> {
    env: E,
    spec: EnvSpec,
}

impl<E: Env> RewardInObs<E> {
    pub fn new(env: E) -> Self {
        let mut spec = env.spec().clone();
        spec.obs_parts.push(("reward", 1));
        spec.obs_dim += 1;
        Self { env, spec }
    }
}

impl<E: Env> Env for RewardInObs<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: Option<u32>) -> Result<Reset, EnvError> {
        let mut r = self.env.reset(seed)?;
        r.obs.push(0.0);
        Ok(r)
    }
    fn step(&mut self, action: &[f64]) -> Result<Transition, EnvError> {
        let mut t = self.env.step(action)?;
        t.obs.push(t.reward);
        Ok(t)
    }
    fn snapshot(&self) -> Result<EnvSnapshot, EnvError> {
        self.env.snapshot()
    }
    fn restore(&mut self, s: &EnvSnapshot) -> Result<(), EnvError> {
        self.env.restore(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::ControlEnv;
    use crate::task::TaskId;

    #[test]
    fn the_last_component_is_the_reward_of_the_step_that_led_there() {
        let task: TaskId = "walker-stand".parse().unwrap();
        let mut plain = ControlEnv::new(task, 3).unwrap();
        let mut wide = RewardInObs::new(ControlEnv::new(task, 3).unwrap());
        let ds = plain.spec().obs_dim;
        assert_eq!(wide.spec().obs_dim, ds + 1);
        assert_eq!(wide.spec().obs_parts.last(), Some(&("reward", 1)));
        let (a, b) = (plain.reset(Some(3)).unwrap(), wide.reset(Some(3)).unwrap());
        assert_eq!(&b.obs[..ds], &a.obs[..]);
        assert_eq!(b.obs[ds], 0.0);
        let act = vec![0.3; plain.spec().act_dim];
        for _ in 0..5 {
            let (x, y) = (plain.step(&act).unwrap(), wide.step(&act).unwrap());
            assert_eq!(&y.obs[..ds], &x.obs[..]);
            assert_eq!(y.obs[ds], x.reward);
            assert_eq!(y.reward, x.reward);
            assert!(x.reward > 0.0);
        }
    }
}
