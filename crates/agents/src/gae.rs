//! Generalised advantage estimation (Schulman et al. 2016) over a rollout of `T` steps of `N` environments.
//!
//! Terminations and time-limit (or dead-end) truncations are kept apart, as in Stable-Baselines3: a terminated
//! step's successor has value 0, a truncated step is bootstrapped from the value of its final observation, and in
//! both cases the advantage recursion stops at the episode's end.

/// Inputs, `[T, N]` row-major (time-major).
pub struct GaeInput<'a> {
    pub rewards: &'a [f32],
    /// `V(s_t)`.
    pub values: &'a [f32],
    /// `V(s_{t+1})` of the true successor: the next step's observation, or the final observation of an episode
    /// that ended at `t` (its value is ignored when `terminated[t]`).
    pub next_values: &'a [f32],
    pub terminated: &'a [bool],
    /// Terminated or truncated at `t`.
    pub done: &'a [bool],
    pub n_envs: usize,
    pub gamma: f32,
    pub lambda: f32,
}

/// Returns `(advantages, returns)` with `returns = advantages + values` (the critic's targets).
pub fn gae(x: &GaeInput) -> (Vec<f32>, Vec<f32>) {
    let n = x.n_envs;
    let len = x.rewards.len();
    assert!(
        n > 0 && len.is_multiple_of(n),
        "GAE: {len} values for {n} envs"
    );
    for (name, v) in [
        ("values", x.values.len()),
        ("next_values", x.next_values.len()),
    ] {
        assert_eq!(v, len, "GAE: {name} has {v} entries, rewards {len}");
    }
    assert!(
        x.terminated.len() == len && x.done.len() == len,
        "GAE: flag lengths differ"
    );
    let mut adv = vec![0.0f32; len];
    let mut next_adv = vec![0.0f32; n];
    for t in (0..len / n).rev() {
        for e in 0..n {
            let i = t * n + e;
            let live = if x.terminated[i] { 0.0 } else { 1.0 };
            let delta = x.rewards[i] + x.gamma * x.next_values[i] * live - x.values[i];
            let carry = if x.done[i] { 0.0 } else { next_adv[e] };
            adv[i] = delta + x.gamma * x.lambda * carry;
            next_adv[e] = adv[i];
        }
    }
    let ret = adv.iter().zip(x.values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// `1 - Var(y - pred) / Var(y)` (NaN when `y` is constant), as SB3 and CleanRL log it.
pub fn explained_variance(pred: &[f32], y: &[f32]) -> f64 {
    let var = |v: &mut dyn Iterator<Item = f64>| {
        let xs: Vec<f64> = v.collect();
        let m = xs.iter().sum::<f64>() / xs.len() as f64;
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / xs.len() as f64
    };
    let vy = var(&mut y.iter().map(|&v| v as f64));
    if vy == 0.0 {
        return f64::NAN;
    }
    1.0 - var(&mut y.iter().zip(pred).map(|(&a, &b)| (a - b) as f64)) / vy
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One env, 4 steps: a truncation at t=1 (bootstrapped from its final observation's value 5) and a
    /// termination at t=3. gamma 0.9, lambda 0.5, worked by hand.
    #[test]
    fn gae_matches_a_hand_computed_example_with_truncation_and_termination() {
        let rewards = [1.0, 2.0, 3.0, 4.0];
        let values = [10.0, 20.0, 30.0, 40.0];
        // t=0 -> s_1 (value 20); t=1 truncated, final obs value 5; t=2 -> s_3 (value 40); t=3 terminated.
        let next_values = [20.0, 5.0, 40.0, 99.0];
        let terminated = [false, false, false, true];
        let done = [false, true, false, true];
        let (adv, ret) = gae(&GaeInput {
            rewards: &rewards,
            values: &values,
            next_values: &next_values,
            terminated: &terminated,
            done: &done,
            n_envs: 1,
            gamma: 0.9,
            lambda: 0.5,
        });
        // t=3: delta = 4 - 40 = -36 (terminal: no bootstrap), A = -36.
        // t=2: delta = 3 + 0.9*40 - 30 = 9, A = 9 + 0.45*(-36) = -7.2.
        // t=1: delta = 2 + 0.9*5 - 20 = -13.5, episode ends: A = -13.5.
        // t=0: delta = 1 + 0.9*20 - 10 = 9, A = 9 + 0.45*(-13.5) = 2.925.
        let expect = [2.925f32, -13.5, -7.2, -36.0];
        for (a, e) in adv.iter().zip(expect) {
            assert!((a - e).abs() < 1e-5, "{adv:?} vs {expect:?}");
        }
        for i in 0..4 {
            assert!((ret[i] - (expect[i] + values[i])).abs() < 1e-4);
        }
    }

    #[test]
    fn envs_are_independent_columns() {
        // Two envs, interleaved; env 1 is env 0's example shifted by a constant reward.
        let r = [1.0, 2.0, 2.0, 3.0];
        let v = [0.5, 0.5, 0.25, 0.25];
        let nv = [0.25, 0.25, 0.0, 0.0];
        let f = [false, false, true, true];
        let (adv, _) = gae(&GaeInput {
            rewards: &r,
            values: &v,
            next_values: &nv,
            terminated: &f,
            done: &f,
            n_envs: 2,
            gamma: 0.5,
            lambda: 1.0,
        });
        // env 0: t=1 A = 2 - 0.25 = 1.75; t=0 A = 1 + 0.125 - 0.5 + 0.5*1.75 = 1.5
        assert!(
            (adv[2] - 1.75).abs() < 1e-6 && (adv[0] - 1.5).abs() < 1e-6,
            "{adv:?}"
        );
        assert!(
            (adv[3] - 2.75).abs() < 1e-6 && (adv[1] - 3.0).abs() < 1e-6,
            "{adv:?}"
        );
    }

    #[test]
    fn explained_variance_is_one_for_perfect_and_zero_for_mean_prediction() {
        let y = [1.0, 2.0, 3.0, 4.0];
        assert!((explained_variance(&y, &y) - 1.0).abs() < 1e-12);
        assert!(explained_variance(&[2.5; 4], &y).abs() < 1e-12);
        assert!(explained_variance(&y, &[1.0; 4]).is_nan());
    }
}
