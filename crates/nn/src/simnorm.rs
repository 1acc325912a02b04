//! SimNorm (spec 4.4, from TD-MPC2): split the last dimension into groups of `group` values and apply a softmax
//! within each group, so every latent is a concatenation of points on simplices.
use burn::tensor::Tensor;
use burn::tensor::activation::softmax;

/// `x: [batch, seq, d]` with `d` a multiple of `group` -> the same shape, each group summing to 1.
pub fn simnorm(x: Tensor<3>, group: usize) -> Tensor<3> {
    let [b, t, d] = x.dims();
    debug_assert_eq!(
        d % group,
        0,
        "SimNorm: width {d} is not a multiple of the group size {group}"
    );
    softmax(x.reshape([b, t, d / group, group]), 3).reshape([b, t, d])
}
