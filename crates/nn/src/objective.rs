//! The masked-reconstruction objective (spec 3.2.1) and the next-state error (spec 3.2.3).
use crate::dpt::{Dpt, DptInput};
use crate::error::NnError;
use burn::tensor::{Bool, Device, Tensor, TensorData};

/// What is masked and how the errors are weighted.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MaskConfig {
    /// Share of each window's valid tokens replaced by the mask token (at least one per window).
    pub ratio: f64,
    /// Weight of the masked state tokens' squared error.
    pub state_weight: f64,
    /// Weight of the masked action tokens' squared error.
    pub action_weight: f64,
}

impl Default for MaskConfig {
    fn default() -> Self {
        Self {
            ratio: 0.3,
            state_weight: 1.0,
            action_weight: 1.0,
        }
    }
}

impl MaskConfig {
    pub fn validate(&self) -> Result<(), NnError> {
        if !(self.ratio > 0.0 && self.ratio <= 1.0) {
            return Err(NnError::Config(format!(
                "mask.ratio must be in (0, 1], got {}",
                self.ratio
            )));
        }
        if !(self.state_weight >= 0.0 && self.action_weight >= 0.0)
            || self.state_weight + self.action_weight == 0.0
        {
            return Err(NnError::Config(
                "mask.state_weight and mask.action_weight must be >= 0 and not both 0".into(),
            ));
        }
        Ok(())
    }
}

/// Token masks for a batch: for each window (`valid[i]` real steps, left-padded to `l`), `ceil(ratio * 2 valid)`
/// of its valid tokens chosen uniformly without replacement by `draw` (a uniform double in [0, 1)).
/// Returns `[B * 2L]` row-major, true = masked.
pub fn sample_token_mask(
    valid: &[usize],
    l: usize,
    ratio: f64,
    mut draw: impl FnMut() -> f64,
) -> Vec<bool> {
    let mut mask = vec![false; valid.len() * 2 * l];
    for (i, &v) in valid.iter().enumerate() {
        let first = 2 * (l - v);
        let mut tokens: Vec<usize> = (first..2 * l).collect();
        let k = ((ratio * tokens.len() as f64).ceil() as usize).clamp(1, tokens.len());
        // Partial Fisher-Yates: the first k entries become a uniform k-subset.
        for j in 0..k {
            let r = j + ((draw() * (tokens.len() - j) as f64) as usize).min(tokens.len() - j - 1);
            tokens.swap(j, r);
            mask[i * 2 * l + tokens[j]] = true;
        }
    }
    mask
}

/// The masked-reconstruction loss of a batch: the mean squared error over masked, valid state tokens times
/// `state_weight` plus the same over action tokens times `action_weight` (each a mean over its masked tokens
/// and their components). `input.mask` must be set.
pub fn masked_reconstruction_loss(model: &Dpt, input: &DptInput, cfg: &MaskConfig) -> Tensor<1> {
    let mask = input
        .mask
        .clone()
        .expect("masked_reconstruction_loss needs input.mask");
    let input = DptInput {
        query_next: false,
        ..input.clone()
    };
    let h = model.backbone.forward(&input);
    let (pred_s, pred_a) = model.recon.forward(h);
    let [b, l, _] = input.states.dims();
    let pairs: Tensor<3, Bool> = mask.reshape([b, l, 2]);
    let valid = input.pad.clone().bool_not();
    let masked_s = pairs
        .clone()
        .narrow(2, 0, 1)
        .reshape([b, l])
        .bool_and(valid.clone())
        .float();
    let masked_a = pairs
        .narrow(2, 1, 1)
        .reshape([b, l])
        .bool_and(valid)
        .float();
    let err = |pred: Tensor<3>, truth: Tensor<3>, m: Tensor<2>| -> Tensor<1> {
        let per_token: Tensor<2> = (pred - truth).powi_scalar(2).mean_dim(2).reshape([b, l]);
        (per_token * m.clone()).sum() / m.sum().clamp_min(1.0)
    };
    err(pred_s, input.states.clone(), masked_s) * cfg.state_weight
        + err(pred_a, input.actions.clone(), masked_a) * cfg.action_weight
}

/// `[B]`: squared error `||DPT(window)_{s_{t+1}} - s_{t+1}||^2` of the next-state query for each window, the
/// intrinsic reward of spec 3.2.3. `next_states: [B, obs_dim]`.
pub fn next_state_error(model: &Dpt, input: &DptInput, next_states: Tensor<2>) -> Tensor<1> {
    let pred = next_state_prediction(model, input);
    let b = pred.dims()[0];
    (pred - next_states).powi_scalar(2).sum_dim(1).reshape([b])
}

/// `[B, obs_dim]`: the next-state query's prediction of s_{t+1} for each window (in the DPT's normalised units);
/// with `next_state_residual` the query's output plus the window's newest state as given in `input.states`.
pub fn next_state_prediction(model: &Dpt, input: &DptInput) -> Tensor<2> {
    let input = DptInput {
        query_next: true,
        ..input.clone()
    };
    let h = model.backbone.forward(&input);
    let [b, t, d] = h.dims();
    let out = model
        .recon
        .next_state(h.narrow(1, t - 1, 1).reshape([b, d]));
    if model.recon.residual {
        let [_, l, ds] = input.states.dims();
        out + input.states.narrow(1, l - 1, 1).reshape([b, ds])
    } else {
        out
    }
}

/// A `[rows, cols]` bool tensor from row-major values.
pub fn bool_tensor(
    values: Vec<bool>,
    rows: usize,
    cols: usize,
    device: &Device,
) -> Tensor<2, Bool> {
    Tensor::from_data(TensorData::new(values, [rows, cols]), device)
}
