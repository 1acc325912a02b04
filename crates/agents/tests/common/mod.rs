//! What the SAC tests share: a small walker-stand configuration, random batches and the actor loss's gradient.
use bsp_agents::host_mlp::Acts;
use bsp_agents::policy::{Clip, LogStdBounds};
use bsp_agents::sac::{Batch, Sac, SacRunConfig, squash};
use bsp_core::RandomState;

/// SB3's clamp of the log-std.
pub const HARD: LogStdBounds = LogStdBounds {
    min: -20.0,
    max: 2.0,
    clip: Clip::Hard,
};

pub fn config(extra: &[&str]) -> SacRunConfig {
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
    SacRunConfig::parse(
        bsp_agents::presets::preset("sac", "walker-stand").unwrap(),
        &sets,
    )
    .unwrap()
}

/// A batch of `n` random rows for an agent with `ds` observation and `da` action values.
pub fn random_batch(n: usize, ds: usize, da: usize, rng: &mut RandomState, terminal: f32) -> Batch {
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

pub fn normals(n: usize, rng: &mut RandomState) -> Vec<f32> {
    (0..n).map(|_| rng.normal() as f32).collect()
}

/// SAC's actor loss and gradient on `b` at noise `eps` with `actor` in place of `sac`'s (temperature 0.7).
pub fn actor_loss_grad(
    sac: &Sac,
    actor: &bsp_agents::host_mlp::Net,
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
