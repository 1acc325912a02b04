//! The replay buffer.
use super::*;

/// Transitions in insertion order, overwritten oldest first once full. Observations are stored raw (normalised
/// when sampled), actions in the policy's [-1, 1] space.
#[derive(Clone, Debug, Default)]
pub struct Replay {
    pub cap: usize,
    /// Next slot to write.
    pub pos: usize,
    pub len: usize,
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    /// 1 where the episode terminated (no bootstrap); a time-limit truncation is 0.
    pub terminal: Vec<f32>,
    pub feat: Vec<f32>,
    pub next_feat: Vec<f32>,
    /// With [`Replay::linked`] (the body model's windows need each transition's history): how many slots back
    /// the same episode's previous transition was written, 0 at an episode's first (f32, exact for these counts).
    pub gap: Vec<f32>,
    pub linked: bool,
    dims: (usize, usize, usize),
}

impl Replay {
    pub fn new(cap: usize, obs_dim: usize, act_dim: usize, feat_dim: usize) -> Self {
        Self {
            cap,
            dims: (obs_dim, act_dim, feat_dim),
            ..Default::default()
        }
    }

    /// A buffer that also keeps each transition's link to its episode's previous one ([`Replay::prev`]).
    pub fn linked(cap: usize, obs_dim: usize, act_dim: usize, feat_dim: usize) -> Self {
        Self {
            linked: true,
            ..Self::new(cap, obs_dim, act_dim, feat_dim)
        }
    }

    /// The slot of the transition before slot `i` in its episode, None at the episode's first or where it has been
    /// overwritten.
    pub fn prev(&self, i: usize) -> Option<usize> {
        let gap = *self.gap.get(i)? as usize;
        // Slots age in writing order: the newest is pos - 1.
        let age = (self.pos + self.cap - 1 - i) % self.cap;
        (gap > 0 && age + gap < self.len).then(|| (i + self.cap - gap) % self.cap)
    }

    fn put(v: &mut Vec<f32>, at: usize, width: usize, x: &[f32]) {
        debug_assert_eq!(x.len(), width);
        if v.len() < (at + 1) * width {
            v.extend_from_slice(x);
        } else {
            v[at * width..(at + 1) * width].copy_from_slice(x);
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        terminal: bool,
        next_obs: &[f32],
        feat: &[f32],
        next_feat: &[f32],
        gap: usize,
    ) {
        let (ds, da, f) = self.dims;
        let i = self.pos;
        if self.linked {
            Self::put(&mut self.gap, i, 1, &[gap as f32]);
        }
        Self::put(&mut self.obs, i, ds, obs);
        Self::put(&mut self.next_obs, i, ds, next_obs);
        Self::put(&mut self.actions, i, da, action);
        Self::put(&mut self.rewards, i, 1, &[reward]);
        Self::put(&mut self.terminal, i, 1, &[f32::from(u8::from(terminal))]);
        Self::put(&mut self.feat, i, f, feat);
        Self::put(&mut self.next_feat, i, f, next_feat);
        self.pos = (self.pos + 1) % self.cap;
        self.len = (self.len + 1).min(self.cap);
    }

    /// `n` indices uniform over the stored transitions, with replacement (SB3's `randint`).
    pub fn sample(&self, n: usize, rng: &mut RandomState) -> Vec<usize> {
        (0..n).map(|_| rng.below(self.len)).collect()
    }

    /// The arrays as named tensors, for a checkpoint.
    pub(super) fn tensors(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        let (ds, da, f) = self.dims;
        let n = self.obs.len() / ds.max(1);
        let mut t: Vec<(String, Vec<usize>, &[f32])> = vec![
            ("obs".into(), vec![n, ds], &self.obs),
            ("next_obs".into(), vec![n, ds], &self.next_obs),
            ("actions".into(), vec![n, da], &self.actions),
            ("rewards".into(), vec![n], &self.rewards),
            ("terminal".into(), vec![n], &self.terminal),
        ];
        if f > 0 {
            t.push(("feat".into(), vec![n, f], &self.feat));
            t.push(("next_feat".into(), vec![n, f], &self.next_feat));
        }
        if self.linked {
            t.push(("gap".into(), vec![n], &self.gap));
        }
        t
    }

    pub(super) fn expect(&self, n: usize) -> Vec<(String, Vec<usize>)> {
        let (ds, da, f) = self.dims;
        let mut t = vec![
            ("obs".to_string(), vec![n, ds]),
            ("next_obs".into(), vec![n, ds]),
            ("actions".into(), vec![n, da]),
            ("rewards".into(), vec![n]),
            ("terminal".into(), vec![n]),
        ];
        if f > 0 {
            t.push(("feat".into(), vec![n, f]));
            t.push(("next_feat".into(), vec![n, f]));
        }
        if self.linked {
            t.push(("gap".into(), vec![n]));
        }
        t
    }
}
