//! State coverage: the Kozachenko-Leonenko k-NN entropy estimate of the visited states.

/// Kozachenko-Leonenko entropy estimate (nats) of `points` (`[n, d]` row-major) with the k-th nearest neighbour:
/// `psi(n) - psi(k) + ln V_d + (d / n) sum_i ln eps_i`, eps_i the distance to point i's k-th neighbour (floored at
/// 1e-6 so repeated states do not give minus infinity).
pub fn knn_entropy(points: &[f64], d: usize, k: usize) -> f64 {
    let n = points.len() / d;
    assert!(n > k && k >= 1, "knn_entropy needs more than k points");
    let digamma = |m: usize| -> f64 {
        -0.577_215_664_901_532_9 + (1..m).map(|j| 1.0 / j as f64).sum::<f64>()
    };
    // ln Gamma(d/2 + 1) exactly for integer and half-integer arguments.
    let ln_gamma_half = |twice: usize| -> f64 {
        // Gamma(twice / 2)
        if twice % 2 == 0 {
            (1..twice / 2).map(|j| (j as f64).ln()).sum()
        } else {
            0.5 * std::f64::consts::PI.ln()
                + (0..twice / 2).map(|j| (j as f64 + 0.5).ln()).sum::<f64>()
        }
    };
    let ln_vd = d as f64 / 2.0 * std::f64::consts::PI.ln() - ln_gamma_half(d + 2);
    let mut sum_ln = 0.0;
    let mut dist = vec![0.0f64; n];
    for i in 0..n {
        let pi = &points[i * d..(i + 1) * d];
        for (j, dj) in dist.iter_mut().enumerate() {
            let pj = &points[j * d..(j + 1) * d];
            *dj = pi
                .iter()
                .zip(pj)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>();
        }
        dist[i] = f64::INFINITY;
        let (_, kth, _) = dist.select_nth_unstable_by(k - 1, |a, b| a.total_cmp(b));
        sum_ln += kth.sqrt().max(1e-6).ln();
    }
    digamma(n) - digamma(k) + ln_vd + d as f64 / n as f64 * sum_ln
}
