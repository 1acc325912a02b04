//! The trajectory replay buffer (spec 3.2.2): whole episodes, a capacity counted in transitions with oldest-first
//! eviction, and windows of variable length that never cross an episode boundary.
use crate::episode::Episode;
use crate::record::DataError;
use bsp_core::RandomState;
use std::collections::VecDeque;

/// How window lengths are drawn: `L = ceil(h_max * U^(1/k))`, `U ~ Uniform(0, 1)`, so `P(L <= l) = (l / h_max)^k`
/// and long windows dominate for `k > 1` (spec 3.2.2; k = 4 by default).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WindowLengths {
    /// H_max: the longest window, in (state, action) steps.
    pub h_max: usize,
    /// k: the skew towards long windows (1: uniform in 1..=h_max).
    pub k: f64,
}

impl Default for WindowLengths {
    fn default() -> Self {
        Self { h_max: 32, k: 4.0 }
    }
}

impl WindowLengths {
    pub fn validate(&self) -> Result<(), DataError> {
        if self.h_max == 0 {
            return Err(DataError::Config("window h_max must be at least 1".into()));
        }
        if !(self.k.is_finite() && self.k > 0.0) {
            return Err(DataError::Config(format!(
                "window k must be a positive number, got {}",
                self.k
            )));
        }
        Ok(())
    }

    /// One draw of L in `1..=h_max`.
    pub fn sample(&self, rng: &mut RandomState) -> usize {
        // random_sample is in [0, 1); 1 - u is in (0, 1], so L >= 1 without a special case.
        let u = 1.0 - rng.random_sample();
        ((self.h_max as f64 * u.powf(1.0 / self.k)).ceil() as usize).clamp(1, self.h_max)
    }

    /// The exact `P(L = l)` for `l` in `1..=h_max`.
    pub fn probability(&self, l: usize) -> f64 {
        let h = self.h_max as f64;
        (l as f64 / h).powf(self.k) - ((l - 1) as f64 / h).powf(self.k)
    }
}

/// A window of `len` (state, action) steps starting at `start` in episode `episode` (an index into the buffer at
/// sampling time). `next_obs` of the window, s_{start + len}, always exists.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub episode: usize,
    pub start: usize,
    pub len: usize,
}

pub struct TrajectoryBuffer {
    episodes: VecDeque<Episode>,
    capacity: usize,
    transitions: usize,
    evicted: usize,
}

impl TrajectoryBuffer {
    /// A buffer holding at most `capacity` transitions.
    pub fn new(capacity: usize) -> Self {
        Self {
            episodes: VecDeque::new(),
            capacity,
            transitions: 0,
            evicted: 0,
        }
    }

    /// Stores an episode whole, evicting the oldest episodes until it fits. Empty episodes are ignored.
    pub fn push(&mut self, mut episode: Episode) -> Result<(), DataError> {
        episode.validate()?;
        // Growth slack would otherwise cost up to as much again as the floats themselves.
        episode.obs.shrink_to_fit();
        episode.actions.shrink_to_fit();
        episode.rewards.shrink_to_fit();
        if episode.steps() == 0 {
            return Ok(());
        }
        if episode.steps() > self.capacity {
            return Err(DataError::Invalid(format!(
                "an episode of {} steps does not fit a buffer of {} transitions",
                episode.steps(),
                self.capacity
            )));
        }
        if let Some(first) = self.episodes.front()
            && (first.obs_dim, first.act_dim) != (episode.obs_dim, episode.act_dim)
        {
            return Err(DataError::Invalid(
                "all episodes of a buffer must share observation and action sizes".into(),
            ));
        }
        while self.transitions + episode.steps() > self.capacity {
            let old = self
                .episodes
                .pop_front()
                .expect("non-empty while over capacity");
            self.transitions -= old.steps();
            self.evicted += 1;
        }
        self.transitions += episode.steps();
        self.episodes.push_back(episode);
        Ok(())
    }

    pub fn episodes(&self) -> &VecDeque<Episode> {
        &self.episodes
    }

    /// Transitions stored now.
    pub fn transitions(&self) -> usize {
        self.transitions
    }

    /// Episodes evicted so far.
    pub fn evicted(&self) -> usize {
        self.evicted
    }

    /// Sets the eviction count (a buffer restored from a checkpoint continues its predecessor's count).
    pub fn set_evicted(&mut self, evicted: usize) {
        self.evicted = evicted;
    }

    /// Bytes of stored floats per stored transition.
    pub fn bytes_per_transition(&self) -> f64 {
        self.episodes.iter().map(Episode::bytes).sum::<usize>() as f64
            / self.transitions.max(1) as f64
    }

    /// `n` windows: each length from `lengths` (capped at the longest stored episode), then a start uniform over
    /// all positions of all episodes where a window of that length fits, so no window crosses an episode boundary.
    pub fn sample(&self, n: usize, lengths: WindowLengths, rng: &mut RandomState) -> Vec<Window> {
        let longest = self.episodes.iter().map(Episode::steps).max().unwrap_or(0);
        assert!(longest > 0, "TrajectoryBuffer::sample on an empty buffer");
        (0..n)
            .map(|_| {
                let len = lengths.sample(rng).min(longest);
                // Windows of length len: steps - len + 1 per episode that is long enough.
                let fits = |e: &Episode| {
                    if e.steps() >= len {
                        e.steps() - len + 1
                    } else {
                        0
                    }
                };
                let total: usize = self.episodes.iter().map(fits).sum();
                let mut pick = rng.below(total);
                for (i, e) in self.episodes.iter().enumerate() {
                    let here = fits(e);
                    if pick < here {
                        return Window {
                            episode: i,
                            start: pick,
                            len,
                        };
                    }
                    pick -= here;
                }
                unreachable!("pick < total")
            })
            .collect()
    }
}
