//! The matrix kernel and the element functions of the hand-written host engines (the PPO MLP of
//! `bsp_agents::hostnet` today, the DPT's next): `gemm`'s strided products and branch-free `tanh` and `exp`.
/// `c[m, n] (+)= a[m, k] b[k, n]`, `c` row-major; `a` and `b` addressed by (row stride, column stride), so
/// transposed operands cost nothing. Single-threaded (deterministic).
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    m: usize,
    n: usize,
    k: usize,
    c: &mut [f32],
    accumulate: bool,
    a: &[f32],
    (a_rs, a_cs): (usize, usize),
    b: &[f32],
    (b_rs, b_cs): (usize, usize),
) {
    assert!(c.len() >= m * n, "matmul: output too small");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c[..m * n].fill(0.0);
        }
        return;
    }
    assert!(
        a.len() > (m - 1) * a_rs + (k - 1) * a_cs,
        "matmul: lhs too small"
    );
    assert!(
        b.len() > (k - 1) * b_rs + (n - 1) * b_cs,
        "matmul: rhs too small"
    );
    // SAFETY: the asserts above keep every index the kernel reads or writes inside the slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// tanh as a rational function (Eigen's `ptanh` for float: odd degree-13 over even degree-6 polynomial on
/// [-7.9053, 7.9053], saturating outside): branch-free, so loops over it vectorise, where libm's `tanhf` (through
/// `expm1f`) was a third of an SB3-default PPO run's time. Within 5e-7 of the exact value, a few ulps (a test checks).
#[inline]
pub fn tanh(x: f32) -> f32 {
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let mut p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    p = p * x2 + -8.604_672e-11;
    p = p * x2 + 5.122_297e-8;
    p = p * x2 + 1.485_722_4e-5;
    p = p * x2 + 6.372_619_3e-4;
    p = p * x2 + 4.893_524_6e-3;
    let p = x * p;
    let mut q = x2 * 1.198_258_4e-6 + 1.185_347_1e-4;
    q = q * x2 + 2.268_434_6e-3;
    q = q * x2 + 4.893_525_2e-3;
    p / q
}

/// e^x in f32 by range reduction, `x = n ln 2 + r` with |r| <= ln 2 / 2, and a degree-6 Taylor polynomial of
/// e^r (Horner form), scaled by 2^n through the exponent bits: branch-free, so loops over it vectorise, where libm's
/// `expf` does not. Inputs are clamped to [-87.3, 88] (so 2^n stays a normal float: n in [-126, 127]; e^-87.3 ~
/// 1.2e-38, e^88 ~ 1.7e38), so it never returns 0, infinity or NaN for finite input; within 3e-7 relative of the
/// exact value on that range (a test checks). For softmax and SimNorm, whose inputs are shifted by their maximum to <= 0.
#[inline]
pub fn exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.3, 88.0);
    let n = (x * std::f32::consts::LOG2_E).round();
    // r = x - n ln 2 in two steps (Cody-Waite), so the reduction loses no bits.
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    f32::from_bits(((n as i32 + 127) as u32) << 23) * p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rational_tanh_is_within_5e7_of_the_exact_value() {
        let mut worst = 0.0f64;
        for i in -2_000_000..=2_000_000 {
            let x = i as f32 * 5e-6;
            worst = worst.max((tanh(x) as f64 - (x as f64).tanh()).abs());
        }
        for x in [-1e30f32, -50.0, -9.0, 8.0, 20.0, 1e30] {
            worst = worst.max((tanh(x) as f64 - (x as f64).tanh()).abs());
        }
        assert!(worst < 5e-7, "max error {worst}");
        assert_eq!(tanh(0.0), 0.0);
        assert!(tanh(f32::INFINITY) <= 1.0 && tanh(f32::NEG_INFINITY) >= -1.0);
    }

    #[test]
    fn fast_exp_is_within_3e7_relative_of_the_exact_value() {
        let mut worst = 0.0f64;
        let mut x = -87.3f32;
        while x <= 88.0 {
            let exact = (x as f64).exp();
            worst = worst.max(((exp(x) as f64) - exact).abs() / exact);
            x += 1e-3;
        }
        assert!(worst < 3e-7, "max relative error {worst}");
        assert_eq!(exp(0.0), 1.0);
        // Clamped outside the range: finite and positive, never 0, infinity or NaN.
        for x in [-1e30f32, -200.0, 100.0, 1e30] {
            let y = exp(x);
            assert!(y.is_finite() && y > 0.0, "exp({x}) = {y}");
        }
    }

    #[test]
    fn matmul_transposes_by_strides() {
        // a = [[1, 2, 3], [4, 5, 6]] (2x3), b = a^T read from a's buffer by strides: c = a a^T.
        let a = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0];
        let mut c = [0.0f32; 4];
        matmul(2, 2, 3, &mut c, false, &a, (3, 1), &a, (1, 3));
        assert_eq!(c, [14.0, 32.0, 32.0, 77.0]);
        // Accumulating adds to what is there.
        matmul(2, 2, 3, &mut c, true, &a, (3, 1), &a, (1, 3));
        assert_eq!(c, [28.0, 64.0, 64.0, 154.0]);
    }
}
