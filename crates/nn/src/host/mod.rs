//! Host engines: forward and backward passes written out by hand on `gemm`, in the layout of llm.c's
//! `train_gpt2.c` (pairs of plain functions, `layernorm_forward` beside `layernorm_backward`, shapes `(B,T,C)` in the
//! comments, buffers the caller allocates once). The kernels here serve the PPO MLP engine (`bsp_agents::ppo_host`)
//! and the DPT host engine (`dpt`, issue 14), whose layers (`linear`, `layernorm`, `softmax`, `attention`) are each
//! checked against burn's autodiff; `adam` is AdamW over a parameter block.
pub mod act;
pub mod adam;
pub mod attention;
pub mod dpt;
pub mod kernels;
pub mod layernorm;
pub mod linear;
pub mod softmax;

/// What the host layers' tests share: burn tensors from host vectors and back, seeded uniform draws, and an
/// element-wise comparison within a tolerance of the reference's scale.
#[cfg(test)]
pub(crate) mod testing {
    use burn::tensor::{Device, Tensor, TensorData};

    pub fn floats<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap()
    }

    /// A tensor of `values` in `shape` that autodiff tracks.
    pub fn leaf<const D: usize>(values: &[f32], shape: [usize; D], device: &Device) -> Tensor<D> {
        Tensor::<D>::from_data(TensorData::new(values.to_vec(), shape), device).require_grad()
    }

    /// `n` draws uniform in [lo, hi).
    pub fn uniform(rng: &mut bsp_core::RandomState, n: usize, lo: f64, hi: f64) -> Vec<f32> {
        (0..n).map(|_| rng.uniform(lo, hi) as f32).collect()
    }

    /// Every `got[i]` within `tol * max(1, max |want|)` of `want[i]`.
    pub fn assert_close(name: &str, got: &[f32], want: &[f32], tol: f32) {
        assert_eq!(got.len(), want.len(), "{name}: length");
        let scale = want.iter().fold(1.0f32, |a, x| a.max(x.abs()));
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= tol * scale,
                "{name}[{i}]: host {g} burn {w} (scale {scale})"
            );
        }
    }
}
