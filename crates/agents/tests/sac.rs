//! SAC (`bsp_agents::sac`): the twin-Q target, the temperature, the tanh log-prob and the actor's gradient checked
//! against their definitions, seeded replay sampling, a small problem learnt quickly, same seed same run.
#[allow(dead_code)]
mod common;
use bsp_agents::sac::{Batch, Sac, SacRunConfig, squash};
use bsp_core::RandomState;
use common::*;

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

/// The small problems' batch: 64 random terminal transitions rewarded `-sum (a - 0.3)^2`.
fn one_step_batch(ds: usize, da: usize, rng: &mut RandomState) -> Batch {
    let mut b = random_batch(64, ds, da, rng, 1.0);
    for i in 0..64 {
        b.rewards[i] = -b.actions[i * da..(i + 1) * da]
            .iter()
            .map(|a| (a - 0.3) * (a - 0.3))
            .sum::<f32>();
    }
    b
}

/// SAC or DDPG (`make`'s configuration) with 64 x 64 networks, the actor at rate `actor_lr` and the critics at
/// 1e-3: the small problems' agent.
fn small_agent(make: fn(&[&str]) -> SacRunConfig, actor_lr: &str) -> Sac {
    let lr = format!("sac.actor_lr={actor_lr}");
    let sets = [
        "actor.mlp.hidden=[64, 64]",
        "critic.hidden=[64, 64]",
        &lr,
        "sac.critic_lr=1e-3",
    ];
    Sac::new(make(&sets), None).unwrap()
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
    let loss = |actor: &bsp_agents::host_mlp::Net| {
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
    let mut sac = small_agent(ddpg_config, "1e-4");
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
        let b = one_step_batch(ds, da, &mut rng);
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
    let mut sac = small_agent(config, "1e-3");
    let (ds, da) = (sac.obs_dim(), sac.act_dim());
    let mut rng = RandomState::new(9);
    for _ in 0..600 {
        let b = one_step_batch(ds, da, &mut rng);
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
    let base = bsp_agents::presets::preset("sac", "walker-stand").unwrap();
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
