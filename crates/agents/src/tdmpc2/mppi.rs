//! MPPI over action sequences (TD-MPC2's `_plan`): `iterations` rounds of sampling `samples` sequences of
//! `horizon` actions around a Gaussian (mean warm-started from the previous plan shifted by one step, std starting
//! at `max_std`), `pi_trajs` of them the policy prior's own rollouts (fixed over the rounds), scoring each by a
//! value function, and refitting mean and std to the `elites` best weighted by `exp(temperature (v - max v))`.
//! The action is the first of one elite drawn by its weight, plus `std` noise outside evaluation.
use bsp_core::RandomState;

/// The planner's settings (`[tdmpc2]` keys of the same names).
#[derive(Clone, Debug, PartialEq)]
pub struct MppiConfig {
    pub horizon: usize,
    pub samples: usize,
    pub elites: usize,
    pub iterations: usize,
    pub pi_trajs: usize,
    pub min_std: f32,
    pub max_std: f32,
    pub temperature: f32,
}

/// A plan: the action to take and the mean sequence (`[horizon, A]`) to warm-start the next plan from.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    pub action: Vec<f32>,
    pub mean: Vec<f32>,
}

/// Plans `da`-dimensional actions. `prev_mean`: the last plan's mean (None at an episode's first step);
/// `pi_actions`: the policy prior's sequences `[horizon, pi_trajs, da]`; `value(actions)` scores sequences
/// `[horizon, samples, da]` (time-major) and returns `samples` values (non-finite ones count as 0).
#[allow(clippy::too_many_arguments)]
pub fn plan(
    cfg: &MppiConfig,
    da: usize,
    prev_mean: Option<&[f32]>,
    pi_actions: &[f32],
    mut value: impl FnMut(&[f32]) -> Vec<f32>,
    rng: &mut RandomState,
    eval_mode: bool,
) -> Plan {
    let (h, n, p, k) = (cfg.horizon, cfg.samples, cfg.pi_trajs, cfg.elites);
    assert!(
        p < n && k <= n && k > 0,
        "mppi: pi_trajs < samples, 0 < elites <= samples"
    );
    assert_eq!(
        pi_actions.len(),
        h * p * da,
        "mppi: policy sequences [horizon, pi_trajs, A]"
    );
    let mut mean = vec![0.0f32; h * da];
    if let Some(prev) = prev_mean {
        mean[..(h - 1) * da].copy_from_slice(&prev[da..]);
    }
    let mut std = vec![cfg.max_std; h * da];
    let mut actions = vec![0.0f32; h * n * da];
    for t in 0..h {
        actions[t * n * da..(t * n + p) * da]
            .copy_from_slice(&pi_actions[t * p * da..(t + 1) * p * da]);
    }
    let mut elite_actions = vec![0.0f32; h * k * da];
    let mut score = vec![0.0f32; k];
    for _ in 0..cfg.iterations {
        for t in 0..h {
            for s in p..n {
                for j in 0..da {
                    let at = t * da + j;
                    let v = mean[at] + std[at] * rng.normal() as f32;
                    actions[(t * n + s) * da + j] = v.clamp(-1.0, 1.0);
                }
            }
        }
        let mut v = value(&actions);
        assert_eq!(v.len(), n, "mppi: one value per sample");
        v.iter_mut()
            .filter(|x| !x.is_finite())
            .for_each(|x| *x = 0.0);
        // The elites: the k best, ties to the lower index (deterministic).
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| v[b].total_cmp(&v[a]).then(a.cmp(&b)));
        let elites = &order[..k];
        for t in 0..h {
            for (e, &s) in elites.iter().enumerate() {
                elite_actions[(t * k + e) * da..(t * k + e + 1) * da]
                    .copy_from_slice(&actions[(t * n + s) * da..(t * n + s + 1) * da]);
            }
        }
        let max = v[elites[0]];
        for (e, &s) in elites.iter().enumerate() {
            score[e] = (cfg.temperature * (v[s] - max)).exp();
        }
        let total: f32 = score.iter().sum();
        score.iter_mut().for_each(|x| *x /= total);
        let denom = score.iter().sum::<f32>() + 1e-9;
        for t in 0..h {
            for j in 0..da {
                let at = t * da + j;
                let m: f32 = (0..k)
                    .map(|e| score[e] * elite_actions[(t * k + e) * da + j])
                    .sum::<f32>()
                    / denom;
                let var: f32 = (0..k)
                    .map(|e| score[e] * (elite_actions[(t * k + e) * da + j] - m).powi(2))
                    .sum::<f32>()
                    / denom;
                mean[at] = m;
                std[at] = var.sqrt().clamp(cfg.min_std, cfg.max_std);
            }
        }
    }
    // One elite by its weight (the Gumbel-max draw of the authors' code is a draw from this categorical).
    let u = rng.random_sample() as f32;
    let mut acc = 0.0;
    let mut pick = k - 1;
    for (e, &s) in score.iter().enumerate() {
        acc += s;
        if u < acc {
            pick = e;
            break;
        }
    }
    let mut action = elite_actions[pick * da..(pick + 1) * da].to_vec();
    if !eval_mode {
        for (a, &s) in action.iter_mut().zip(&std[..da]) {
            *a += s * rng.normal() as f32;
        }
    }
    action.iter_mut().for_each(|a| *a = a.clamp(-1.0, 1.0));
    Plan { action, mean }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> MppiConfig {
        MppiConfig {
            horizon: 3,
            samples: 256,
            elites: 32,
            iterations: 8,
            pi_trajs: 4,
            min_std: 0.01,
            max_std: 2.0,
            temperature: 0.5,
        }
    }

    /// The value `-sum (a - target)^2` over the sequence: its maximum is every action at the target.
    fn quadratic(target: &[f32]) -> impl FnMut(&[f32]) -> Vec<f32> + '_ {
        move |actions: &[f32]| {
            let c = cfg();
            let da = target.len();
            (0..c.samples)
                .map(|s| {
                    -(0..c.horizon)
                        .map(|t| {
                            (0..da)
                                .map(|j| {
                                    (actions[(t * c.samples + s) * da + j] - target[j]).powi(2)
                                })
                                .sum::<f32>()
                        })
                        .sum::<f32>()
                        * 10.0
                })
                .collect()
        }
    }

    #[test]
    fn converges_to_the_minimum_of_a_quadratic_cost() {
        let target = [0.3f32, -0.6];
        let c = cfg();
        let pi = vec![0.0f32; c.horizon * c.pi_trajs * 2];
        let mut rng = RandomState::new(7);
        let p = plan(&c, 2, None, &pi, quadratic(&target), &mut rng, true);
        for t in 0..c.horizon {
            for j in 0..2 {
                assert!(
                    (p.mean[t * 2 + j] - target[j]).abs() < 0.05,
                    "mean {:?}",
                    p.mean
                );
            }
        }
        for j in 0..2 {
            assert!(
                (p.action[j] - target[j]).abs() < 0.1,
                "action {:?}",
                p.action
            );
        }
    }

    #[test]
    fn planning_is_seeded_and_warm_starts_from_the_shifted_mean() {
        let target = [0.5f32];
        let c = cfg();
        let pi = vec![0.1f32; c.horizon * c.pi_trajs];
        let seeded = || {
            plan(
                &c,
                1,
                Some(&[9.0, 0.2, 0.4]),
                &pi,
                quadratic(&target),
                &mut RandomState::new(3),
                false,
            )
        };
        assert_eq!(seeded(), seeded());
        // The first round samples around the shifted mean [0.2, 0.4, 0]: with one round and a tiny std the plan
        // stays there.
        let one = MppiConfig {
            iterations: 1,
            max_std: 1e-4,
            min_std: 1e-5,
            pi_trajs: 0,
            ..c
        };
        let p = plan(
            &one,
            1,
            Some(&[9.0, 0.2, 0.4]),
            &[],
            quadratic(&target),
            &mut RandomState::new(1),
            true,
        );
        assert!(
            (p.mean[0] - 0.2).abs() < 1e-3
                && (p.mean[1] - 0.4).abs() < 1e-3
                && p.mean[2].abs() < 1e-3
        );
    }
}
