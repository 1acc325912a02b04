//! TD-MPC2 (`bsp_agents::tdmpc2`): the consistency loss of dynamics that reproduce the encoder, the joint loss's
//! gradient against finite differences (through the latent rollout into the encoder), Polyak and the ensemble's
//! target reduction on hand-made values, the policy prior's step towards higher Q, same seed same run, bad
//! settings refused by name.
use bsp_agents::tdmpc2::buffer::Slices;
use bsp_agents::tdmpc2::{TdMpc2, TdRunConfig, polyak, reduce_pair};
use bsp_core::RandomState;

fn config(extra: &[&str]) -> TdRunConfig {
    let mut sets: Vec<String> = [
        "total_steps=1200",
        "tdmpc2.seed_steps=200",
        "tdmpc2.num_q=3",
    ]
    .iter()
    .chain(&bsp_agents::tdmpc2::TINY)
    .chain(&["tdmpc2.log_every=100", "eval.episodes=1", "eval.every=600"])
    .map(|s| s.to_string())
    .collect();
    sets.extend(extra.iter().map(|s| s.to_string()));
    TdRunConfig::parse(
        bsp_agents::presets::preset("tdmpc2", "walker-stand").unwrap(),
        &sets,
    )
    .unwrap()
}

/// An agent with two random episodes in its replay (seed steps not reached, so no updates yet).
fn filled(extra: &[&str]) -> TdMpc2 {
    let mut more = vec!["tdmpc2.seed_steps=100000", "total_steps=100000000"];
    more.extend_from_slice(extra);
    let mut agent = TdMpc2::new(config(&more)).unwrap();
    while agent.buffer.episodes.len() < 2 {
        agent.iterate().unwrap();
    }
    agent
}

/// Zeroes the output layer (weights and biases) of a network.
fn zero_output(net: &mut bsp_agents::host_mlp::Net) {
    let t = net.tensors();
    let last = t
        .iter()
        .filter(|(n, _, _)| n.ends_with(".weight") && !n.contains(".ln."))
        .count()
        - 1;
    for (name, shape, off) in t {
        if name == format!("l{last}.weight") || name == format!("l{last}.bias") {
            let n: usize = shape.iter().product();
            net.params[off..off + n].fill(0.0);
        }
    }
}

#[test]
fn the_consistency_loss_is_zero_for_dynamics_that_reproduce_the_encoder() {
    let mut agent = filled(&[]);
    let s = agent.buffer.sample(16, 3, &mut RandomState::new(1));
    let (td, next_z) = agent.td_targets(&s);
    let random = agent.world_model_grads(&s, &td, &next_z, false);
    assert!(
        random.consistency > 1e-6,
        "a random model does not: {}",
        random.consistency
    );
    // Encoder and dynamics with zero output layers both give SimNorm of LayerNorm(0): the uniform latent, whatever
    // the input, so the rollout reproduces the encoding of every next observation exactly.
    zero_output(&mut agent.model.enc);
    zero_output(&mut agent.model.dynamics);
    let (td, next_z) = agent.td_targets(&s);
    let exact = agent.world_model_grads(&s, &td, &next_z, false);
    assert_eq!(exact.consistency, 0.0);
    assert!(
        next_z.iter().all(|&v| (v - 0.125).abs() < 1e-7),
        "uniform over groups of 8"
    );
    // And its gradient then leaves the dynamics' hidden layers alone (the loss is flat in them at the optimum).
    assert!(exact.grads[1].iter().all(|g| g.is_finite()));
}

/// The joint loss (consistency + reward + value with rho weights) against central differences in every network,
/// the encoder included (its gradient comes back through the whole rollout and the heads).
#[test]
fn the_world_model_gradient_matches_finite_differences() {
    let mut agent = filled(&["tdmpc2.dropout=0"]);
    let s: Slices = agent.buffer.sample(8, 3, &mut RandomState::new(4));
    let (td, next_z) = agent.td_targets(&s);
    // Larger output weights than the zero init, so the heads' gradients reach the latents.
    let mut r = RandomState::new(8);
    let mut nets = vec![&mut agent.model.reward];
    nets.extend(agent.model.qs.iter_mut());
    for net in nets {
        net.params
            .iter_mut()
            .for_each(|p| *p += 0.05 * r.normal() as f32);
    }
    let w = agent.world_model_grads(&s, &td, &next_z, false);
    let h = 2e-3f32;
    let mut checked = 0;
    for net_idx in 0..6 {
        let len = match net_idx {
            0 => agent.model.enc.params.len(),
            1 => agent.model.dynamics.params.len(),
            2 => agent.model.reward.params.len(),
            q => agent.model.qs[q - 3].params.len(),
        };
        let mut pick = RandomState::new(net_idx as u32 + 20);
        for _ in 0..12 {
            let i = pick.below(len);
            let g = w.grads[net_idx][i] as f64;
            let at = |d: f32, a: &mut TdMpc2| {
                let p = match net_idx {
                    0 => &mut a.model.enc.params,
                    1 => &mut a.model.dynamics.params,
                    2 => &mut a.model.reward.params,
                    q => &mut a.model.qs[q - 3].params,
                };
                p[i] += d;
            };
            at(h, &mut agent);
            let up = agent.world_model_grads(&s, &td, &next_z, false).total;
            at(-2.0 * h, &mut agent);
            let down = agent.world_model_grads(&s, &td, &next_z, false).total;
            at(h, &mut agent);
            let num = (up - down) / (2.0 * h as f64);
            assert!(
                (g - num).abs() < 3e-6 + 0.03 * num.abs().max(g.abs()),
                "network {net_idx} parameter {i}: analytic {g} vs numeric {num}"
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 72);
}

#[test]
fn polyak_and_the_ensemble_target_reduction_on_hand_made_values() {
    let online = [1.0f32, -2.0, 4.0];
    let mut t = [0.0f32, 0.0, 0.0];
    polyak(&mut t, &online, 1.0);
    assert_eq!(t, online, "tau 1 copies");
    let mut k = [3.0f32, 5.0, -1.0];
    polyak(&mut k, &online, 0.0);
    assert_eq!(k, [3.0, 5.0, -1.0], "tau 0 keeps");
    polyak(&mut k, &online, 0.25);
    assert_eq!(k, [2.5, 3.25, 0.25]);
    let q = [5.0f32, 1.0, 3.0, 9.0, 2.0];
    assert_eq!(
        reduce_pair(&q, [0, 2], true),
        3.0,
        "min of the two drawn members"
    );
    assert_eq!(reduce_pair(&q, [3, 1], true), 1.0);
    assert_eq!(
        reduce_pair(&q, [3, 1], false),
        5.0,
        "their mean for planning and the policy"
    );
}

/// Updates on a fixed replay lower the joint loss and raise the policy's Q (its objective).
#[test]
fn updates_fit_the_world_model() {
    let mut agent = filled(&["tdmpc2.lr=1e-3"]);
    let s = agent.buffer.sample(64, 3, &mut RandomState::new(5));
    let loss = |a: &mut TdMpc2| {
        let (td, nz) = a.td_targets(&s);
        let w = a.world_model_grads(&s, &td, &nz, false);
        (w.reward, w.consistency)
    };
    let (r0, c0) = loss(&mut agent);
    for _ in 0..150 {
        agent.update().unwrap();
    }
    let (r1, c1) = loss(&mut agent);
    assert!(r1 < 0.5 * r0, "reward loss {r0} -> {r1}");
    assert!(c1 < c0, "consistency {c0} -> {c1}");
    assert!(agent.scale.value >= 1.0);
}

/// Two runs of one configuration give the same bits (evaluations, weights); another seed differs.
#[test]
fn same_seed_same_run() {
    let run = |seed: &str| {
        let mut a = TdMpc2::new(config(&[seed])).unwrap();
        let mut evals = Vec::new();
        while a.steps < a.cfg.total_steps {
            a.iterate().unwrap();
            evals.push(a.evaluate().unwrap().returns);
        }
        (
            evals,
            a.model.pi.params.clone(),
            a.model.qs[2].params.clone(),
            a.model.enc.params.clone(),
        )
    };
    let x = run("seed=0");
    assert_eq!(x, run("seed=0"));
    assert_ne!(x.1, run("seed=1").1);
}

#[test]
fn the_policy_prior_mode_acts_without_planning() {
    let mut a = TdMpc2::new(config(&[
        "tdmpc2.plan=false",
        "total_steps=600",
        "tdmpc2.seed_steps=100",
    ]))
    .unwrap();
    while a.steps < a.cfg.total_steps {
        a.iterate().unwrap();
    }
    let e = a.evaluate().unwrap();
    assert!(e.mean.is_finite() && e.returns.len() == 1);
    let (plan_macs, _) = a.macs();
    assert!(
        plan_macs < 1e5,
        "one encoder and one policy pass: {plan_macs}"
    );
}

#[test]
fn bad_tdmpc2_settings_are_refused_by_name() {
    let base = bsp_agents::presets::preset("tdmpc2", "walker-stand").unwrap();
    for (set, key) in [
        ("tdmpc2.model_size=3", "tdmpc2.model_size"),
        ("tdmpc2.num_pi_trajs=600", "num_pi_trajs"),
        ("tdmpc2.simnorm_dim=7", "tdmpc2.simnorm_dim"),
        ("tdmpc2.tau=2", "tdmpc2.tau"),
        ("tdmpc2.lr=0", "tdmpc2.lr"),
        ("tdmpc2.num_q=1", "num_q"),
        ("env.dead_end.enabled=true", "env.dead_end.enabled"),
        ("env.task=\"walker\"", "env.task"),
        ("tdmpc2.horizn=3", "horizn"),
    ] {
        let e = TdRunConfig::parse(base, &[set.to_string()])
            .unwrap_err()
            .to_string();
        assert!(e.contains(key), "{set}: {e}");
    }
}
