//! Per-environment history for the DPT actor: the last `H - 1` (state, action) pairs of the current episode plus
//! the current state, as a left-padded window whose final action token is masked (the action being chosen).
use bsp_nn::DptInput;
use bsp_nn::objective::bool_tensor;
use burn::tensor::{Device, Tensor, TensorData};
use std::collections::VecDeque;

pub struct History {
    pub horizon: usize,
    obs_dim: usize,
    act_dim: usize,
    pairs: Vec<VecDeque<(Vec<f32>, Vec<f32>)>>,
}

impl History {
    pub fn new(n_envs: usize, horizon: usize, obs_dim: usize, act_dim: usize) -> Self {
        assert!(horizon >= 1, "history horizon must be at least 1");
        Self {
            horizon,
            obs_dim,
            act_dim,
            pairs: vec![VecDeque::with_capacity(horizon); n_envs],
        }
    }

    /// Records that env `e` took `action` in `state`.
    pub fn push(&mut self, e: usize, state: &[f32], action: &[f32]) {
        let q = &mut self.pairs[e];
        if self.horizon == 1 {
            return;
        }
        if q.len() == self.horizon - 1 {
            q.pop_front();
        }
        q.push_back((state.to_vec(), action.to_vec()));
    }

    /// Every env's (state, action) pairs, oldest first (for a checkpoint).
    pub fn pairs(&self) -> Vec<Vec<(Vec<f32>, Vec<f32>)>> {
        self.pairs
            .iter()
            .map(|q| q.iter().cloned().collect())
            .collect()
    }

    /// Puts back [`History::pairs`], checking their counts and sizes.
    pub fn set_pairs(&mut self, pairs: Vec<Vec<(Vec<f32>, Vec<f32>)>>) -> Result<(), String> {
        if pairs.len() != self.pairs.len() {
            return Err(format!("history of {} envs", pairs.len()));
        }
        for q in &pairs {
            if q.len() >= self.horizon.max(1)
                || q.iter()
                    .any(|(s, a)| s.len() != self.obs_dim || a.len() != self.act_dim)
            {
                return Err("history windows".into());
            }
        }
        self.pairs = pairs.into_iter().map(VecDeque::from).collect();
        Ok(())
    }

    /// Forgets env `e`'s history (its episode ended).
    pub fn reset(&mut self, e: usize) {
        self.pairs[e].clear();
    }

    /// Appends env `e`'s window ending in `current` to `out`.
    pub fn write(&self, e: usize, current: &[f32], out: &mut WindowBatchHost) {
        let (h, ds, da) = (self.horizon, self.obs_dim, self.act_dim);
        let q = &self.pairs[e];
        let offset = h - 1 - q.len();
        out.states.extend(std::iter::repeat_n(0.0, offset * ds));
        out.actions.extend(std::iter::repeat_n(0.0, offset * da));
        out.pad.extend(std::iter::repeat_n(true, offset));
        for (s, a) in q {
            out.states.extend_from_slice(s);
            out.actions.extend_from_slice(a);
        }
        out.states.extend_from_slice(current);
        out.actions.extend(std::iter::repeat_n(0.0, da));
        out.pad.extend(std::iter::repeat_n(false, q.len() + 1));
        out.batch += 1;
    }
}

/// Windows of a fixed horizon on the host, `[B, H, ...]` row-major.
#[derive(Clone, Debug, Default)]
pub struct WindowBatchHost {
    pub batch: usize,
    pub horizon: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub states: Vec<f32>,
    pub actions: Vec<f32>,
    pub pad: Vec<bool>,
}

impl WindowBatchHost {
    pub fn new(horizon: usize, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            horizon,
            obs_dim,
            act_dim,
            ..Default::default()
        }
    }

    /// Appends window `i` of `other`.
    pub fn push_from(&mut self, other: &WindowBatchHost, i: usize) {
        let (h, ds, da) = (self.horizon, self.obs_dim, self.act_dim);
        self.states
            .extend_from_slice(&other.states[i * h * ds..(i + 1) * h * ds]);
        self.actions
            .extend_from_slice(&other.actions[i * h * da..(i + 1) * h * da]);
        self.pad.extend_from_slice(&other.pad[i * h..(i + 1) * h]);
        self.batch += 1;
    }

    /// Real (unpadded) steps of each window.
    pub fn valid(&self) -> Vec<usize> {
        self.pad
            .chunks_exact(self.horizon)
            .map(|p| p.iter().filter(|&&x| !x).count())
            .collect()
    }

    /// `[B * 2H]`: each window's newest action token (the one not yet chosen) masked, nothing else.
    pub fn newest_action_mask(&self) -> Vec<bool> {
        let h = self.horizon;
        (0..self.batch)
            .flat_map(|_| (0..2 * h).map(move |t| t == 2 * h - 1))
            .collect()
    }

    /// The model input: the last action token of every window masked, no next-state query.
    pub fn input(&self, device: &Device) -> DptInput {
        let (b, h) = (self.batch, self.horizon);
        let mask = self.newest_action_mask();
        DptInput {
            states: Tensor::from_data(
                TensorData::new(self.states.clone(), [b, h, self.obs_dim]),
                device,
            ),
            actions: Tensor::from_data(
                TensorData::new(self.actions.clone(), [b, h, self.act_dim]),
                device,
            ),
            pad: bool_tensor(self.pad.clone(), b, h, device),
            mask: Some(bool_tensor(mask, b, 2 * h, device)),
            query_next: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_are_left_padded_end_in_the_current_state_and_reset_with_the_episode() {
        let mut h = History::new(2, 3, 1, 1);
        h.push(0, &[1.0], &[10.0]);
        h.push(0, &[2.0], &[20.0]);
        h.push(0, &[3.0], &[30.0]);
        h.push(1, &[7.0], &[70.0]);
        let mut out = WindowBatchHost::new(3, 1, 1);
        h.write(0, &[4.0], &mut out);
        h.write(1, &[8.0], &mut out);
        h.reset(0);
        h.write(0, &[5.0], &mut out);
        assert_eq!(out.batch, 3);
        assert_eq!(
            out.states,
            vec![2.0, 3.0, 4.0, 0.0, 7.0, 8.0, 0.0, 0.0, 5.0]
        );
        assert_eq!(
            out.actions,
            vec![20.0, 30.0, 0.0, 0.0, 70.0, 0.0, 0.0, 0.0, 0.0]
        );
        assert_eq!(
            out.pad,
            vec![false, false, false, true, false, false, true, true, false]
        );
    }
}
