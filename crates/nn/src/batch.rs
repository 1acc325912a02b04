//! Turning sampled windows into model input: left-padded to the longest window of the batch, observations
//! normalised with the run's Welford statistics (spec 4.1), and each window's next state for the query.
use crate::dpt::DptInput;
use crate::objective::bool_tensor;
use bsp_core::ObsNormalizer;
use bsp_data::{TrajectoryBuffer, Window};
use burn::tensor::{Device, Tensor, TensorData};

/// A batch of windows on the host, `[B, L, ...]` row-major, padding first.
#[derive(Clone, Debug, PartialEq)]
pub struct WindowBatch {
    pub batch: usize,
    /// L: the longest window of the batch.
    pub len: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub states: Vec<f32>,
    pub actions: Vec<f32>,
    /// `[B, L]`, true for padding.
    pub pad: Vec<bool>,
    /// `[B, obs_dim]`: s_{start + len} of each window.
    pub next_states: Vec<f32>,
    /// Real steps per window.
    pub valid: Vec<usize>,
}

impl WindowBatch {
    pub fn gather(
        buffer: &TrajectoryBuffer,
        windows: &[Window],
        normalizer: Option<&ObsNormalizer>,
    ) -> Self {
        let first = &buffer.episodes()[windows[0].episode];
        let (ds, da) = (first.obs_dim, first.act_dim);
        let b = windows.len();
        let l = windows.iter().map(|w| w.len).max().unwrap_or(1);
        let mut out = WindowBatch {
            batch: b,
            len: l,
            obs_dim: ds,
            act_dim: da,
            states: vec![0.0; b * l * ds],
            actions: vec![0.0; b * l * da],
            pad: vec![true; b * l],
            next_states: vec![0.0; b * ds],
            valid: windows.iter().map(|w| w.len).collect(),
        };
        let mut scratch = vec![0.0f64; ds];
        let mut norm = |src: &[f32], dst: &mut [f32]| match normalizer {
            Some(n) => {
                scratch
                    .iter_mut()
                    .zip(src)
                    .for_each(|(d, &s)| *d = s as f64);
                n.normalize(&mut scratch);
                dst.iter_mut()
                    .zip(&scratch)
                    .for_each(|(d, &s)| *d = s as f32);
            }
            None => dst.copy_from_slice(src),
        };
        for (i, w) in windows.iter().enumerate() {
            let e = &buffer.episodes()[w.episode];
            let offset = l - w.len;
            for k in 0..w.len {
                let row = i * l + offset + k;
                norm(
                    e.obs_at(w.start + k),
                    &mut out.states[row * ds..(row + 1) * ds],
                );
                out.actions[row * da..(row + 1) * da].copy_from_slice(e.action_at(w.start + k));
                out.pad[row] = false;
            }
            norm(
                e.obs_at(w.start + w.len),
                &mut out.next_states[i * ds..(i + 1) * ds],
            );
        }
        out
    }

    /// The model input, with an optional `[B * 2L]` token mask.
    pub fn input(&self, mask: Option<Vec<bool>>, query_next: bool, device: &Device) -> DptInput {
        let (b, l) = (self.batch, self.len);
        DptInput {
            states: Tensor::from_data(
                TensorData::new(self.states.clone(), [b, l, self.obs_dim]),
                device,
            ),
            actions: Tensor::from_data(
                TensorData::new(self.actions.clone(), [b, l, self.act_dim]),
                device,
            ),
            pad: bool_tensor(self.pad.clone(), b, l, device),
            mask: mask.map(|m| bool_tensor(m, b, 2 * l, device)),
            query_next,
        }
    }

    pub fn next_states(&self, device: &Device) -> Tensor<2> {
        Tensor::from_data(
            TensorData::new(self.next_states.clone(), [self.batch, self.obs_dim]),
            device,
        )
    }
}
