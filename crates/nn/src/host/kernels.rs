//! The matrix kernel and the element functions of the hand-written host engines (the PPO MLP of
//! `bsp_agents::ppo_host` today, the DPT's next): `gemm`'s strided products and branch-free `tanh` and `exp`.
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
    a_strides: (usize, usize),
    b: &[f32],
    b_strides: (usize, usize),
) {
    matmul_strided(m, n, k, c, n, accumulate, 1.0, a, a_strides, b, b_strides)
}

/// `c[m, n] (+)= scale * a[m, k] b[k, n]` with `c`'s rows `c_rs` apart (a block of a wider matrix, such as one
/// attention head's columns), `a` and `b` as in [`matmul`].
#[allow(clippy::too_many_arguments)]
pub fn matmul_strided(
    m: usize,
    n: usize,
    k: usize,
    c: &mut [f32],
    c_rs: usize,
    accumulate: bool,
    scale: f32,
    a: &[f32],
    (a_rs, a_cs): (usize, usize),
    b: &[f32],
    (b_rs, b_cs): (usize, usize),
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        c_rs >= n && c.len() >= (m - 1) * c_rs + n,
        "matmul: output too small"
    );
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                c[r * c_rs..r * c_rs + n].fill(0.0);
            }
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
            c_rs as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0f32,
            scale,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// Defines a function whose body is compiled three times, for AVX-512, for AVX2 + FMA and for the baseline target,
/// and picks one at run time by what the CPU has (`is_x86_feature_detected!` caches its answer): the element loops of
/// the host engines then vectorise to the CPU's widest registers while the binary still runs on any x86-64. The body
/// is plain Rust without fast-math, so every version computes the same bits (LLVM vectorises only what keeps the
/// scalar order of operations, and Rust never fuses a multiply and an add on its own).
macro_rules! simd_fn {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident : $t:ty),* $(,)?) $(-> $r:ty)? $body:block) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) $(-> $r)? {
            #[inline(always)]
            fn imp($($a: $t),*) $(-> $r)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512bw,avx512dq,avx2,fma")]
                unsafe fn v4($($a: $t),*) $(-> $r)? { imp($($a),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($($a: $t),*) $(-> $r)? { imp($($a),*) }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the features v4 is compiled for.
                    return unsafe { v4($($a),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: as above, for v3.
                    return unsafe { v3($($a),*) };
                }
            }
            imp($($a),*)
        }
    };
}
pub(crate) use simd_fn;

simd_fn! {
    /// `dst += src`, element by element.
    pub fn add_assign(dst: &mut [f32], src: &[f32]) {
        assert_eq!(dst.len(), src.len(), "add_assign: lengths");
        dst.iter_mut().zip(src).for_each(|(d, &s)| *d += s);
    }
}

simd_fn! {
    /// `x = max(x, 0)` in place.
    pub fn relu_inplace(x: &mut [f32]) {
        x.iter_mut().for_each(|v| *v = if *v > 0.0 { *v } else { 0.0 });
    }
}

simd_fn! {
    /// Zeroes `grad` where the ReLU output `out` is 0 (the ReLU's backward, in place).
    pub fn relu_backward(grad: &mut [f32], out: &[f32]) {
        assert_eq!(grad.len(), out.len(), "relu_backward: lengths");
        grad.iter_mut().zip(out).for_each(|(g, &o)| *g = if o > 0.0 { *g } else { 0.0 });
    }
}

/// The sum of `x` in eight interleaved partial sums added pairwise at the end: a fixed order (so deterministic)
/// that the compiler can keep in vector registers, where a single running sum serialises every addition.
#[inline]
pub fn sum8(x: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v;
        }
    }
    for (a, &v) in acc.iter_mut().zip(chunks.remainder()) {
        *a += v;
    }
    ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]))
}

/// The maximum of `x` (NEG_INFINITY when empty; NaN-free input), in eight lanes like [`sum8`].
#[inline]
pub fn max8(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = if v > *a { v } else { *a };
        }
    }
    for (a, &v) in acc.iter_mut().zip(chunks.remainder()) {
        *a = if v > *a { v } else { *a };
    }
    acc.iter()
        .copied()
        .fold(f32::NEG_INFINITY, |m, v| if v > m { v } else { m })
}

/// f32 lanes of the widest vector unit `gemm` dispatches to on this CPU: 16 with AVX-512 when built with the
/// `x86-v4` feature, 8 with AVX2 + FMA, 4 otherwise (SSE or NEON).
pub fn simd_lanes() -> usize {
    #[cfg(target_arch = "x86_64")]
    {
        if cfg!(feature = "x86-v4") && std::arch::is_x86_feature_detected!("avx512f") {
            return 16;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return 8;
        }
    }
    4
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
    // Round to nearest by the 1.5 * 2^23 shift (|x log2 e| < 2^22 here): branch-free, where `f32::round` is a
    // libm call on the baseline x86-64 target and keeps the loop from vectorising.
    const SHIFT: f32 = 12_582_912.0;
    let t = x * std::f32::consts::LOG2_E + SHIFT;
    let n = t - SHIFT;
    // r = x - n ln 2 in two steps (Cody-Waite), so the reduction loses no bits.
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    // 2^n from the integer in t's low mantissa bits (t's ulp is 1 on [2^23, 2^24)): integer arithmetic on the
    // bits, where `n as i32` (a saturating float-to-int conversion) kept the loops from vectorising.
    let k = t.to_bits().wrapping_sub(SHIFT.to_bits()) as i32;
    f32::from_bits(((k + 127) as u32) << 23) * p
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
    fn the_exponent_from_the_bits_equals_the_converted_one() {
        const SHIFT: f32 = 12_582_912.0;
        let mut x = -87.3f32;
        while x <= 88.0 {
            let t = x * std::f32::consts::LOG2_E + SHIFT;
            let n = t - SHIFT;
            assert_eq!(
                t.to_bits().wrapping_sub(SHIFT.to_bits()) as i32,
                n as i32,
                "x = {x}"
            );
            x += 0.000_37;
        }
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
