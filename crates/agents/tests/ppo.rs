//! PPO on a toy task (act = -observation; 20-step episodes truncated by a time limit): it learns within seconds,
//! the same seed gives the same metrics, and DPT actors and the regularisers run through the same loop.
use bsp_agents::{Ppo, RunConfig};
use bsp_core::RandomState;
use bsp_env::{Body, Env, EnvError, EnvSpec, Info, Reset, TaskId, Transition, VecEnv};
use burn::tensor::Device;

struct Mirror {
    spec: EnvSpec,
    rng: RandomState,
    x: f64,
    t: usize,
}

impl Mirror {
    fn new(seed: u32) -> Self {
        Self {
            spec: EnvSpec {
                body: Body::Walker,
                obs_parts: vec![("x", 1)],
                obs_dim: 1,
                act_dim: 1,
                action_low: vec![-1.0],
                action_high: vec![1.0],
                control_timestep: 0.025,
                time_limit: 20,
            },
            rng: RandomState::new(seed),
            x: 0.0,
            t: 0,
        }
    }
    fn info(&self, end: bool) -> Info {
        Info {
            task: TaskId::WalkerStand,
            end: end.then_some(bsp_env::EndReason::TimeLimit),
        }
    }
}

impl Env for Mirror {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: Option<u32>) -> Result<Reset, EnvError> {
        if let Some(s) = seed {
            self.rng = RandomState::new(s);
        }
        self.x = self.rng.uniform(-0.8, 0.8);
        self.t = 0;
        Ok(Reset {
            obs: vec![self.x],
            info: self.info(false),
        })
    }
    fn step(&mut self, action: &[f64]) -> Result<Transition, EnvError> {
        let reward = 1.0 - (action[0] + self.x).abs();
        self.t += 1;
        self.x = self.rng.uniform(-0.8, 0.8);
        let end = self.t >= 20;
        Ok(Transition {
            obs: vec![self.x],
            reward,
            reward_inputs: Vec::new(),
            terminated: false,
            truncated: end,
            info: self.info(end),
        })
    }
}

fn envs(n: usize, base: u32) -> VecEnv {
    let v: Vec<Box<dyn Env>> = (0..n)
        .map(|i| Box::new(Mirror::new(base + i as u32)) as Box<dyn Env>)
        .collect();
    VecEnv::new(v, 1).unwrap()
}

fn config(sets: &[&str]) -> RunConfig {
    let mut all = vec![
        "ppo.n_envs=4",
        "ppo.n_steps=64",
        "ppo.minibatch_size=64",
        "ppo.epochs=4",
        "ppo.lr=0.003",
        "ppo.threads=1",
        "eval.episodes=4",
        "ppo.reward_norm=false",
        "actor.mlp.hidden=[32]",
        "critic.hidden=[32]",
    ];
    all.extend_from_slice(sets);
    let sets: Vec<String> = all.iter().map(|s| s.to_string()).collect();
    RunConfig::parse("total_steps = 12288\n", &sets).unwrap()
}

fn ppo(cfg: RunConfig) -> Ppo {
    let (n, k) = (cfg.ppo.n_envs, cfg.eval.episodes);
    Ppo::with_envs(
        cfg,
        envs(n, 1),
        envs(k, 1000),
        Device::flex().autodiff(),
        None,
    )
    .unwrap()
}

#[test]
fn ppo_learns_the_toy_task_within_seconds() {
    let mut p = ppo(config(&[]));
    let before = p.evaluate().unwrap().mean;
    train_and_check_it_learned(&mut p, before, "tensor engine");
}

/// Trains `p` to its budget and checks its eval return rose from `before` to near the optimum.
fn train_and_check_it_learned(p: &mut Ppo, before: f64, what: &str) {
    while p.steps < p.cfg.total_steps {
        p.iterate().unwrap();
    }
    let after = p.evaluate().unwrap().mean;
    // Random-init policy: ~20 * (1 - E|x|) = 12; acting a = -x exactly gives 20.
    assert!(
        after > 17.0 && after > before + 4.0,
        "{what}: eval return {before:.2} -> {after:.2}"
    );
}

#[test]
fn host_engine_learns_the_toy_task_and_computes_the_tensor_engines_update() {
    // The first iteration from the same seed: same rollout up to the last bits of the means, so the logged losses
    // agree closely (they are not bit-identical: other summation order).
    let sets = [
        "ppo.smooth_coef=0.1",
        "ppo.ent_coef=0.01",
        "ppo.clip_range_vf=0.2",
    ];
    let mut tensor = ppo(config(&sets));
    let mut all = sets.to_vec();
    all.push("ppo.engine=\"host\"");
    let mut host = ppo(config(&all));
    let before = host.evaluate().unwrap().mean;
    let (a, b) = (tensor.iterate().unwrap(), host.iterate().unwrap());
    assert_same_update(&a, &b, &[], "tensor vs host");
    train_and_check_it_learned(&mut host, before, "host engine");
}

/// Two engines' first iterations from one seed: every logged loss, the gradient norm, the log-std and `extra` within
/// 1e-3 (relative to 1 + |x|), and the same number of minibatches.
fn assert_same_update(
    a: &bsp_agents::UpdateStats,
    b: &bsp_agents::UpdateStats,
    extra: &[(&str, f64, f64)],
    what: &str,
) {
    let logged = [
        ("policy_loss", a.policy_loss, b.policy_loss),
        ("value_loss", a.value_loss, b.value_loss),
        ("entropy_loss", a.entropy_loss, b.entropy_loss),
        ("smoothness_loss", a.smoothness_loss, b.smoothness_loss),
        ("approx_kl", a.approx_kl, b.approx_kl),
        ("grad_norm", a.grad_norm, b.grad_norm),
        ("log_std_mean", a.log_std_mean, b.log_std_mean),
    ];
    for &(name, x, y) in logged.iter().chain(extra) {
        assert!(
            (x - y).abs() <= 1e-3 * (1.0 + x.abs()),
            "{what}, {name}: {x} vs {y}"
        );
    }
    assert_eq!(a.minibatches, b.minibatches, "{what}: minibatches");
}

#[test]
fn host_engine_refuses_the_dpt_actor() {
    let sets: Vec<String> = ["ppo.engine=\"host\"", "actor.kind=\"dpt\""]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let err = RunConfig::parse("total_steps = 1000\n", &sets)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("ppo.engine") && err.contains("tensor"),
        "{err}"
    );
}

#[test]
fn same_seed_gives_the_same_metrics_and_another_seed_does_not() {
    for engine in ["tensor", "host"] {
        same_seed_same_metrics(engine);
    }
}

fn same_seed_same_metrics(engine: &str) {
    let engine = format!("ppo.engine=\"{engine}\"");
    let run = |seed: &str| {
        let mut p = ppo(config(&[
            seed,
            "ppo.smooth_coef=0.1",
            "ppo.ent_coef=0.01",
            "total_steps=512",
            &engine,
        ]));
        let mut lines = Vec::new();
        while p.steps < p.cfg.total_steps {
            lines.push(
                serde_json::to_string(&p.iterate().unwrap())
                    .unwrap()
                    .replace(|c: char| c == '\n', ""),
            );
        }
        // Timings are wall-clock; drop them.
        lines
            .iter()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                for k in ["sps", "collect_seconds", "update_seconds"] {
                    v.as_object_mut().unwrap().remove(k);
                }
                v.to_string()
            })
            .collect::<Vec<_>>()
    };
    let a = run("seed=3");
    assert_eq!(a, run("seed=3"));
    assert_ne!(a, run("seed=4"));
}

#[test]
fn dpt_actor_trains_through_the_same_loop_with_both_regularisers() {
    let mut p = ppo(config(&[
        "actor.kind=\"dpt\"",
        "actor.history=4",
        "actor.dpt.d_model=16",
        "actor.dpt.layers=1",
        "actor.dpt.heads=2",
        "actor.dpt.action_hidden=16",
        "ppo.smooth_coef=0.5",
        "ppo.ent_coef=0.01",
        "total_steps=512",
    ]));
    let mut last = None;
    while p.steps < p.cfg.total_steps {
        last = Some(p.iterate().unwrap());
    }
    let s = last.unwrap();
    assert!(
        s.smoothness_loss > 0.0 && s.approx_kl.is_finite() && s.grad_norm > 0.0,
        "{s:?}"
    );
    assert!(p.evaluate().unwrap().mean.is_finite());
}

#[test]
fn host_adam_clips_the_global_norm_and_takes_torch_steps() {
    use bsp_agents::burn_nets::{Activation, Mlp};
    use bsp_nn::optim::BurnAdam;
    use burn::optim::GradientsParams;
    use burn::tensor::{Tensor, TensorData};
    let device = Device::flex().autodiff();
    let m = bsp_nn::seeded(&device, 0, || {
        Mlp::new(3, &[5], 2, Activation::Tanh, 1.0, &device)
    });
    let x = Tensor::<2>::from_data(
        TensorData::new(vec![1.0f32, -2.0, 3.0, 0.5, 0.1, -1.0], [2, 3]),
        &device,
    );
    let grads_of = |m: &Mlp| {
        let loss = m.forward(x.clone()).powi_scalar(2).sum() * 100.0;
        GradientsParams::from_grads(loss.backward(), m)
    };
    let flat = Mlp::flat;
    // The norm is computed over all tensors together, before clipping.
    let mut g = grads_of(&m);
    let mut manual = 0.0f64;
    for l in &m.layers {
        for v in g
            .remove::<2>(l.weight.id)
            .unwrap()
            .into_data()
            .try_into_vec::<f32>()
            .unwrap()
        {
            manual += (v as f64).powi(2);
        }
        for v in g
            .remove::<1>(l.bias.as_ref().unwrap().id)
            .unwrap()
            .into_data()
            .try_into_vec::<f32>()
            .unwrap()
        {
            manual += (v as f64).powi(2);
        }
    }
    let before = flat(&m);
    let (m2, norm) = BurnAdam::new(1e-8).step(1e-3, m.clone(), grads_of(&m), Some(0.5));
    assert!(
        (norm - manual.sqrt()).abs() < 1e-3 * norm,
        "{norm} vs {}",
        manual.sqrt()
    );
    // Adam's first step moves every weight with a non-zero gradient by lr in the direction against it, whatever
    // the clip (scaling cancels in m / sqrt(v)).
    let after = flat(&m2);
    let moved: Vec<f32> = before
        .iter()
        .zip(&after)
        .map(|(a, b)| (a - b).abs())
        .collect();
    assert!(
        moved
            .iter()
            .filter(|&&d| d > 0.0)
            .all(|&d| (d - 1e-3).abs() < 2e-5),
        "{moved:?}"
    );
    assert!(moved.iter().filter(|&&d| d > 0.0).count() > 20);
    // And the updated module still trains: its parameters take gradients.
    let g2 = grads_of(&m2);
    assert!(g2.get::<2>(m2.layers[0].weight.id).is_some());
}

/// The DPT actor's settings of the tests (a small DPT, both regularisers, the mean pooling).
const DPT_ACTOR: [&str; 10] = [
    "actor.kind=\"dpt\"",
    "actor.history=4",
    "actor.dpt.d_model=16",
    "actor.dpt.layers=2",
    "actor.dpt.heads=2",
    "actor.dpt.action_hidden=16",
    "actor.pooling=\"mean\"",
    "ppo.smooth_coef=0.5",
    "ppo.ent_coef=0.01",
    "total_steps=512",
];

#[test]
fn dpt_actor_on_the_host_engine_computes_the_burn_engines_update_and_repeats_itself() {
    // The first iteration from the same seed: the same rollout up to the last bits of the means, so the logged
    // losses and the gradient norm agree closely; two threads as one.
    let run = |engine: &str, threads: &str| {
        let mut sets = DPT_ACTOR.to_vec();
        let engine = format!("actor.engine=\"{engine}\"");
        let threads = format!("ppo.threads={threads}");
        sets.push(&engine);
        sets.push(&threads);
        let mut p = ppo(config(&sets));
        let s = p.iterate().unwrap();
        let eval = p.evaluate().unwrap().mean;
        (s, eval)
    };
    let (a, ea) = run("burn", "1");
    for threads in ["1", "2"] {
        let (b, eb) = run("host", threads);
        let what = format!("DPT actor on burn vs host, {threads} threads");
        assert_same_update(&a, &b, &[("eval", ea, eb)], &what);
        // Same seed and thread count, same bits.
        let (c, ec) = run("host", threads);
        assert_eq!(
            (b.policy_loss, b.grad_norm, b.approx_kl, eb),
            (c.policy_loss, c.grad_norm, c.approx_kl, ec)
        );
    }
}
