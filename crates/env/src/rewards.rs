//! dm_control's soft indicator `rewards.tolerance` (`dm_control/utils/rewards.py`), ported operation for
//! operation so rewards agree with the Python suite to rounding.

/// The shapes `tolerance` can fall off with outside its bounds (`rewards._sigmoids`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sigmoid {
    Gaussian,
    Hyperbolic,
    LongTail,
    Reciprocal,
    Cosine,
    Linear,
    Quadratic,
    TanhSquared,
}

/// `_sigmoids(x, value_at_1, sigmoid)`: 1 at `x` = 0, `value_at_1` at `x` = 1.
pub fn sigmoid(x: f64, value_at_1: f64, kind: Sigmoid) -> f64 {
    use std::f64::consts::PI;
    match kind {
        Sigmoid::Gaussian => {
            let scale = (-2.0 * value_at_1.ln()).sqrt();
            (-0.5 * (x * scale).powi(2)).exp()
        }
        Sigmoid::Hyperbolic => {
            let scale = (1.0 / value_at_1).acosh();
            1.0 / (x * scale).cosh()
        }
        Sigmoid::LongTail => {
            let scale = (1.0 / value_at_1 - 1.0).sqrt();
            1.0 / ((x * scale).powi(2) + 1.0)
        }
        Sigmoid::Reciprocal => {
            let scale = 1.0 / value_at_1 - 1.0;
            1.0 / (x.abs() * scale + 1.0)
        }
        Sigmoid::Cosine => {
            let scale = (2.0 * value_at_1 - 1.0).acos() / PI;
            let scaled = x * scale;
            if scaled.abs() < 1.0 {
                (1.0 + (PI * scaled).cos()) / 2.0
            } else {
                0.0
            }
        }
        Sigmoid::Linear => {
            let scaled = x * (1.0 - value_at_1);
            if scaled.abs() < 1.0 {
                1.0 - scaled
            } else {
                0.0
            }
        }
        Sigmoid::Quadratic => {
            let scaled = x * (1.0 - value_at_1).sqrt();
            if scaled.abs() < 1.0 {
                1.0 - scaled * scaled
            } else {
                0.0
            }
        }
        Sigmoid::TanhSquared => {
            let scale = (1.0 - value_at_1).sqrt().atanh();
            1.0 - (x * scale).tanh().powi(2)
        }
    }
}

/// `tolerance(x, bounds=(lower, upper), margin, sigmoid, value_at_margin)`: 1 inside the bounds, falling off
/// with `sigmoid` to `value_at_margin` at distance `margin` outside them (0 outside if `margin` is 0).
pub fn tolerance(
    x: f64,
    lower: f64,
    upper: f64,
    margin: f64,
    kind: Sigmoid,
    value_at_margin: f64,
) -> f64 {
    debug_assert!(lower <= upper && margin >= 0.0);
    let in_bounds = lower <= x && x <= upper;
    if in_bounds {
        1.0
    } else if margin == 0.0 {
        0.0
    } else {
        let d = if x < lower { lower - x } else { x - upper } / margin;
        sigmoid(d, value_at_margin, kind)
    }
}

/// `np.sum` / `np.add.reduce` of a contiguous 1-D float64 array in numpy's order (pairwise summation with eight
/// accumulators for blocks of up to 128), so means in rewards round exactly as in dm_control.
pub fn numpy_sum(a: &[f64]) -> f64 {
    pairwise_sum(a)
}

fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        a.iter().fold(0.0, |acc, &x| acc + x)
    } else if n <= 128 {
        let mut r: [f64; 8] = std::array::from_fn(|j| a[j]);
        let mut i = 8;
        while i < n - n % 8 {
            for j in 0..8 {
                r[j] += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &x in &a[i..] {
            res += x;
        }
        res
    } else {
        let half = (n / 2) - (n / 2) % 8;
        pairwise_sum(&a[..half]) + pairwise_sum(&a[half..])
    }
}

/// dm_control's default `value_at_margin`.
pub const DEFAULT_VALUE_AT_MARGIN: f64 = 0.1;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tolerance_is_one_inside_and_value_at_margin_at_margin() {
        for kind in [
            Sigmoid::Gaussian,
            Sigmoid::Hyperbolic,
            Sigmoid::LongTail,
            Sigmoid::Reciprocal,
            Sigmoid::Cosine,
            Sigmoid::Linear,
            Sigmoid::Quadratic,
            Sigmoid::TanhSquared,
        ] {
            assert_eq!(tolerance(1.5, 1.0, 2.0, 0.5, kind, 0.1), 1.0);
            let at_margin = tolerance(0.5, 1.0, 2.0, 0.5, kind, 0.1);
            assert!((at_margin - 0.1).abs() < 1e-12, "{kind:?}: {at_margin}");
            assert_eq!(tolerance(0.5, 1.0, 2.0, 0.0, kind, 0.1), 0.0);
        }
    }

    #[test]
    fn numpy_sum_matches_numpy_order() {
        // np.add.reduce(np.array([1e16] + [1.0] * 20)) == 1.0000000000000016e16, while a left-to-right loop gives
        // 1e16 and numpy's reversed array 1.000000000000002e16.
        let mut a = vec![1.0; 21];
        a[0] = 1e16;
        assert_eq!(numpy_sum(&a), 1.0000000000000016e16);
        a.reverse();
        assert_eq!(numpy_sum(&a), 1.000000000000002e16);
        assert_eq!(numpy_sum(&[]), 0.0);
        assert_eq!(numpy_sum(&[2.0, 3.0]), 5.0);
    }

    #[test]
    fn matches_dm_control_values() {
        // rewards.tolerance(0.9, bounds=(1.2, inf), margin=0.6) and (0.3, bounds=(1, inf), margin=0.5,
        // value_at_margin=0.5, sigmoid='linear') from dm_control 1.0.50.
        assert_eq!(
            tolerance(0.9, 1.2, f64::INFINITY, 0.6, Sigmoid::Gaussian, 0.1),
            0.5623413251903492
        );
        assert_eq!(
            tolerance(0.3, 1.0, f64::INFINITY, 0.5, Sigmoid::Linear, 0.5),
            0.30000000000000004
        );
    }
}
