//! Sinusoidal positional encoding (Vaswani et al. 2017), indexed from the end of the sequence.
//!
//! Windows are left-padded, so the newest token is always last; counting positions back from it gives every
//! window, whatever its length, the same encoding for "the newest state", "the action before it", and so on.
use burn::tensor::{Device, Tensor, TensorData};

/// `[tokens, d]`: row i encodes distance `tokens - 1 - i` from the newest token:
/// `PE(p, 2j) = sin(p / 10000^(2j/d))`, `PE(p, 2j+1) = cos(p / 10000^(2j/d))`.
pub fn sinusoidal_from_end(tokens: usize, d: usize, device: &Device) -> Tensor<2> {
    let mut v = vec![0.0f32; tokens * d];
    for (i, row) in v.chunks_exact_mut(d).enumerate() {
        sinusoidal_row(tokens - 1 - i, row);
    }
    Tensor::from_data(TensorData::new(v, [tokens, d]), device)
}

/// The encoding of distance `p` into `row` (its length is the width `d`), as [`sinusoidal_from_end`]'s rows.
pub fn sinusoidal_row(p: usize, row: &mut [f32]) {
    let d = row.len();
    for j in 0..d / 2 {
        let angle = p as f64 / 10000f64.powf(2.0 * j as f64 / d as f64);
        row[2 * j] = angle.sin() as f32;
        row[2 * j + 1] = angle.cos() as f32;
    }
}
