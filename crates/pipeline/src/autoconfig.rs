//! `bsp probe` (spec 7.3, "select hyperparameters through heuristics"): a short random-policy probe of a task and
//! the defaults derived from what it measures. The probe ([`measure`]) steps the bare task (no wrapper) with
//! actions uniform in the action box for a few episodes and records the action range, the reward's scale, the
//! action jerk, the per-step change of the observation norm (the statistic the dead-end rule thresholds) and how
//! long a Welford normaliser takes to settle. Each rule ([`rules`]) is a documented function of those
//! measurements, anchored where it can be on a hand-tuned walker preset, so that on walker it gives back the
//! preset's value; [`derive`] applies them and says, for every value, the measurement behind it.
use crate::error::PipelineError;
use bsp_core::Welford;
use bsp_core::rng::RandomState;
use bsp_env::{ControlEnv, Env, TaskId};

/// What a random-policy probe measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Probe {
    pub task: String,
    pub seed: u32,
    pub episodes: usize,
    pub steps: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Mean over action dimensions of half the action range, `(high - low) / 2`.
    pub action_half_range: f64,
    /// Per-step task reward under the random policy: mean, standard deviation, largest magnitude.
    pub reward_mean: f64,
    pub reward_std: f64,
    pub reward_abs_max: f64,
    /// Mean episode return under the random policy.
    pub return_mean: f64,
    /// Mean `||a_{t+1} - a_t||^2` over consecutive steps of an episode (the smoothness penalty's quantity).
    pub action_jerk: f64,
    /// Quantiles (1st, 50th percentile) of `| ||o_t|| - ||o_{t-1}|| |` over consecutive steps of an episode: what
    /// the dead-end rule compares with `env.dead_end.obs_norm_delta`.
    pub obs_norm_change_p01: f64,
    pub obs_norm_change_p50: f64,
    /// Steps after which a Welford normaliser's running standard deviation stays within 10% of its end-of-probe
    /// value in the median observation dimension (the normaliser's warm-up; [`rules::settled_after`]).
    pub normaliser_warmup: usize,
}

/// Runs `episodes` full episodes of `task` with actions uniform in the action box, from `RandomState(seed)` (the
/// env's) and a second stream for the actions.
pub fn measure(task: TaskId, episodes: usize, seed: u32) -> Result<Probe, PipelineError> {
    if episodes == 0 {
        return Err(PipelineError::Config(
            "--episodes must be at least 1".into(),
        ));
    }
    let mut env = ControlEnv::new(task, seed)?;
    let spec = env.spec().clone();
    let (ds, da) = (spec.obs_dim, spec.act_dim);
    let bounded = spec
        .action_low
        .iter()
        .zip(&spec.action_high)
        .all(|(l, h)| l.is_finite() && h.is_finite());
    if !bounded {
        return Err(PipelineError::Config(format!(
            "{task}: the probe's random policy needs a bounded action box"
        )));
    }
    let half: Vec<f64> = spec
        .action_low
        .iter()
        .zip(&spec.action_high)
        .map(|(l, h)| (h - l) / 2.0)
        .collect();
    let mut actions_rng = RandomState::new(bsp_core::derive_seed(seed as u64, "probe-actions", 0));
    let mut rewards = Vec::new();
    let mut returns = Vec::new();
    let (mut jerk_sum, mut jerk_n) = (0.0, 0usize);
    let mut norm_changes = Vec::new();
    let mut welford = Welford::new(ds);
    let mut stds: Vec<Vec<f64>> = Vec::new();
    for ep in 0..episodes {
        let reset = env.reset(if ep == 0 { Some(seed) } else { None })?;
        let mut norm = l2(&reset.obs);
        welford.update(&reset.obs);
        stds.push(std_of(&welford));
        let mut prev: Option<Vec<f64>> = None;
        let mut ret = 0.0;
        loop {
            let a: Vec<f64> = (0..da)
                .map(|j| actions_rng.uniform(spec.action_low[j], spec.action_high[j]))
                .collect();
            let t = env.step(&a)?;
            rewards.push(t.reward);
            ret += t.reward;
            if let Some(p) = &prev {
                jerk_sum += a.iter().zip(p).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
                jerk_n += 1;
            }
            let n = l2(&t.obs);
            norm_changes.push((n - norm).abs());
            norm = n;
            welford.update(&t.obs);
            stds.push(std_of(&welford));
            prev = Some(a);
            if t.done() {
                break;
            }
        }
        returns.push(ret);
    }
    let steps = rewards.len();
    let mean = rewards.iter().sum::<f64>() / steps as f64;
    let var = rewards.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / steps as f64;
    norm_changes.sort_by(f64::total_cmp);
    Ok(Probe {
        task: task.name().into(),
        seed,
        episodes,
        steps,
        obs_dim: ds,
        act_dim: da,
        action_half_range: half.iter().sum::<f64>() / da as f64,
        reward_mean: mean,
        reward_std: var.sqrt(),
        reward_abs_max: rewards.iter().fold(0.0, |m, r| m.max(r.abs())),
        return_mean: returns.iter().sum::<f64>() / episodes as f64,
        action_jerk: jerk_sum / jerk_n.max(1) as f64,
        obs_norm_change_p01: quantile(&norm_changes, 0.01),
        obs_norm_change_p50: quantile(&norm_changes, 0.5),
        normaliser_warmup: rules::settled_after(&stds, 0.1),
    })
}

fn l2(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum::<f64>().sqrt()
}

fn std_of(w: &Welford) -> Vec<f64> {
    w.variance().into_iter().map(f64::sqrt).collect()
}

/// The `q` quantile of sorted `v` (nearest rank).
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

/// The derivation rules: pure functions of the probe's measurements.
pub mod rules {
    /// The walker's action dimensions, against which the entropy and smoothness weights are anchored.
    pub const WALKER_ACT_DIM: usize = 6;
    /// The PPO presets' entropy coefficient on walker (configs/ppo, configs/pretrain).
    pub const WALKER_ENT_COEF: f64 = 0.005;
    /// The pretraining presets' smoothness weight on walker.
    pub const WALKER_SMOOTH_COEF: f64 = 0.1;
    /// The jerk of uniform actions in [-1, 1]^6: `E||a' - a||^2 = 6 x 2 x 1/3 = 4`.
    pub const WALKER_RANDOM_JERK: f64 = 4.0;

    /// PPO's log-std bounds (the soft clip of spec 4.5): the default `[-5, 2]` of an action box of half-range 1,
    /// moved by `ln(half_range)`: the policy's standard deviation is bounded relative to the action range.
    pub fn log_std_bounds(half_range: f64) -> (f64, f64) {
        let s = half_range.ln();
        (s - 5.0, s + 2.0)
    }

    /// The initial log-std: `base` (the preset's, for half-range 1) plus `ln(half_range)`.
    pub fn log_std_init(half_range: f64, base: f64) -> f64 {
        base + half_range.ln()
    }

    /// DDPG's Gaussian exploration noise: a tenth of the half-range (SB3's and the pretraining preset's 0.1 for
    /// actions in [-1, 1]).
    pub fn ddpg_noise_std(half_range: f64) -> f64 {
        0.1 * half_range
    }

    /// PPO's entropy coefficient: the walker preset's 0.005 at 6 action dimensions, scaled by `6 / A`. The entropy
    /// of a diagonal Gaussian grows linearly in the action dimension, so this keeps the bonus's weight in the loss
    /// what it is on walker (humanoid's 21 dimensions give 0.00143).
    pub fn ent_coef(act_dim: usize) -> f64 {
        WALKER_ENT_COEF * WALKER_ACT_DIM as f64 / act_dim as f64
    }

    /// The smoothness weight of pretraining (spec 4.2): the penalty a random policy would pay, weight x jerk, is
    /// held at the walker preset's `0.1 x 4 = 0.4`, so a body whose random actions jerk more (more dimensions, a
    /// wider range) gets a smaller weight.
    pub fn smooth_coef(random_jerk: f64) -> f64 {
        WALKER_SMOOTH_COEF * WALKER_RANDOM_JERK / random_jerk
    }

    /// The dead-end threshold on `| ||o_t|| - ||o_{t-1}|| |`: 1% of the random policy's 1st percentile, so a step
    /// counts as "no change" only when the body moves a hundred times less than random actions move it at their
    /// stillest (walker's probe gives 1.2e-3, beside the preset's hand-set 1e-3).
    pub fn obs_norm_delta(change_p01: f64) -> f64 {
        0.01 * change_p01
    }

    /// Whether PPO should normalise rewards (a running return scale, SB3's VecNormalize): when the per-step reward
    /// under the random policy is far from unit scale (standard deviation below 0.1 or above 10). The suite's
    /// rewards in [0, 1] under random actions are small, so the suite's tasks get it (as the presets have it).
    pub fn reward_norm(reward_std: f64) -> bool {
        !(0.1..=10.0).contains(&reward_std)
    }

    /// SAC's uniform-random warm-up (`sac.learning_starts`): at least SB3's 100 steps, and at least the steps the
    /// observation normaliser needed to settle (rounded up to 100), so the first updates see settled statistics.
    pub fn learning_starts(normaliser_warmup: usize) -> usize {
        normaliser_warmup.div_ceil(100).max(1) * 100
    }

    /// The first index after which every later entry of `stds` (one standard-deviation vector per step) has
    /// the median over dimensions of its relative deviation from the last entry within `tol` (a dimension whose
    /// final deviation is 0 counts its absolute deviation). The median, not the maximum: a few dimensions (the
    /// velocities of a fall) keep moving for as long as the probe runs, and would make any probe's warm-up its
    /// whole length.
    pub fn settled_after(stds: &[Vec<f64>], tol: f64) -> usize {
        let Some(last) = stds.last() else {
            return 0;
        };
        let close = |s: &Vec<f64>| {
            let mut dev: Vec<f64> = s
                .iter()
                .zip(last)
                .map(|(&v, &f)| {
                    if f == 0.0 {
                        v.abs()
                    } else {
                        ((v - f) / f).abs()
                    }
                })
                .collect();
            dev.sort_by(f64::total_cmp);
            dev.is_empty() || dev[dev.len() / 2] <= tol
        };
        let mut first = stds.len();
        for i in (0..stds.len()).rev() {
            if !close(&stds[i]) {
                break;
            }
            first = i;
        }
        first
    }
}

/// `x` to two significant figures: the derived values are defaults, not measurements, and a preset reads better
/// as 0.029 than as 0.028541240277621446.
pub fn two_significant(x: f64) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return x;
    }
    let e = x.abs().log10().floor() as i32 - 1;
    let s = 10f64.powi(e);
    let r = (x / s).round() * s;
    // Print-clean: parse back the shortest decimal of that many digits.
    format!("{:.*}", (-e).max(0) as usize, r)
        .parse()
        .unwrap_or(r)
}

/// One derived setting: the configuration key (as `--set` takes it), its TOML value, and why.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Derived {
    pub key: String,
    pub value: String,
    pub because: String,
}

/// The settings derived for each command's configuration: `(command, settings)` with the command as the preset
/// file's table name (`train-ppo`: `bsp train`/`finetune --algo ppo`; `train-sac`; `pretrain`).
pub fn derive(p: &Probe) -> Vec<(&'static str, Vec<Derived>)> {
    let h = p.action_half_range;
    let d = |key: &str, value: String, because: String| Derived {
        key: key.into(),
        value,
        because,
    };
    let range = format!("mean action half-range {h}");
    let (lo, hi) = rules::log_std_bounds(h);
    let bounds = format!(
        "{{ min = {:?}, max = {:?} }}",
        two_significant(lo),
        two_significant(hi)
    );
    let ent = format!("{:?}", two_significant(rules::ent_coef(p.act_dim)));
    let ent_why = format!("{} action dimensions", p.act_dim);
    let delta = format!(
        "{:?}",
        two_significant(rules::obs_norm_delta(p.obs_norm_change_p01))
    );
    let delta_why = format!(
        "1st percentile of the per-step obs-norm change {:.3e} (median {:.3e})",
        p.obs_norm_change_p01, p.obs_norm_change_p50
    );
    vec![
        (
            "train-ppo",
            vec![
                d(
                    "ppo.log_std_init",
                    format!("{:?}", two_significant(rules::log_std_init(h, -0.5))),
                    range.clone(),
                ),
                d("ppo.log_std_bounds", bounds.clone(), range.clone()),
                d("ppo.ent_coef", ent.clone(), ent_why.clone()),
                d(
                    "ppo.reward_norm",
                    rules::reward_norm(p.reward_std).to_string(),
                    format!(
                        "per-step reward std {:.4} under the random policy",
                        p.reward_std
                    ),
                ),
            ],
        ),
        (
            "train-sac",
            vec![d(
                "sac.learning_starts",
                rules::learning_starts(p.normaliser_warmup).to_string(),
                format!(
                    "the observation normaliser settled after {} steps",
                    p.normaliser_warmup
                ),
            )],
        ),
        (
            "pretrain",
            vec![
                d(
                    "ppo.log_std_init",
                    format!("{:?}", two_significant(rules::log_std_init(h, 0.0))),
                    range.clone(),
                ),
                d("ppo.log_std_bounds", bounds, range.clone()),
                d("ppo.ent_coef", ent, ent_why),
                d(
                    "ppo.smooth_coef",
                    format!("{:?}", two_significant(rules::smooth_coef(p.action_jerk))),
                    format!("random-policy action jerk {:.4}", p.action_jerk),
                ),
                d(
                    "ddpg.smooth_coef",
                    format!("{:?}", two_significant(rules::smooth_coef(p.action_jerk))),
                    format!("random-policy action jerk {:.4}", p.action_jerk),
                ),
                d(
                    "ddpg.noise_std",
                    format!("{:?}", two_significant(rules::ddpg_noise_std(h))),
                    range,
                ),
                d("env.dead_end.obs_norm_delta", delta, delta_why),
            ],
        ),
    ]
}

/// The preset file `bsp probe` writes: one table per command, each key a `--set` key with its value and, above it,
/// the measurement it came from.
pub fn preset_toml(p: &Probe, command: &str) -> String {
    let mut s = format!(
        "# Derived by `{command}` from a random-policy probe of {} ({} episodes, {} steps, seed {}); spec 7.3.\n\
         # Each value is a `--set KEY=VALUE` for the command its table names (train-ppo: bsp train/finetune --algo\n\
         # ppo; train-sac: --algo sac; pretrain: bsp pretrain), with the measurement behind it.\n",
        p.task, p.episodes, p.steps, p.seed
    );
    for (table, items) in derive(p) {
        s.push_str(&format!("\n[{table}]\n"));
        for it in items {
            s.push_str(&format!(
                "# {}\n\"{}\" = {}\n",
                it.because, it.key, it.value
            ));
        }
    }
    s
}

/// The `--set`s of table `table` of the preset file `path` that `bsp probe --out` wrote (`--auto-config FILE`),
/// in the file's order; the caller puts its own `--set`s after them, so they win.
pub fn preset_sets(path: &std::path::Path, table: &str) -> Result<Vec<String>, PipelineError> {
    let bad = |why: String| {
        PipelineError::Config(format!(
            "--auto-config {}: {why}; write one with `bsp probe --task T --out FILE`",
            path.display()
        ))
    };
    let text = std::fs::read_to_string(path).map_err(|e| bad(format!("cannot read it ({e})")))?;
    let doc: toml::Table = toml::from_str(&text).map_err(|e| bad(format!("not TOML ({e})")))?;
    let Some(t) = doc.get(table).and_then(|v| v.as_table()) else {
        return Err(bad(format!("no [{table}] table")));
    };
    // toml's Table keeps its keys sorted; the order does not matter, the keys are distinct.
    Ok(t.iter().map(|(k, v)| format!("{k}={v}")).collect())
}

/// A command's `--set`s with `--auto-config FILE` in front: the preset's table `table` (none without a file), then
/// `sets`, so the command's own `--set`s win.
pub fn with_auto_config(
    file: Option<&std::path::Path>,
    table: &str,
    sets: &[String],
) -> Result<Vec<String>, PipelineError> {
    let mut all = match file {
        Some(f) => preset_sets(f, table)?,
        None => Vec::new(),
    };
    all.extend(sets.iter().cloned());
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::rules::*;
    use super::*;

    fn synthetic(act_dim: usize, half: f64, jerk: f64) -> Probe {
        Probe {
            task: "synthetic".into(),
            seed: 0,
            episodes: 1,
            steps: 1000,
            obs_dim: 3,
            act_dim,
            action_half_range: half,
            reward_mean: 0.2,
            reward_std: 0.05,
            reward_abs_max: 0.9,
            return_mean: 200.0,
            action_jerk: jerk,
            obs_norm_change_p01: 2e-3,
            obs_norm_change_p50: 0.1,
            normaliser_warmup: 1234,
        }
    }

    #[test]
    fn each_rule_gives_its_documented_value() {
        // Anchors: walker's action box ([-1, 1]^6, jerk 4) gives back the presets' values.
        assert_eq!(log_std_bounds(1.0), (-5.0, 2.0));
        assert_eq!(log_std_init(1.0, -0.5), -0.5);
        assert_eq!(ddpg_noise_std(1.0), 0.1);
        assert_eq!(ent_coef(6), 0.005);
        assert_eq!(smooth_coef(4.0), 0.1);
        // Scaling: humanoid's 21 dimensions, a box twice as wide, twice the jerk.
        assert!((ent_coef(21) - 0.005 * 6.0 / 21.0).abs() < 1e-15);
        let (lo, hi) = log_std_bounds(2.0);
        assert!((lo - (2f64.ln() - 5.0)).abs() < 1e-15 && (hi - (2f64.ln() + 2.0)).abs() < 1e-15);
        assert_eq!(ddpg_noise_std(2.0), 0.2);
        assert_eq!(smooth_coef(8.0), 0.05);
        // The dead-end threshold: 1% of the stillest percentile.
        assert!((obs_norm_delta(0.1) - 1e-3).abs() < 1e-18);
        // Reward normalisation off only near unit scale.
        assert!(reward_norm(0.05) && reward_norm(20.0) && !reward_norm(1.0));
        // SAC's warm-up: at least 100, rounded up to a hundred.
        assert_eq!(learning_starts(0), 100);
        assert_eq!(learning_starts(1234), 1300);
    }

    #[test]
    fn values_are_rounded_to_two_significant_figures() {
        assert_eq!(two_significant(0.0999598422612749), 0.1);
        assert_eq!(two_significant(0.028541240277621446), 0.029);
        assert_eq!(two_significant(-0.5), -0.5);
        assert_eq!(two_significant(-4.3068528194400546), -4.3);
        assert_eq!(two_significant(0.0011649), 0.0012);
        assert_eq!(two_significant(0.0), 0.0);
    }

    #[test]
    fn the_normaliser_settles_where_every_dimension_stays_within_tolerance() {
        // Three dimensions; the median one decides. The third keeps drifting (a fall's velocity).
        let stds = vec![
            vec![5.0, 0.0, 9.0],
            vec![1.5, 0.3, 9.0],
            vec![1.05, 0.05, 5.0],
            vec![0.95, 0.0, 3.0],
            vec![1.0, 0.0, 1.0],
        ];
        // Deviations from [1, 0, 1]: index 1 has median 0.5 (dims 0.5, 0.3 absolute, 8), index 2 on <= 0.05.
        assert_eq!(settled_after(&stds, 0.1), 2);
        assert_eq!(settled_after(&stds, 0.01), 4);
        assert_eq!(settled_after(&[], 0.1), 0);
    }

    #[test]
    fn the_preset_names_each_value_and_its_measurement() {
        let t = preset_toml(&synthetic(21, 1.0, 14.0), "bsp probe --task synthetic");
        let v: toml::Value = toml::from_str(&t).unwrap();
        // Two significant figures: 0.005 x 6 / 21 = 0.001428... and 0.1 x 4 / 14 = 0.02857...
        assert_eq!(v["train-ppo"]["ppo.ent_coef"].as_float().unwrap(), 0.0014);
        assert_eq!(v["pretrain"]["ppo.smooth_coef"].as_float().unwrap(), 0.029);
        assert_eq!(
            v["train-sac"]["sac.learning_starts"].as_integer().unwrap(),
            1300
        );
        assert_eq!(
            v["pretrain"]["ppo.log_std_bounds"]["min"]
                .as_float()
                .unwrap(),
            -5.0
        );
        assert!(t.contains("# 21 action dimensions"), "{t}");
    }

    /// Every table's settings as the `--set`s its command takes.
    fn sets_of(p: &Probe, table: &str) -> Vec<String> {
        derive(p)
            .into_iter()
            .find(|(t, _)| *t == table)
            .unwrap()
            .1
            .into_iter()
            .map(|d| format!("{}={}", d.key, d.value))
            .collect()
    }

    #[test]
    fn every_derived_key_is_one_its_command_accepts() {
        let p = synthetic(21, 1.0, 14.0);
        let ppo = bsp_agents::config::RunConfig::parse(
            bsp_agents::presets::preset("ppo", "walker-stand").unwrap(),
            &sets_of(&p, "train-ppo"),
        )
        .unwrap();
        assert_eq!(ppo.ppo.ent_coef, 0.0014);
        assert_eq!(ppo.ppo.log_std_init, -0.5);
        let sac = bsp_agents::sac::SacRunConfig::parse(
            bsp_agents::presets::preset("sac", "walker-stand").unwrap(),
            &sets_of(&p, "train-sac"),
        )
        .unwrap();
        assert_eq!(sac.sac.learning_starts, 1300);
        for algo in [crate::pretrain::Algo::Ppo, crate::pretrain::Algo::Ddpg] {
            let c =
                crate::pretrain::resolve("walker", algo, None, &sets_of(&p, "pretrain")).unwrap();
            assert_eq!(c.env.dead_end.obs_norm_delta, 2e-5);
        }
    }

    #[test]
    fn a_written_preset_reads_back_as_the_same_sets() {
        let p = synthetic(21, 2.0, 14.0);
        let dir = std::env::temp_dir().join(format!("bsp-probe-preset-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("p.toml");
        std::fs::write(&f, preset_toml(&p, "test")).unwrap();
        for table in ["train-ppo", "train-sac", "pretrain"] {
            let mut got = preset_sets(&f, table).unwrap();
            let mut want = sets_of(&p, table);
            got.sort();
            want.sort();
            // The same keys and values (TOML may print a value differently: compare them parsed).
            assert_eq!(got.len(), want.len(), "{table}");
            for (g, w) in got.iter().zip(&want) {
                let (gk, gv) = g.split_once('=').unwrap();
                let (wk, wv) = w.split_once('=').unwrap();
                assert_eq!(gk, wk);
                let parse = |v: &str| toml::from_str::<toml::Table>(&format!("x = {v}")).unwrap();
                assert_eq!(parse(gv), parse(wv), "{table} {gk}");
            }
        }
        let e = preset_sets(&f, "train-td").unwrap_err().to_string();
        assert!(
            e.contains("no [train-td] table") && e.contains("bsp probe"),
            "{e}"
        );
        let e = preset_sets(&dir.join("missing.toml"), "pretrain")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot read"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_probe_of_walker_measures_the_uniform_actions_it_took() {
        let p = measure(TaskId::WalkerStand, 1, 0).unwrap();
        assert_eq!((p.steps, p.act_dim, p.obs_dim), (1000, 6, 24));
        assert_eq!(p.action_half_range, 1.0);
        // Uniform actions in [-1, 1]^6: E||a' - a||^2 = 4; 999 pairs put the mean within a few percent.
        assert!((p.action_jerk - 4.0).abs() < 0.3, "{p:?}");
        assert!(p.reward_abs_max <= 1.0 && p.reward_std > 0.0, "{p:?}");
        assert!(p.normaliser_warmup <= p.steps, "{p:?}");
        let again = measure(TaskId::WalkerStand, 1, 0).unwrap();
        assert_eq!(
            format!("{p:?}"),
            format!("{again:?}"),
            "same seed, same probe"
        );
    }
}
