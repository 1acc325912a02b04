//! TD-MPC2's replay (`common/buffer.py`): whole episodes, added when they end, sampled as sub-trajectories of
//! `horizon + 1` observations (`horizon` actions and rewards) that never cross an episode's end; every valid start
//! equally likely. The oldest episodes go once `capacity` transitions are exceeded.
use bsp_core::RandomState;
use std::collections::VecDeque;

/// One episode: `len + 1` observations, `len` actions (policy space, [-1, 1]) and rewards.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Episode {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// A batch of sub-trajectories, time-major: `obs` `[H + 1, B, ds]`, `actions` `[H, B, da]`, `rewards` `[H, B]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Slices {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
}

#[derive(Clone, Debug, Default)]
pub struct EpisodeBuffer {
    pub episodes: VecDeque<Episode>,
    pub capacity: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    transitions: usize,
}

impl EpisodeBuffer {
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            capacity,
            obs_dim,
            act_dim,
            ..Default::default()
        }
    }

    pub fn transitions(&self) -> usize {
        self.transitions
    }

    pub fn add(&mut self, ep: Episode) {
        assert!(
            ep.obs.len() == (ep.len() + 1) * self.obs_dim
                && ep.actions.len() == ep.len() * self.act_dim,
            "episode shapes"
        );
        self.transitions += ep.len();
        self.episodes.push_back(ep);
        while self.transitions > self.capacity && self.episodes.len() > 1 {
            let old = self.episodes.pop_front().expect("an episode");
            self.transitions -= old.len();
        }
    }

    /// Valid starts of a sub-trajectory of `horizon` steps in each episode.
    fn starts(&self, horizon: usize) -> impl Iterator<Item = usize> + '_ {
        self.episodes
            .iter()
            .map(move |e| (e.len() + 1).saturating_sub(horizon))
    }

    /// Whether a batch of `horizon` steps can be drawn.
    pub fn can_sample(&self, horizon: usize) -> bool {
        self.starts(horizon).sum::<usize>() > 0
    }

    /// `batch` sub-trajectories of `horizon` steps, starts uniform over every valid one.
    pub fn sample(&self, batch: usize, horizon: usize, rng: &mut RandomState) -> Slices {
        let (ds, da) = (self.obs_dim, self.act_dim);
        let counts: Vec<usize> = self.starts(horizon).collect();
        let total: usize = counts.iter().sum();
        assert!(
            total > 0,
            "the replay holds no sub-trajectory of {horizon} steps"
        );
        let mut s = Slices {
            obs: vec![0.0; (horizon + 1) * batch * ds],
            actions: vec![0.0; horizon * batch * da],
            rewards: vec![0.0; horizon * batch],
        };
        for b in 0..batch {
            let mut i = rng.below(total);
            let mut e = 0;
            while i >= counts[e] {
                i -= counts[e];
                e += 1;
            }
            let ep = &self.episodes[e];
            for t in 0..=horizon {
                let o = &ep.obs[(i + t) * ds..(i + t + 1) * ds];
                s.obs[(t * batch + b) * ds..(t * batch + b + 1) * ds].copy_from_slice(o);
                if t < horizon {
                    let a = &ep.actions[(i + t) * da..(i + t + 1) * da];
                    s.actions[(t * batch + b) * da..(t * batch + b + 1) * da].copy_from_slice(a);
                    s.rewards[t * batch + b] = ep.rewards[i + t];
                }
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(len: usize, base: f32) -> Episode {
        Episode {
            obs: (0..=len).map(|t| base + t as f32).collect(),
            actions: (0..len).map(|t| base + t as f32 + 0.5).collect(),
            rewards: (0..len).map(|t| -(base + t as f32)).collect(),
        }
    }

    #[test]
    fn slices_stay_inside_one_episode_and_are_aligned() {
        let mut b = EpisodeBuffer::new(100, 1, 1);
        b.add(episode(5, 0.0));
        b.add(episode(4, 100.0));
        let s = b.sample(64, 3, &mut RandomState::new(2));
        for k in 0..64 {
            let o0 = s.obs[k];
            for t in 0..=3 {
                assert_eq!(s.obs[t * 64 + k], o0 + t as f32, "consecutive observations");
            }
            for t in 0..3 {
                assert_eq!(
                    s.actions[t * 64 + k],
                    o0 + t as f32 + 0.5,
                    "the action taken at obs t"
                );
                assert_eq!(s.rewards[t * 64 + k], -(o0 + t as f32));
            }
            assert!(
                o0 <= 2.0 || (100.0..=101.0).contains(&o0),
                "start {o0} leaves room for 3 steps"
            );
        }
    }

    #[test]
    fn sampling_is_seeded_and_old_episodes_are_dropped_past_capacity() {
        let mut b = EpisodeBuffer::new(10, 1, 1);
        for k in 0..4 {
            b.add(episode(4, 10.0 * k as f32));
        }
        assert_eq!(b.episodes.len(), 2);
        assert_eq!(b.transitions(), 8);
        let x = b.sample(16, 2, &mut RandomState::new(9));
        assert_eq!(x, b.sample(16, 2, &mut RandomState::new(9)));
        assert!(x.obs.iter().all(|&o| o >= 20.0));
    }
}
