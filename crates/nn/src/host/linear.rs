//! The affine layer `out = inp W + b` (burn's `Linear` layout: `W` is `[d_in, d_out]` row-major), forward and
//! backward on [`matmul`].
use super::kernels::matmul;

/// `inp: [rows, d_in]`, `weight: [d_in, d_out]`, `bias: [d_out]` -> `out: [rows, d_out]`.
pub fn linear_forward(out: &mut [f32], inp: &[f32], weight: &[f32], bias: &[f32], d_in: usize) {
    let d_out = bias.len();
    let rows = inp.len() / d_in;
    assert!(inp.len() == rows * d_in && weight.len() == d_in * d_out && out.len() == rows * d_out);
    for row in out.chunks_exact_mut(d_out) {
        row.copy_from_slice(bias);
    }
    matmul(
        rows,
        d_out,
        d_in,
        out,
        true,
        inp,
        (d_in, 1),
        weight,
        (d_out, 1),
    );
}

/// Adds the gradients of a loss with `dout = dL/d out` (`[rows, d_out]`) to `dweight` (`inp^T dout`) and `dbias`
/// (the column sums of `dout`), and writes `dinp = dout W^T` when asked (None for a layer whose input needs none),
/// or adds it to `dinp` when `accumulate` (a tensor that feeds several layers, such as the normalised input of
/// attention's query, key and value).
#[allow(clippy::too_many_arguments)]
pub fn linear_backward(
    dinp: Option<&mut [f32]>,
    accumulate: bool,
    dweight: &mut [f32],
    dbias: &mut [f32],
    dout: &[f32],
    inp: &[f32],
    weight: &[f32],
    d_in: usize,
) {
    let d_out = dbias.len();
    let rows = inp.len() / d_in;
    assert!(dout.len() == rows * d_out && dweight.len() == d_in * d_out);
    // dW = inp^T dout: [d_in, rows] x [rows, d_out].
    matmul(
        d_in,
        d_out,
        rows,
        dweight,
        true,
        inp,
        (1, d_in),
        dout,
        (d_out, 1),
    );
    for row in dout.chunks_exact(d_out) {
        for (g, d) in dbias.iter_mut().zip(row) {
            *g += d;
        }
    }
    if let Some(dinp) = dinp {
        // d inp = dout W^T: [rows, d_out] x [d_out, d_in].
        matmul(
            rows,
            d_in,
            d_out,
            dinp,
            accumulate,
            dout,
            (d_out, 1),
            weight,
            (1, d_out),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::host::testing::{assert_close, floats, leaf, uniform};
    use burn::module::Param;
    use burn::nn::LinearConfig;
    use burn::tensor::Device;

    #[test]
    fn linear_forward_and_backward_match_burn_autodiff() {
        let device = Device::flex().autodiff();
        let (rows, d_in, d_out) = (9, 13, 6);
        let mut rng = bsp_core::RandomState::new(2);
        let inp = uniform(&mut rng, rows * d_in, -1.0, 1.0);
        let weight = uniform(&mut rng, d_in * d_out, -1.0, 1.0);
        let bias = uniform(&mut rng, d_out, -1.0, 1.0);
        let dout = uniform(&mut rng, rows * d_out, -1.0, 1.0);
        let mut lin = LinearConfig::new(d_in, d_out).init(&device);
        lin.weight = Param::from_tensor(leaf(&weight, [d_in, d_out], &device));
        lin.bias = Some(Param::from_tensor(leaf(&bias, [d_out], &device)));
        let x = leaf(&inp, [rows, d_in], &device);
        let y = lin.forward(x.clone());
        let grads = (y.clone() * leaf(&dout, [rows, d_out], &device))
            .sum()
            .backward();
        let mut out = vec![0.0; rows * d_out];
        linear_forward(&mut out, &inp, &weight, &bias, d_in);
        let (mut dinp, mut dw, mut db) = (
            vec![0.0; rows * d_in],
            vec![0.0; d_in * d_out],
            vec![0.0; d_out],
        );
        linear_backward(
            Some(&mut dinp),
            false,
            &mut dw,
            &mut db,
            &dout,
            &inp,
            &weight,
            d_in,
        );
        let bias_grad = lin.bias.as_ref().unwrap().val().grad(&grads).unwrap();
        assert_close("out", &out, &floats(y), 1e-5);
        assert_close("dinp", &dinp, &floats(x.grad(&grads).unwrap()), 1e-5);
        assert_close(
            "dweight",
            &dw,
            &floats(lin.weight.val().grad(&grads).unwrap()),
            1e-5,
        );
        assert_close("dbias", &db, &floats(bias_grad), 1e-5);
    }
}
