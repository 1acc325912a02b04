//! SAC (`bsp_agents::sac`): the twin-Q target, the temperature, the tanh log-prob and the actor's gradient checked
//! against their definitions, seeded replay sampling, a small problem learnt quickly, same seed same run.
use bsp_agents::policy::{Clip, LogStdBounds};
use bsp_agents::qnet::Acts;
use bsp_agents::sac::{Batch, Sac, SacRunConfig, squash};
use bsp_core::RandomState;

/// SB3's clamp of the log-std.
const HARD: LogStdBounds = LogStdBounds {
    min: -20.0,
    max: 2.0,
    clip: Clip::Hard,
};

fn config(extra: &[&str]) -> SacRunConfig {
    let mut sets: Vec<String> = [
        "total_steps=400",
        "sac.learning_starts=100",
        "sac.batch_size=32",
        "sac.log_every=100",
        "actor.mlp.hidden=[32, 32]",
        "critic.hidden=[32, 32]",
        "eval.every=200",
        "eval.episodes=2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    sets.extend(extra.iter().map(|s| s.to_string()));
    SacRunConfig::parse(bsp_agents::sac::preset("walker-stand").unwrap(), &sets).unwrap()
}

/// A batch of `n` random rows for an agent with `ds` observation and `da` action values.
fn random_batch(n: usize, ds: usize, da: usize, rng: &mut RandomState, terminal: f32) -> Batch {
    let mut r = |k: usize, lo: f64, hi: f64| -> Vec<f32> {
        (0..k).map(|_| rng.uniform(lo, hi) as f32).collect()
    };
    let obs = r(n * ds, -1.0, 1.0);
    let next_obs = r(n * ds, -1.0, 1.0);
    Batch {
        actor_in: obs.clone(),
        next_actor_in: next_obs.clone(),
        obs,
        next_obs,
        actions: r(n * da, -1.0, 1.0),
        rewards: r(n, -1.0, 1.0),
        terminal: vec![terminal; n],
    }
}

fn normals(n: usize, rng: &mut RandomState) -> Vec<f32> {
    (0..n).map(|_| rng.normal() as f32).collect()
}

#[test]
fn twin_q_target_takes_the_smaller_target_critic_and_the_current_temperature() {
    let mut sac = Sac::new(config(&[]), None).unwrap();
    let (ds, da) = (sac.obs_dim(), sac.act_dim());
    let mut rng = RandomState::new(1);
    let mut b = random_batch(16, ds, da, &mut rng, 0.0);
    b.terminal[3] = 1.0;
    let next_a: Vec<f32> = (0..16 * da)
        .map(|_| rng.uniform(-1.0, 1.0) as f32)
        .collect();
    let next_lp: Vec<f32> = (0..16).map(|_| rng.uniform(-3.0, 3.0) as f32).collect();
    // Target critic 1 = target critic 0 + 5 everywhere (its output bias shifted): the minimum is critic 0's.
    sac.q_target[1] = sac.q_target[0].clone();
    let bias = sac.q_target[1].tensors().last().unwrap().2;
    sac.q_target[1].params[bias] += 5.0;
    let x: Vec<f32> = (0..16)
        .flat_map(|i| {
            b.next_obs[i * ds..(i + 1) * ds]
                .iter()
                .chain(&next_a[i * da..(i + 1) * da])
                .copied()
                .collect::<Vec<_>>()
        })
        .collect();
    let q0 = sac.q_target[0].output(&x);
    for alpha in [0.0f32, 0.3] {
        let y = sac.targets(&b, &next_a, &next_lp, alpha);
        for i in 0..16 {
            let want = if i == 3 {
                b.rewards[i]
            } else {
                b.rewards[i] + 0.99 * (q0[i] - alpha * next_lp[i])
            };
            assert!(
                (y[i] - want).abs() < 1e-5,
                "row {i} alpha {alpha}: {} vs {want}",
                y[i]
            );
        }
    }
    // And the other way round: critic 1 lower.
    sac.q_target[1].params[bias] -= 10.0;
    let y = sac.targets(&b, &next_a, &next_lp, 0.0);
    assert!((y[0] - (b.rewards[0] + 0.99 * (q0[0] - 5.0))).abs() < 1e-4);
    // A gradient step bootstraps with the temperature before its own temperature step.
    let before = sac.alpha();
    let eps = normals(16 * da, &mut rng);
    let eps2 = normals(16 * da, &mut rng);
    let info = sac.update_on(&b, &eps, &eps2).unwrap();
    assert_eq!(info.alpha as f32, before as f32);
    assert_ne!(sac.alpha(), before);
}

#[test]
fn the_temperature_moves_toward_its_target_entropy_on_a_fixed_batch() {
    for (target, falls) in [(None, true), (Some(30.0), false)] {
        let extra = target.map(|t| format!("sac.target_entropy={t}"));
        let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
        let mut sac = Sac::new(config(&extra), None).unwrap();
        let (ds, da) = (sac.obs_dim(), sac.act_dim());
        let mut rng = RandomState::new(2);
        let b = random_batch(32, ds, da, &mut rng, 0.0);
        let mut alphas = vec![sac.alpha()];
        for _ in 0..20 {
            let eps = normals(32 * da, &mut rng);
            let eps2 = normals(32 * da, &mut rng);
            let info = sac.update_on(&b, &eps, &eps2).unwrap();
            // The policy's entropy (~4 nats for 6 dims at log-std ~0) is above -|A| = -6 and below 30.
            assert!(
                info.entropy > -6.0 && info.entropy < 30.0,
                "{}",
                info.entropy
            );
            alphas.push(sac.alpha());
        }
        for w in alphas.windows(2) {
            assert_eq!(w[1] < w[0], falls, "target {target:?}: {alphas:?}");
        }
    }
}

/// `log_prob` of the squashed sample is the density of `a = tanh(u)`, `u ~ N(mu, std)`: the Gaussian log-density of
/// `u` minus `log |da/du|`, here with `da/du` by central differences of tanh.
#[test]
fn the_tanh_log_prob_correction_matches_a_numerical_jacobian() {
    let mut rng = RandomState::new(3);
    let da = 3;
    let out: Vec<f32> = (0..4 * 2 * da)
        .map(|_| rng.uniform(-1.5, 1.5) as f32)
        .collect();
    let eps = normals(4 * da, &mut rng);
    let s = squash(&out, Some(&eps), da, HARD);
    for r in 0..4 {
        let mut lp = 0.0f64;
        for j in 0..da {
            let mu = out[r * 2 * da + j] as f64;
            let ls = out[r * 2 * da + da + j] as f64;
            let u = mu + ls.exp() * eps[r * da + j] as f64;
            let z = (u - mu) / ls.exp();
            let gauss = -0.5 * z * z - ls - 0.5 * (2.0 * std::f64::consts::PI).ln();
            let h = 1e-5;
            let jac = ((u + h).tanh() - (u - h).tanh()) / (2.0 * h);
            lp += gauss - jac.ln();
            assert!(((u.tanh() as f32) - s.actions[r * da + j]).abs() < 1e-5);
        }
        assert!(
            (lp - s.log_prob[r] as f64).abs() < 1e-3,
            "row {r}: {lp} vs {}",
            s.log_prob[r]
        );
    }
    // Clamped log-stds: the std is exp of the bound, and the row is flagged.
    let wide = vec![0.0f32, 5.0, 0.0, -30.0];
    let s = squash(&wide, Some(&[0.5, 0.5]), 1, HARD);
    assert!((s.std[0] - 2f32.exp()).abs() < 1e-5 && s.clamped[0]);
    assert!((s.std[1] - (-20f32).exp()).abs() < 1e-12 && s.clamped[1]);
}

/// The actor's hand-written gradient (through the tanh, the log-prob and the minimum of the twin critics) against
/// central differences of the actor loss in the actor's parameters, at fixed noise: with SB3's hard clamp and with
/// the soft clip (`sac.log_std_clip = "soft"`, CleanRL's bounds [-5, 2]).
#[test]
fn the_actor_gradient_matches_finite_differences() {
    for clip in [
        vec!["actor.mlp.hidden=[8, 8]", "critic.hidden=[8, 8]"],
        vec![
            "actor.mlp.hidden=[8, 8]",
            "critic.hidden=[8, 8]",
            "sac.log_std_clip=\"soft\"",
            "sac.log_std_min=-5",
        ],
    ] {
        let sac = Sac::new(config(&clip), None).unwrap();
        let (ds, da) = (sac.obs_dim(), sac.act_dim());
        let mut rng = RandomState::new(4);
        let b = random_batch(6, ds, da, &mut rng, 0.0);
        let eps = normals(6 * da, &mut rng);
        let g = actor_loss_grad(&sac, &sac.actor, &b, &eps).1;
        let h = 1e-2f32;
        let mut checked = 0;
        for i in (0..sac.actor.params.len()).step_by(7) {
            let (mut p, mut m) = (sac.actor.clone(), sac.actor.clone());
            p.params[i] += h;
            m.params[i] -= h;
            let num = (actor_loss_grad(&sac, &p, &b, &eps).0
                - actor_loss_grad(&sac, &m, &b, &eps).0)
                / (2.0 * h as f64);
            assert!(
                (num - g[i] as f64).abs() < 5e-3 * (1.0 + num.abs()),
                "{clip:?} parameter {i}: numeric {num}, analytic {}",
                g[i]
            );
            checked += 1;
        }
        assert!(checked > 50);
    }
}

/// SAC's actor loss and gradient on `b` at noise `eps` with `actor` in place of `sac`'s (temperature 0.7).
fn actor_loss_grad(
    sac: &Sac,
    actor: &bsp_agents::qnet::Net,
    b: &Batch,
    eps: &[f32],
) -> (f64, Vec<f32>) {
    let (ds, da) = (sac.critic_state_dim(), sac.act_dim());
    let mut probe = Sac::new(sac.cfg.clone(), None).unwrap();
    probe.actor = actor.clone();
    probe.q = sac.q.clone();
    let mut acts = Acts::default();
    probe.actor.forward(&b.actor_in, &mut acts);
    let pi = squash(&acts.out, Some(eps), da, probe.bounds());
    let n = b.rewards.len();
    let x: Vec<f32> = (0..n)
        .flat_map(|i| {
            b.obs[i * ds..(i + 1) * ds]
                .iter()
                .chain(&pi.actions[i * da..(i + 1) * da])
                .copied()
                .collect::<Vec<_>>()
        })
        .collect();
    let (mut q1, mut q2) = (Acts::default(), Acts::default());
    probe.q[0].forward(&x, &mut q1);
    probe.q[1].forward(&x, &mut q2);
    probe.actor_grad(b, &acts, &pi, eps, 0.7, [&q1, &q2])
}

/// The log-std's output bias pushed above the bound: under the hard clamp its gradient is exactly zero (spec 5.2's
/// "gradient at the bounds is essentially zero"), under the soft clip it is not.
#[test]
fn the_hard_clamp_passes_no_log_std_gradient_outside_its_bounds() {
    for (sets, zero) in [
        (vec!["sac.log_std_min=-5"], true),
        (
            vec!["sac.log_std_min=-5", "sac.log_std_clip=\"soft\""],
            false,
        ),
    ] {
        let mut sac = Sac::new(config(&sets), None).unwrap();
        let (ds, da) = (sac.obs_dim(), sac.act_dim());
        let (_, _, bias) = sac.actor.tensors().last().unwrap().clone();
        for j in 0..da {
            sac.actor.params[bias + da + j] = 3.0;
        }
        let mut rng = RandomState::new(5);
        let b = random_batch(8, ds, da, &mut rng, 0.0);
        let eps = normals(8 * da, &mut rng);
        let g = actor_loss_grad(&sac, &sac.actor, &b, &eps).1;
        let ls = &g[bias + da..bias + 2 * da];
        let mu = &g[bias..bias + da];
        assert!(
            mu.iter().any(|&v| v != 0.0),
            "the means still learn: {mu:?}"
        );
        if zero {
            assert!(ls.iter().all(|&v| v == 0.0), "hard clamp: {ls:?}");
        } else {
            assert!(ls.iter().all(|&v| v != 0.0), "soft clip: {ls:?}");
        }
    }
}

fn ddpg_config(extra: &[&str]) -> SacRunConfig {
    let mut sets = vec!["algo=\"ddpg\""];
    sets.extend_from_slice(extra);
    config(&sets)
}

/// DDPG's actor gradient (`-mean Q(s, tanh(mu(s)))` through the critic's input gradient and the tanh) against
/// central differences.
#[test]
fn the_ddpg_actor_gradient_matches_finite_differences() {
    let sac = Sac::new(
        ddpg_config(&["actor.mlp.hidden=[8, 8]", "critic.hidden=[8, 8]"]),
        None,
    )
    .unwrap();
    let (ds, da) = (sac.obs_dim(), sac.act_dim());
    assert_eq!(
        sac.actor.d_out(),
        da,
        "a deterministic head: one output per action"
    );
    let mut rng = RandomState::new(6);
    let b = random_batch(6, ds, da, &mut rng, 0.0);
    let loss = |actor: &bsp_agents::qnet::Net| {
        let mut probe = Sac::new(sac.cfg.clone(), None).unwrap();
        probe.actor = actor.clone();
        probe.q = sac.q.clone();
        probe.ddpg_actor_grad(&b)
    };
    let (_, g, mu) = loss(&sac.actor);
    assert!(mu.iter().all(|m| m.abs() < 1.0));
    let h = 1e-2f32;
    for i in (0..sac.actor.params.len()).step_by(5) {
        let (mut p, mut m) = (sac.actor.clone(), sac.actor.clone());
        p.params[i] += h;
        m.params[i] -= h;
        let num = (loss(&p).0 - loss(&m).0) / (2.0 * h as f64);
        assert!(
            (num - g[i] as f64).abs() < 5e-3 * (1.0 + num.abs()),
            "parameter {i}: numeric {num}, analytic {}",
            g[i]
        );
    }
}

/// One DDPG step moves the target actor by tau; on a one-step problem (every row terminal, reward
/// `-sum (a - 0.3)^2`) the deterministic action reaches 0.3. The actor's rate is 10x below the critic's: at equal
/// rates the actor runs to the bounds on the half-fitted critic within 100 steps and stays there (the tanh's
/// gradient vanishes), spec 5.2's failure in miniature.
#[test]
fn a_ddpg_step_moves_the_targets_by_tau_and_learns_a_small_problem() {
    let mut sac = Sac::new(
        ddpg_config(&[
            "actor.mlp.hidden=[64, 64]",
            "critic.hidden=[64, 64]",
            "sac.actor_lr=1e-4",
            "sac.critic_lr=1e-3",
        ]),
        None,
    )
    .unwrap();
    let (ds, da) = (sac.obs_dim(), sac.act_dim());
    let mut rng = RandomState::new(9);
    let target0 = sac.actor_target.clone().unwrap();
    assert_eq!(target0, sac.actor);
    let b = random_batch(64, ds, da, &mut rng, 1.0);
    sac.update_ddpg(&b).unwrap();
    let t = sac.actor_target.as_ref().unwrap();
    for i in (0..t.params.len()).step_by(97) {
        let want = 0.995 * target0.params[i] + 0.005 * sac.actor.params[i];
        assert!((t.params[i] - want).abs() < 1e-6, "parameter {i}");
    }
    for _ in 0..1000 {
        let mut b = random_batch(64, ds, da, &mut rng, 1.0);
        for i in 0..64 {
            b.rewards[i] = -b.actions[i * da..(i + 1) * da]
                .iter()
                .map(|a| (a - 0.3) * (a - 0.3))
                .sum::<f32>();
        }
        sac.update_ddpg(&b).unwrap();
    }
    let obs: Vec<f32> = (0..8 * ds).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
    let a = sac.mean_action(&sac.actor.output(&obs));
    let worst = a.iter().map(|x| (x - 0.3).abs()).fold(0.0f32, f32::max);
    let mean = a.iter().map(|x| (x - 0.3).abs()).sum::<f32>() / a.len() as f32;
    assert!(mean < 0.1 && worst < 0.25, "deterministic actions {a:?}");
}

#[test]
fn replay_sampling_is_seeded() {
    let mut rb = bsp_agents::sac::Replay::new(100, 2, 1, 0);
    let push = |rb: &mut bsp_agents::sac::Replay, i: i32| {
        rb.push(
            &[i as f32, 0.0],
            &[0.0],
            0.0,
            false,
            &[0.0, 0.0],
            &[],
            &[],
            0,
        )
    };
    for i in 0..50 {
        push(&mut rb, i);
    }
    let draw = |seed| rb.sample(64, &mut RandomState::new(seed));
    assert_eq!(draw(5), draw(5));
    assert_ne!(draw(5), draw(6));
    assert!(draw(5).iter().all(|&i| i < 50));
    // Full: the oldest rows are overwritten in place.
    for i in 50..130 {
        push(&mut rb, i);
    }
    assert_eq!((rb.len, rb.pos), (100, 30));
    assert_eq!(rb.obs[0], 100.0);
}

/// A one-step problem: reward -(a - 0.3)^2 summed over the action dimensions, every transition terminal. SAC's
/// deterministic action must reach 0.3 within a few hundred gradient steps.
#[test]
fn sac_learns_a_small_problem_quickly() {
    let mut sac = Sac::new(
        config(&[
            "actor.mlp.hidden=[64, 64]",
            "critic.hidden=[64, 64]",
            "sac.actor_lr=1e-3",
            "sac.critic_lr=1e-3",
        ]),
        None,
    )
    .unwrap();
    let (ds, da) = (sac.obs_dim(), sac.act_dim());
    let mut rng = RandomState::new(9);
    for _ in 0..600 {
        let mut b = random_batch(64, ds, da, &mut rng, 1.0);
        for i in 0..64 {
            b.rewards[i] = -b.actions[i * da..(i + 1) * da]
                .iter()
                .map(|a| (a - 0.3) * (a - 0.3))
                .sum::<f32>();
        }
        let eps = normals(64 * da, &mut rng);
        let eps2 = normals(64 * da, &mut rng);
        sac.update_on(&b, &eps, &eps2).unwrap();
    }
    let obs: Vec<f32> = (0..8 * ds).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
    let a = squash(&sac.actor.output(&obs), None, da, HARD).actions;
    let worst = a.iter().map(|x| (x - 0.3).abs()).fold(0.0f32, f32::max);
    assert!(worst < 0.15, "deterministic actions {a:?}");
}

/// Two runs of one configuration give the same bits (evaluations and final weights), whatever the thread count.
#[test]
fn same_seed_same_run_at_any_thread_count() {
    let run = |threads: &str| {
        let mut sac = Sac::new(config(&[threads]), None).unwrap();
        let mut evals = Vec::new();
        while sac.steps < sac.cfg.total_steps {
            sac.iterate().unwrap();
            evals.push(sac.evaluate().unwrap().returns);
        }
        (
            evals,
            sac.actor.params.clone(),
            sac.q[1].params.clone(),
            sac.alpha(),
        )
    };
    let a = run("sac.threads=2");
    assert_eq!(a, run("sac.threads=2"));
    assert_eq!(a, run("sac.threads=1"));
    let b = {
        let mut sac = Sac::new(config(&["seed=1"]), None).unwrap();
        sac.iterate().unwrap();
        sac.iterate().unwrap();
        sac.actor.params.clone()
    };
    assert_ne!(a.1, b);
}

#[test]
fn bad_sac_settings_are_refused_by_name() {
    let base = bsp_agents::sac::preset("walker-stand").unwrap();
    // critic.hidden=[] matters only with residual blocks.
    let blocks = SacRunConfig::parse(
        base,
        &["sac.critic_blocks=2".into(), "critic.hidden=[]".into()],
    );
    assert!(
        blocks
            .unwrap_err()
            .to_string()
            .contains("sac.critic_blocks")
    );
    let ok = SacRunConfig::parse(
        base,
        &["sac.critic_blocks=2".into(), "critic.hidden=[64]".into()],
    )
    .unwrap();
    let sac = Sac::new(ok, None).unwrap();
    assert_eq!(sac.q[0].d_out(), 1);
    // The residual critic itself (it was once validated and then built as the plain MLP).
    let names: Vec<String> = sac.q[0].tensors().into_iter().map(|t| t.0).collect();
    assert!(
        names.contains(&"block1.ln.weight".to_string())
            && names.contains(&"final_ln.bias".to_string()),
        "{names:?}"
    );
    for (set, key) in [
        ("sac.batch_size=0", "sac.batch_size"),
        ("sac.tau=1.5", "sac.tau"),
        ("sac.critic_lr=-1", "sac.critic_lr"),
        ("sac.log_std_min=3", "sac.log_std_min"),
        ("critic.activation=\"tanh\"", "critic.activation"),
        ("sac.learning_rate=1", "learning_rate"),
        ("actor.kind=\"dpt\"", "sac.obs_norm"),
        ("finetune.backbone_lr=1e-4", "finetune.backbone_lr"),
        ("sac.action_noise=0.2", "sac.action_noise"),
        ("sac.log_std_clip=\"tanh\"", "log_std_clip"),
    ] {
        let e = SacRunConfig::parse(base, &[set.to_string()])
            .unwrap_err()
            .to_string();
        assert!(e.contains(key), "{set}: {e}");
    }
    for (sets, key) in [
        (
            vec!["algo=\"ddpg\"", "sac.action_noise=-1"],
            "sac.action_noise",
        ),
        (
            vec!["algo=\"ddpg\"", "sac.log_std_clip=\"soft\""],
            "sac.log_std_clip",
        ),
    ] {
        let sets: Vec<String> = sets.into_iter().map(String::from).collect();
        let e = SacRunConfig::parse(base, &sets).unwrap_err().to_string();
        assert!(e.contains(key), "{sets:?}: {e}");
    }
    let sets = [
        "total_steps=100000000000".to_string(),
        "sac.buffer_size=100000000000".into(),
    ];
    let e = SacRunConfig::parse(base, &sets).unwrap_err().to_string();
    assert!(
        e.contains("the replay buffer") && e.contains("sac.buffer_size"),
        "{e}"
    );
}

/// A tiny DPT actor on walker-stand (random backbone) with `extra` settings.
fn dpt_config(extra: &[&str]) -> SacRunConfig {
    let mut sets = vec![
        "actor.kind=\"dpt\"",
        "sac.obs_norm=true",
        "finetune.init=\"random\"",
        "actor.history=4",
        "actor.dpt={ d_model = 16, layers = 1, heads = 2 }",
        "total_steps=300",
        "eval.every=300",
    ];
    sets.extend_from_slice(extra);
    config(&sets)
}

/// Issue 39's settings: the critics read the DPT features (`sac.critic_features`), the features are any of the
/// state / action / query outputs (`sac.features`), the actor may read them alone (`sac.actor_obs = false`). The
/// networks' inputs have the widths these imply, the actor's gradient through critics that read features matches
/// finite differences, and a run is a function of its seed and settings.
#[test]
fn dpt_features_can_feed_the_critics_and_be_any_of_the_outputs() {
    let ds = 24;
    let da = 6;
    for (extra, feat, actor_in, critic_in) in [
        (vec![], 32, 32 + ds, ds + da),
        (vec!["sac.critic_features=true"], 32, 32 + ds, 32 + ds + da),
        (
            vec!["sac.features=[\"query\"]", "sac.critic_features=true"],
            16,
            16 + ds,
            16 + ds + da,
        ),
        (
            vec![
                "sac.features=[\"state\", \"action\", \"query\"]",
                "sac.actor_obs=false",
            ],
            48,
            48,
            ds + da,
        ),
    ] {
        let cfg = dpt_config(&extra);
        let sac = Sac::new(cfg.clone(), None).unwrap();
        assert_eq!(sac.actor.d_in(), actor_in, "{extra:?}");
        assert_eq!(sac.q[0].d_in(), critic_in, "{extra:?}");
        assert_eq!(sac.critic_state_dim(), critic_in - da, "{extra:?}");
        assert_eq!(cfg.feat_width(), feat);
        // The defaults are left out of the written configuration, and what it writes reads back the same.
        let text = cfg.to_toml();
        assert_eq!(
            text.contains("critic_features"),
            extra.iter().any(|e| e.contains("critic_features"))
        );
        assert_eq!(SacRunConfig::parse(&text, &[]).unwrap(), cfg);
    }
    // The actor's gradient through critics that read the features: finite differences.
    let sac = Sac::new(
        dpt_config(&[
            "sac.critic_features=true",
            "actor.mlp.hidden=[8, 8]",
            "critic.hidden=[8, 8]",
        ]),
        None,
    )
    .unwrap();
    let mut rng = RandomState::new(5);
    let cs = sac.critic_state_dim();
    let mut b = random_batch(6, cs, da, &mut rng, 0.0);
    b.actor_in = (0..6 * sac.actor.d_in())
        .map(|_| rng.uniform(-1.0, 1.0) as f32)
        .collect();
    let eps = normals(6 * da, &mut rng);
    let g = actor_loss_grad(&sac, &sac.actor, &b, &eps).1;
    // A small step: the 56 inputs make a ReLU kink within 1e-2 of a first-layer weight likely.
    let h = 1e-3f32;
    for i in (0..sac.actor.params.len()).step_by(11) {
        let (mut p, mut m) = (sac.actor.clone(), sac.actor.clone());
        p.params[i] += h;
        m.params[i] -= h;
        let num = (actor_loss_grad(&sac, &p, &b, &eps).0 - actor_loss_grad(&sac, &m, &b, &eps).0)
            / (2.0 * h as f64);
        assert!(
            (num - g[i] as f64).abs() < 5e-3 * (1.0 + num.abs()),
            "parameter {i}: numeric {num}, analytic {}",
            g[i]
        );
    }
    // Same seed, same run; the critics' features change it.
    let run = |extra: &[&str]| {
        let mut sac = Sac::new(dpt_config(extra), None).unwrap();
        while sac.steps < sac.cfg.total_steps {
            sac.iterate().unwrap();
        }
        (sac.actor.params.clone(), sac.q[0].params.clone())
    };
    let a = run(&[
        "sac.critic_features=true",
        "sac.features=[\"state\", \"query\"]",
    ]);
    assert_eq!(
        a,
        run(&[
            "sac.critic_features=true",
            "sac.features=[\"state\", \"query\"]"
        ])
    );
    assert_ne!(a.0, run(&["sac.features=[\"state\", \"query\"]"]).0);
    // Refused by name: features for the MLP actor, a repeated or empty feature list.
    for (sets, key) in [
        (vec!["sac.critic_features=true"], "DPT actor"),
        (vec!["sac.actor_obs=false"], "DPT actor"),
    ] {
        let sets: Vec<String> = sets.into_iter().map(String::from).collect();
        let e = SacRunConfig::parse(bsp_agents::sac::preset("walker-stand").unwrap(), &sets)
            .unwrap_err()
            .to_string();
        assert!(e.contains(key), "{sets:?}: {e}");
    }
    for f in ["[]", "[\"state\", \"state\"]"] {
        let e = std::panic::catch_unwind(|| dpt_config(&[&format!("sac.features={f}")]));
        assert!(e.is_err(), "{f}");
    }
}

/// `finetune.replay_init`: the replay starts with the data's transitions, each reward the run's task's own for the
/// state reached (relabelled), actions and observations as recorded, none terminal for the suite's tasks; the
/// capacity grows by them; the normaliser takes their observations. Refused: a body instead of a task, another
/// body's data, a second fill.
#[test]
fn the_replay_starts_filled_with_relabelled_transitions() {
    let data = bsp_data::record::record_random("walker", 1500, 3, |_| {}).unwrap();
    let n: usize = data.episodes.iter().map(|e| e.steps()).sum();
    for extra in [
        vec!["sac.obs_norm=true", "finetune.replay_init=\"/some/run\""],
        vec![
            "finetune.replay_init=\"/some/run\"",
            "sac.critic_features=true",
            "actor.kind=\"dpt\"",
            "sac.obs_norm=true",
            "finetune.init=\"random\"",
            "actor.history=4",
            "actor.dpt={ d_model = 16, layers = 1, heads = 2 }",
        ],
    ] {
        let mut cfg = config(&extra);
        cfg.env.task = "walker-run".into();
        let mut sac = Sac::new(cfg.clone(), None).unwrap();
        assert_eq!(sac.prefill(&data).unwrap(), n);
        assert_eq!(sac.replay.len, n);
        assert!(sac.replay.cap >= n + 400);
        assert_eq!(sac.normalizer.stats.count as usize, n + data.episodes.len());
        let mut i = 0;
        for e in &data.episodes {
            let r = e.relabel(bsp_env::TaskId::WalkerRun).unwrap();
            for t in 0..e.steps() {
                assert_eq!(sac.replay.rewards[i].to_bits(), (r[t] as f32).to_bits());
                assert_eq!(&sac.replay.obs[i * 24..(i + 1) * 24], e.obs_at(t));
                assert_eq!(&sac.replay.next_obs[i * 24..(i + 1) * 24], e.obs_at(t + 1));
                assert_eq!(&sac.replay.actions[i * 6..(i + 1) * 6], e.action_at(t));
                assert_eq!(sac.replay.terminal[i], 0.0);
                i += 1;
            }
        }
        // The run goes on from there, and is a function of its seed.
        sac.iterate().unwrap();
        let e = sac.prefill(&data).unwrap_err().to_string();
        assert!(e.contains("before the first step"), "{e}");
        let mut again = Sac::new(cfg.clone(), None).unwrap();
        again.prefill(&data).unwrap();
        again.iterate().unwrap();
        assert_eq!(again.actor.params, sac.actor.params);
    }
    let e = SacRunConfig::parse(
        bsp_agents::sac::preset("walker-stand").unwrap(),
        &[
            "env.task=\"walker\"".into(),
            "finetune.replay_init=\"/x\"".into(),
        ],
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("env.task must be a task"), "{e}");
    let e = SacRunConfig::parse(
        bsp_agents::sac::preset("walker-stand").unwrap(),
        &["finetune.replay_init=\"pretraining\"".into()],
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("finetune.init"), "{e}");
    let cheetah = bsp_data::record::record_random("cheetah-run", 50, 3, |_| {}).unwrap();
    let mut cfg = config(&["finetune.replay_init=\"/some/run\""]);
    cfg.env.task = "walker-run".into();
    let e = Sac::new(cfg, None)
        .unwrap()
        .prefill(&cheetah)
        .unwrap_err()
        .to_string();
    assert!(e.contains("wide"), "{e}");
}

/// A stand-in pretraining run: `dir/dpt/` with a small residual DPT of random weights and a normaliser fitted to
/// random walker-sized observations (what [`bsp_agents::model::BodyModel::load`] reads).
fn fake_pretraining(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("bsp-model-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = bsp_nn::DptConfig {
        d_model: 16,
        layers: 1,
        heads: 2,
        next_state_residual: true,
        ..bsp_nn::DptConfig::new(24, 6)
    };
    let mut net = bsp_nn::host::dpt::HostDpt::new(&cfg).unwrap();
    let mut rng = RandomState::new(3);
    net.params
        .iter_mut()
        .for_each(|p| *p = rng.uniform(-0.3, 0.3) as f32);
    net.save(&dir.join("dpt")).unwrap();
    // Fitted to walker's own states under random actions, as stage 1's normaliser is to its explorer's.
    let data = bsp_data::record::record_random("walker", 300, 1, |_| {}).unwrap();
    let mut n = bsp_core::ObsNormalizer::new(24, Some(10.0), 1e-8).unwrap();
    for e in &data.episodes {
        for t in 0..=e.steps() {
            let x: Vec<f64> = e.obs_at(t).iter().map(|&v| v as f64).collect();
            n.update(&x);
        }
    }
    n.save(&dir.join("dpt").join("normalizer.json")).unwrap();
    dir
}

fn model_config(run: &std::path::Path, extra: &[&str]) -> SacRunConfig {
    let model = format!("finetune.model={:?}", run.display().to_string());
    let mut sets = vec![
        "sac.obs_norm=true",
        model.as_str(),
        "finetune.model_every=100",
        "finetune.model_rollouts=50",
        "finetune.model_keep=2",
        "finetune.model_history=4",
    ];
    sets.extend_from_slice(extra);
    config(&sets)
}

/// The replay's links: each transition's previous one in its episode, through interleaved envs and overwriting.
#[test]
fn replay_links_lead_back_through_an_episode_until_it_starts_or_is_overwritten() {
    let mut rb = bsp_agents::sac::Replay::linked(6, 1, 1, 0);
    // Two envs pushed in turn (gap 2); env 1's episode restarts at its third step.
    for (t, gap) in [(0, 0), (0, 0), (1, 2), (1, 2), (2, 2), (2, 0), (3, 2)] {
        rb.push(&[t as f32], &[0.0], 0.0, false, &[0.0], &[], &[], gap);
    }
    // Slots after 7 pushes into 6: slot 0 holds push 6 (env 0, t 3), slot 1 push 1 (env 1, t 0), ...
    assert_eq!(rb.prev(0), Some(4));
    assert_eq!(rb.prev(4), Some(2));
    // Push 0 (env 0's start) was overwritten by push 6: the chain ends at push 2.
    assert_eq!(rb.prev(2), None);
    assert_eq!(rb.prev(5), None);
    assert_eq!(rb.prev(3), Some(1));
    assert_eq!(rb.prev(1), None);
    let plain = bsp_agents::sac::Replay::new(6, 1, 1, 0);
    assert!(plain.gap.is_empty());
}

/// `finetune.model`: every `model_every` transitions a generation of `model_rollouts` imagined transitions lands
/// in the pool, which keeps `model_keep` generations; each is the DPT's next-state prediction for a real replay
/// state's history window with the policy's action appended (checked against the DPT run here on windows built
/// from the replay's own order), scored by the reward model; batches take `model_ratio` of their rows from it; a
/// run is a function of its seed.
#[test]
fn the_body_model_imagines_what_its_dpt_predicts_from_real_histories() {
    let run = fake_pretraining("imagine");
    let mut sac = Sac::new(model_config(&run, &["env.task=\"walker-run\""]), None).unwrap();
    while sac.steps < 400 {
        sac.iterate().unwrap();
    }
    // Generations at transitions 101, 201 and 301; the pool keeps the last two.
    let m = sac.model.as_mut().unwrap();
    assert_eq!(m.generations, 3);
    assert_eq!((m.pool.len, m.pool.pos), (100, 50));
    assert!(m.stats.error_ratio.is_finite() && m.stats.error_ratio > 0.0);
    let pool3 = m.pool.next_obs.clone();
    // One more now, under this normaliser and reward model (the reward model's inputs are SAC-normalised): it
    // overwrites the oldest generation, slots 50..100.
    m.last_at = 0;
    sac.imagine().unwrap();
    let m = sac.model.as_ref().unwrap();
    assert_eq!((m.generations, m.pool.len, m.pool.pos), (4, 100, 0));
    let net = bsp_nn::host::dpt::HostDpt::load(&run.join("dpt")).unwrap();
    let norm = bsp_core::ObsNormalizer::load(&run.join("dpt").join("normalizer.json"), 24).unwrap();
    let mnorm = |x: &[f32]| -> Vec<f32> {
        let mut v: Vec<f64> = x.iter().map(|&a| a as f64).collect();
        norm.normalize(&mut v);
        v.into_iter().map(|a| a as f32).collect()
    };
    let (ds, da, l) = (24, 6, 4);
    let mut ws = bsp_nn::host::dpt::Workspace::new(1);
    // The newest generation (one episode of 400 steps so far, n_envs 1: replay slot t is step t).
    for k in 50..100 {
        let obs = &m.pool.obs[k * ds..(k + 1) * ds];
        let t = (0..sac.replay.len)
            .find(|&i| &sac.replay.obs[i * ds..(i + 1) * ds] == obs)
            .expect("an imagined start is a replay state");
        let v = (t + 1).min(l);
        let mut states = vec![0.0f32; l * ds];
        let mut actions = vec![0.0f32; l * da];
        for j in 0..v {
            let s = t + 1 - v + j;
            let row = l - v + j;
            states[row * ds..(row + 1) * ds]
                .copy_from_slice(&mnorm(&sac.replay.obs[s * ds..(s + 1) * ds]));
            let a = if j + 1 < v {
                &sac.replay.actions[s * da..(s + 1) * da]
            } else {
                &m.pool.actions[k * da..(k + 1) * da]
            };
            actions[row * da..(row + 1) * da].copy_from_slice(a);
        }
        let valid = [v];
        let win = bsp_nn::host::dpt::Windows {
            len: l,
            states: &states,
            actions: &actions,
            valid: &valid,
            mask: None,
        };
        let mut z: Vec<f64> = net
            .next_state_prediction(&mut ws, &win)
            .iter()
            .map(|&p| (p as f64).clamp(-10.0, 10.0))
            .collect();
        norm.denormalize(&mut z);
        for (got, want) in m.pool.next_obs[k * ds..(k + 1) * ds].iter().zip(&z) {
            assert!(
                (*got as f64 - want).abs() <= 1e-4 * (1.0 + want.abs()),
                "imagined next state {got} against the DPT's {want}"
            );
        }
        let mut x = sac.batch_from(&m.pool, &[k]).next_obs;
        x.extend_from_slice(&m.pool.actions[k * da..(k + 1) * da]);
        let r = m.reward.output(&x)[0];
        assert!((r - m.pool.rewards[k]).abs() <= 1e-5 * (1.0 + r.abs()));
        assert_eq!(m.pool.terminal[k], 0.0);
    }
    // model_ratio 0.5 of batch 32: 16 rows are imagined (their actions are the pool's, the replay's are not).
    let b = sac.sample_batch();
    let from_pool = b
        .actions
        .chunks_exact(da)
        .filter(|a| m_actions(&sac).iter().any(|p| p == a))
        .count();
    assert_eq!(from_pool, 16);
    let mut again = Sac::new(model_config(&run, &["env.task=\"walker-run\""]), None).unwrap();
    while again.steps < 400 {
        again.iterate().unwrap();
    }
    assert_eq!(again.actor.params, sac.actor.params);
    assert_eq!(again.model.as_ref().unwrap().pool.next_obs, pool3);
    let _ = std::fs::remove_dir_all(&run);
}

fn m_actions(sac: &Sac) -> Vec<Vec<f32>> {
    sac.model
        .as_ref()
        .unwrap()
        .pool
        .actions
        .chunks_exact(6)
        .map(<[f32]>::to_vec)
        .collect()
}

/// `finetune.model_lr`: the body model keeps learning the task's transitions, so its one-step error on the newest
/// ones (measured before it trains on them) ends below the same model's left frozen; `model_init = "random"`
/// starts it from other weights than the run's.
#[test]
fn the_body_model_keeps_learning_with_a_learning_rate() {
    let run = fake_pretraining("learn");
    let go = |extra: &[&str]| {
        let mut sets = vec![
            "finetune.model_init=\"random\"",
            "finetune.model_every=50",
            "total_steps=600",
        ];
        sets.extend_from_slice(extra);
        let mut sac = Sac::new(model_config(&run, &sets), None).unwrap();
        let start = sac.model.as_ref().unwrap().net.params.clone();
        let mut last = None;
        while sac.steps < 600 {
            last = sac.iterate().unwrap().model_error_ratio;
        }
        let end = sac.model.as_ref().unwrap().net.params.clone();
        (start, end, last.unwrap())
    };
    let (start, end, trained) = go(&["finetune.model_lr=3e-3", "finetune.model_updates=40"]);
    let (fstart, fend, frozen) = go(&[]);
    let pre = bsp_nn::host::dpt::HostDpt::load(&run.join("dpt")).unwrap();
    assert_ne!(start, pre.params);
    assert_eq!(start, fstart);
    assert_eq!(fstart, fend);
    assert_ne!(end, start);
    assert!(
        trained < 0.9 * frozen,
        "one-step error over copy-last: trained {trained}, frozen {frozen}"
    );
    let _ = std::fs::remove_dir_all(&run);
}

/// Bad body-model settings are refused, each naming the key and the fix.
#[test]
fn bad_body_model_settings_are_refused_by_name() {
    let base = bsp_agents::sac::preset("walker-stand").unwrap();
    let parse = |sets: &[&str]| {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        SacRunConfig::parse(base, &sets).map(|_| ())
    };
    for (sets, want) in [
        (vec!["finetune.model_ratio=0.5"], "need finetune.model"),
        (
            vec!["finetune.model=\"/r\"", "finetune.model_ratio=1.0"],
            "finetune.model_ratio must be in (0, 1)",
        ),
        (
            vec!["finetune.model=\"/r\"", "finetune.model_horizon=0"],
            "finetune.model_horizon must be at least 1",
        ),
        (
            vec!["finetune.model=\"/r\"", "finetune.model_lr=-1.0"],
            "finetune.model_lr must be a positive number",
        ),
        (
            vec!["finetune.model=\"/r\"", "finetune.model_updates=3"],
            "needs finetune.model_lr",
        ),
        (
            vec!["finetune.model=\"/r\"", "finetune.model_init=\"fresh\""],
            "finetune.model_init must be",
        ),
        (
            vec!["finetune.model=\"random\""],
            "finetune.model_init = \"random\"",
        ),
        (vec!["finetune.model=\"pretraining\""], "finetune.init"),
    ] {
        let e = parse(&sets).unwrap_err().to_string();
        assert!(e.contains(want), "{sets:?}: {e}");
    }
    let e = Sac::new(config(&["finetune.model=\"/no/such/run\""]), None)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("finetune.model") && e.contains("/no/such/run"),
        "{e}"
    );
    let run = fake_pretraining("refuse");
    let e = Sac::new(model_config(&run, &["env.task=\"cheetah-run\""]), None)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("this task's body"), "{e}");
    for extra in [
        vec![
            "actor.kind=\"dpt\"",
            "sac.obs_norm=true",
            "finetune.init=\"random\"",
        ],
        vec!["algo=\"ddpg\""],
    ] {
        let mut sets = vec!["finetune.model=\"/r\""];
        sets.extend(extra);
        let e = parse(&sets).unwrap_err().to_string();
        assert!(e.contains("MLP actor"), "{e}");
    }
    let ppo = bsp_agents::config::RunConfig::parse(
        bsp_agents::config::preset("walker-stand").unwrap(),
        &["finetune.model=\"/r\"".into()],
    );
    let e = ppo.err().unwrap().to_string();
    assert!(e.contains("SAC's"), "{e}");
    let _ = std::fs::remove_dir_all(&run);
}
