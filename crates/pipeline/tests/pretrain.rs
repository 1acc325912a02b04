//! Stage 1: the task reward never matters, DDPG's targets and noise are seeded, a killed run resumes bit-identically.
use bsp_agents::burn_nets::{Activation, Mlp};
use bsp_agents::ddpg::polyak;
use bsp_core::{RandomState, derive_seed};
use bsp_env::control::{Env, EnvSpec, Reset, Transition};
use bsp_env::{EnvError, VecEnv, load_model, model_dir};
use bsp_pipeline::PipelineError;
use bsp_pipeline::pretrain::{Event, PretrainConfig, Pretrainer, RoundMetrics, knn_entropy, run};
use burn::module::Module;
use burn::tensor::Device;
use std::path::Path;

/// A pretraining small enough for a test: 2 envs x 60 steps per round, a few updates of everything.
fn tiny(algo: &str, extra: &[&str]) -> PretrainConfig {
    let mut sets: Vec<String> = [
        &format!("algo={algo:?}"),
        "rounds=3",
        "collect.n_envs=2",
        "collect.n_steps=60",
        "ppo.epochs=2",
        "ppo.minibatch_size=40",
        "ddpg.updates_per_round=4",
        "ddpg.batch_size=16",
        "actor.hidden=[32]",
        "critic.hidden=[32]",
        // Short dead-end patience so the rule fires on some stuck walker.
        "env.dead_end.patience=20",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    sets.extend(bsp_pipeline::pretrain::TINY.iter().map(|s| s.to_string()));
    sets.extend(extra.iter().map(|s| s.to_string()));
    PretrainConfig::parse(
        bsp_agents::presets::preset("pretrain", "walker").unwrap(),
        &sets,
    )
    .unwrap()
}

/// The env with its task reward replaced by noise from its own stream.
struct NoisyReward {
    inner: Box<dyn Env>,
    rng: RandomState,
}

impl Env for NoisyReward {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: Option<u32>) -> Result<Reset, EnvError> {
        self.inner.reset(seed)
    }
    fn step(&mut self, action: &[f64]) -> Result<Transition, EnvError> {
        let mut t = self.inner.step(action)?;
        t.reward = self.rng.uniform(-100.0, 100.0);
        Ok(t)
    }
}

fn noisy_envs(cfg: &PretrainConfig, round: usize) -> Result<VecEnv, PipelineError> {
    // The same envs and seeds as `default_envs`, wrapped.
    let root = derive_seed(cfg.seed, "pretrain-envs", round as u64) as u64;
    let model = load_model(cfg.body()?, &model_dir())?;
    let envs = (0..cfg.collect.n_envs)
        .map(|i| {
            let inner = cfg
                .env
                .build(model.clone(), derive_seed(root, "env", i as u64))?;
            Ok(Box::new(NoisyReward {
                inner,
                rng: RandomState::new(1000 + i as u32 + round as u32),
            }) as Box<dyn Env>)
        })
        .collect::<Result<Vec<_>, PipelineError>>()?;
    Ok(VecEnv::new(envs, 1)?)
}

/// Metrics without wall times, as JSON text.
fn comparable(ms: &[RoundMetrics]) -> Vec<String> {
    ms.iter()
        .map(|m| {
            let mut v = serde_json::to_value(m).unwrap();
            v.as_object_mut().unwrap().remove("seconds");
            v.to_string()
        })
        .collect()
}

/// A safetensors file's tensors by name (the header's order is not fixed, so files are not compared as bytes).
fn tensors(path: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(n, t)| (n, t.data().to_vec()))
        .collect()
}

fn dpt_bytes(p: &Pretrainer, dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    bsp_nn::checkpoint::save(p.dpt(), &p.dpt_config, dir).unwrap();
    tensors(&dir.join("model.safetensors"))
}

#[test]
fn task_reward_replaced_by_noise_leaves_the_run_bit_identical() {
    let tmp = tempdir("noise");
    for algo in ["ppo", "ddpg"] {
        let mut runs = Vec::new();
        for noisy in [false, true] {
            let cfg = tiny(algo, &[]);
            let mut p = if noisy {
                Pretrainer::with_env_factory(cfg, Box::new(noisy_envs)).unwrap()
            } else {
                Pretrainer::new(cfg).unwrap()
            };
            let ms: Vec<RoundMetrics> = (0..2).map(|_| p.round().unwrap()).collect();
            let bytes = dpt_bytes(&p, &tmp.join(format!("{algo}-{noisy}")));
            let buffer: Vec<f32> = p
                .buffer()
                .episodes()
                .iter()
                .flat_map(|e| e.obs.iter().chain(&e.actions).chain(&e.rewards).copied())
                .collect();
            runs.push((comparable(&ms), bytes, buffer));
        }
        assert!(runs[0].0[0].contains("intrinsic_mean"));
        assert_eq!(
            runs[0].0, runs[1].0,
            "{algo}: metrics differ with a noisy task reward"
        );
        assert!(
            runs[0].1 == runs[1].1,
            "{algo}: DPT weights differ with a noisy task reward"
        );
        assert!(
            runs[0]
                .2
                .iter()
                .zip(&runs[1].2)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{algo}: buffers differ"
        );
    }
}

/// The full-observation ablation (spec 6.4a): with `env.reward_in_obs` the DPT's states carry the reward of the
/// step that led to them; `intrinsic.task_reward_weight` then reaches the explorer and nothing else: the first
/// round collects the same data and scores it the same (the policy has not moved yet), and only PPO's update sees
/// the task reward.
#[test]
fn the_full_observation_ablation_shows_the_reward_to_the_dpt_and_the_explorer() {
    let run = |w: &str| {
        let mut p = Pretrainer::new(tiny(
            "ppo",
            &[
                "env.reward_in_obs=true",
                &format!("intrinsic.task_reward_weight={w}"),
            ],
        ))
        .unwrap();
        assert_eq!(
            p.dpt_config.obs_dim, 25,
            "walker's 24 values and the reward"
        );
        let m = p.round().unwrap();
        // The buffer still stores no task reward; the states carry it (walker's rewards lie in [0, 1]).
        let mut carried = 0;
        for e in p.buffer().episodes() {
            let ds = e.obs_dim;
            assert!(e.rewards.iter().all(|&r| r == 0.0));
            assert_eq!(e.obs[ds - 1], 0.0, "0 at the reset");
            let last: Vec<f32> = e.obs.chunks(ds).skip(1).map(|s| s[ds - 1]).collect();
            assert!(last.iter().all(|r| (0.0..=1.0).contains(r)), "{last:?}");
            carried += last.iter().filter(|&&r| r > 0.0).count();
        }
        assert!(carried > 50, "{carried} states with a reward");
        m
    };
    let (a, b) = (run("0"), run("1"));
    assert_eq!(a.intrinsic_mean, b.intrinsic_mean);
    assert_eq!(a.mlm_loss_train, b.mlm_loss_train);
    assert_ne!(
        a.agent["value_loss"], b.agent["value_loss"],
        "the explorer's returns include the task reward"
    );
}

#[test]
fn same_seed_same_run_and_another_seed_another() {
    let tmp = tempdir("seeds");
    let go = |seed: u64, algo: &str| {
        let mut p = Pretrainer::new(tiny(algo, &[&format!("seed={seed}")])).unwrap();
        let ms: Vec<RoundMetrics> = (0..2).map(|_| p.round().unwrap()).collect();
        (
            comparable(&ms),
            dpt_bytes(&p, &tmp.join(format!("{algo}{seed}"))),
        )
    };
    for algo in ["ddpg", "random"] {
        let (a, b, c) = (go(0, algo), go(0, algo), go(1, algo));
        assert_eq!(a.0, b.0, "{algo}: the same seed gave different metrics");
        assert!(
            a.1 == b.1,
            "{algo}: the same seed gave different DPT weights"
        );
        assert_ne!(a.0, c.0, "{algo}: another seed gave the same run");
    }
}

#[test]
fn polyak_moves_the_target_by_tau() {
    let dev = Device::flex();
    let online = bsp_nn::seeded(&dev, 1, || {
        Mlp::new(3, &[4], 2, Activation::Relu, 1.0, &dev)
    });
    let target = bsp_nn::seeded(&dev, 2, || {
        Mlp::new(3, &[4], 2, Activation::Relu, 1.0, &dev)
    });
    let w = Mlp::flat;
    let (wo, wt) = (w(&online), w(&target));
    let moved = polyak(target.clone(), &online, 0.25);
    for ((m, o), t) in w(&moved).iter().zip(&wo).zip(&wt) {
        assert!((m - (0.75 * t + 0.25 * o)).abs() < 1e-6);
    }
    assert_eq!(w(&polyak(target.clone(), &online, 1.0)), wo);
    assert_eq!(w(&polyak(target, &online, 0.0)), wt);
    assert_eq!(moved.num_params(), online.num_params());
}

#[test]
fn ddpg_exploration_noise_is_seeded() {
    let dev = Device::flex().autodiff();
    let cfg = bsp_agents::ddpg::DdpgConfig::default();
    let net = bsp_agents::config::MlpConfig {
        hidden: vec![8],
        activation: Activation::Relu,
    };
    let make = || {
        bsp_agents::ddpg::Ddpg::new(
            cfg.clone(),
            &net,
            &net,
            4,
            2,
            vec![-1.0; 2],
            vec![1.0; 2],
            7,
            dev.clone(),
        )
        .unwrap()
    };
    let (a, b) = (make(), make());
    let obs = vec![0.1f32, -0.2, 0.3, 0.0, 1.0, 2.0, -1.0, 0.5];
    let act =
        |d: &bsp_agents::ddpg::Ddpg, s: u32| d.explore(&d.acting(), &obs, &mut RandomState::new(s));
    assert_eq!(act(&a, 3), act(&b, 3));
    assert_ne!(act(&a, 3), act(&a, 4));
    assert!(act(&a, 3).iter().all(|x| (-1.0..=1.0).contains(x)));
    // Without noise the action is the deterministic policy's.
    let quiet = bsp_agents::ddpg::Ddpg::new(
        bsp_agents::ddpg::DdpgConfig {
            noise_std: 0.0,
            ..cfg.clone()
        },
        &net,
        &net,
        4,
        2,
        vec![-1.0; 2],
        vec![1.0; 2],
        7,
        dev.clone(),
    )
    .unwrap();
    assert_eq!(act(&quiet, 3), act(&quiet, 4));
}

#[test]
fn a_killed_run_resumes_from_its_checkpoint_bit_identically() {
    let tmp = tempdir("resume");
    // The presets' host DPT engine under both explorers, and the burn engine.
    for (algo, engine) in [("ppo", "host"), ("ddpg", "host"), ("ppo", "burn")] {
        let set = format!("dpt_train.engine={engine:?}");
        let cfg = tiny(algo, &["rounds=4", "checkpoint_every=2", &set]);
        let algo = format!("{algo}-{engine}");
        let whole = tmp.join(format!("{algo}-whole"));
        run(Some(cfg.clone()), &whole, false, |_| {}).unwrap();
        // Killed after round 3: round 2's checkpoint is the latest, round 3's metrics line is past it.
        let cut = tmp.join(format!("{algo}-cut"));
        let killed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            run(Some(cfg.clone()), &cut, false, |e| {
                if let Event::Round(m) = e
                    && m.round == 3
                {
                    panic!("killed");
                }
            })
        }));
        assert!(killed.is_err());
        assert_eq!(
            std::fs::read_to_string(cut.join("checkpoints/latest")).unwrap(),
            "round-00002"
        );
        assert!(
            run(Some(cfg.clone()), &cut, false, |_| {})
                .unwrap_err()
                .to_string()
                .contains("--resume")
        );
        let mut started = None;
        run(None, &cut, true, |e| {
            if let Event::Start { round, .. } = e {
                started = Some(round);
            }
        })
        .unwrap();
        assert_eq!(started, Some(2), "{algo}: did not resume after round 2");
        let lines = |d: &Path| -> Vec<RoundMetrics> {
            std::fs::read_to_string(d.join("metrics.jsonl"))
                .unwrap()
                .lines()
                .map(|l| serde_json::from_str(l).unwrap())
                .collect()
        };
        assert_eq!(lines(&cut).len(), 4);
        assert_eq!(
            comparable(&lines(&whole)),
            comparable(&lines(&cut)),
            "{algo}: resumed metrics differ"
        );
        for f in [
            "dpt/model.safetensors",
            "checkpoints/round-00004/agent.safetensors",
        ] {
            assert!(
                tensors(&whole.join(f)) == tensors(&cut.join(f)),
                "{algo}: {f} differs after resuming"
            );
        }
        let f = "dpt/normalizer.json";
        assert_eq!(
            std::fs::read(whole.join(f)).unwrap(),
            std::fs::read(cut.join(f)).unwrap()
        );
    }
}

#[test]
fn configuration_errors_name_the_key() {
    let text = bsp_agents::presets::preset("pretrain", "walker").unwrap();
    let err = |sets: &[&str]| {
        PretrainConfig::parse(
            text,
            &sets.iter().map(|s| s.to_string()).collect::<Vec<_>>(),
        )
        .unwrap_err()
        .to_string()
    };
    assert!(err(&["env.dead_end.cumulative_reward=0.01"]).contains("cumulative_reward"));
    assert!(err(&["ppo.reward_norm=true"]).contains("intrinsic.normalize"));
    assert!(err(&["ppo.n_envs=3"]).contains("collect.n_envs"));
    assert!(err(&["env.task=\"walker-stand\""]).contains("body"));
    assert!(err(&["dpt_train.learning_rate=1"]).contains("learning_rate"));
    assert!(err(&["rounds=0"]).contains("rounds"));
    assert!(err(&["intrinsic.task_reward_weight=1"]).contains("env.reward_in_obs"));
    assert!(
        err(&[
            "algo=\"ddpg\"",
            "env.reward_in_obs=true",
            "intrinsic.task_reward_weight=1"
        ])
        .contains("PPO explorer")
    );
    assert!(err(&["intrinsic.task_reward_weight=-1"]).contains("task_reward_weight"));
    for body in ["walker", "humanoid"] {
        PretrainConfig::parse(bsp_agents::presets::preset("pretrain", body).unwrap(), &[]).unwrap();
    }
}

#[test]
fn knn_entropy_matches_a_uniform_cube() {
    // 2000 uniform points in [0, 1]^2 have entropy 0; a cube of side 2 has ln 4.
    let mut rng = RandomState::new(5);
    let pts: Vec<f64> = (0..4000).map(|_| rng.random_sample()).collect();
    let h = knn_entropy(&pts, 2, 5);
    assert!(h.abs() < 0.1, "{h}");
    let wide: Vec<f64> = pts.iter().map(|x| 2.0 * x).collect();
    assert!((knn_entropy(&wide, 2, 5) - h - 4f64.ln()).abs() < 1e-9);
}

fn tempdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("bsp-pretrain-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A fine-tuning run of the tiny pretraining's architecture on walker-stand.
fn finetune_cfg(init: &str, extra: &[&str]) -> bsp_agents::RunConfig {
    let mut sets: Vec<String> = [
        &format!("finetune.init={init:?}"),
        "total_steps=128",
        "ppo.n_envs=2",
        "ppo.n_steps=32",
        "ppo.minibatch_size=32",
        "ppo.epochs=1",
        "ppo.threads=1",
        "eval.episodes=1",
        "actor.history=4",
        "actor.dpt={ d_model = 16, layers = 1, heads = 2 }",
        "critic.hidden=[16]",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    sets.extend(extra.iter().map(|s| s.to_string()));
    bsp_agents::RunConfig::parse(
        bsp_agents::presets::preset("finetune", "walker-stand").unwrap(),
        &sets,
    )
    .unwrap()
}

fn actor_tensors(
    m: &bsp_agents::burn_nets::ActorCritic,
    dir: &Path,
    name: &str,
) -> std::collections::BTreeMap<String, Vec<u8>> {
    let p = dir.join(format!("{name}.safetensors"));
    bsp_pipeline::pretrain::save_module(m, &p).unwrap();
    tensors(&p)
}

#[test]
fn a_pretrained_backbone_loads_whole_and_the_heads_stay_fresh() {
    let tmp = tempdir("finetune");
    let run_dir = tmp.join("pretrain");
    run(Some(tiny("ppo", &["rounds=1"])), &run_dir, false, |_| {}).unwrap();
    let dpt = tensors(&run_dir.join("dpt/model.safetensors"));
    let dev = Device::flex().autodiff();
    let pre_cfg = finetune_cfg(run_dir.to_str().unwrap(), &[]);
    // The agent never reads a pretraining directory: without stage 2's hand-in it refuses the config.
    let refused = bsp_agents::Ppo::new(pre_cfg.clone(), dev.clone(), None)
        .err()
        .unwrap();
    assert!(
        refused.to_string().contains("bsp_pipeline::finetune"),
        "{refused}"
    );
    let backbone = bsp_pipeline::finetune::pretrained_for(&pre_cfg, &dev).unwrap();
    assert!(backbone.is_some());
    let pre = bsp_agents::Ppo::new(pre_cfg, dev.clone(), backbone).unwrap();
    let rnd = bsp_agents::Ppo::new(finetune_cfg("random", &[]), dev.clone(), None).unwrap();
    let (p, r) = (
        actor_tensors(&pre.model, &tmp, "pre"),
        actor_tensors(&rnd.model, &tmp, "rnd"),
    );
    // Same architecture: the same tensors, of the same sizes.
    assert_eq!(p.keys().collect::<Vec<_>>(), r.keys().collect::<Vec<_>>());
    assert!(p.iter().all(|(k, v)| r[k].len() == v.len()));
    let mut backbone = 0;
    for (k, v) in &p {
        if let Some(name) = k.strip_prefix("actor.Dpt.backbone.") {
            assert_eq!(
                v,
                &dpt[&format!("backbone.{name}")],
                "{k} is not the pretrained weight"
            );
            assert_ne!(v, &r[k], "{k}: the random init equals the pretrained one");
            backbone += 1;
        } else {
            // Heads and critic: fresh, from the run's seed streams, as in the random-init run.
            assert_eq!(v, &r[k], "{k} differs between the two inits");
            if let Some(name) = k.strip_prefix("actor.Dpt.action_head.") {
                assert_ne!(
                    v,
                    &dpt[&format!("action_head.{name}")],
                    "{k} came from the checkpoint"
                );
            }
        }
    }
    assert!(backbone >= 10, "only {backbone} backbone tensors");
    // The pretraining normaliser comes along.
    let n = bsp_core::ObsNormalizer::load(&run_dir.join("dpt/normalizer.json"), 24).unwrap();
    assert_eq!(pre.normalizer.stats, n.stats);
    assert_eq!(rnd.normalizer.stats.count, 0);
}

#[test]
fn a_frozen_backbone_gets_no_step_while_the_head_does() {
    let tmp = tempdir("freeze");
    let dev = Device::flex().autodiff();
    for (sets, frozen) in [
        (vec!["finetune.freeze_backbone_updates=1"], true),
        (vec!["finetune.backbone_lr=0.0"], true),
        (vec![], false),
    ] {
        let mut ppo =
            bsp_agents::Ppo::new(finetune_cfg("random", &sets), dev.clone(), None).unwrap();
        let before = actor_tensors(&ppo.model, &tmp, "before");
        ppo.iterate().unwrap();
        let after = actor_tensors(&ppo.model, &tmp, "after");
        let (mut seen_backbone, mut seen_head) = (0, 0);
        for (k, v) in &before {
            // The key bias's gradient is zero but for rounding (a softmax ignores a score shift common to every
            // key), so whether Adam moves it is rounding's choice: it is checked only for staying put.
            if k.starts_with("actor.Dpt.backbone.encoder")
                && (frozen || !k.ends_with("mha.key.bias"))
            {
                assert_eq!(frozen, v == &after[k], "{sets:?}: {k}");
                seen_backbone += 1;
            }
            if k.starts_with("actor.Dpt.action_head.out") {
                assert_ne!(v, &after[k], "{sets:?}: the head did not move");
                seen_head += 1;
            }
        }
        assert!(seen_backbone > 0 && seen_head > 0);
    }
    let e = bsp_agents::RunConfig::parse(
        bsp_agents::presets::preset("ppo", "walker-stand").unwrap(),
        &["finetune.init=\"random\"".into()],
    )
    .unwrap_err();
    assert!(e.to_string().contains("actor.kind"), "{e}");
}

/// Issue 15: with `intrinsic.score = "before_update"` a round's new transitions are scored by the DPT as it was
/// before the round's updates (which then train on them), as ICM scores a transition; `after_update` (the old
/// order) by the DPT after them. Checked by recomputing the round's mean reward with each set of weights.
#[test]
fn a_transition_is_scored_by_the_weights_from_before_the_update_on_it() {
    for (score, before) in [("before_update", true), ("after_update", false)] {
        let cfg = tiny(
            "random",
            &[
                &format!("intrinsic.score={score:?}"),
                "dpt_train.engine=\"burn\"",
                "dpt_train.lr=1e-2",
            ],
        );
        let batch = cfg.intrinsic.batch;
        let horizon = cfg.intrinsic.horizon;
        let mut p = Pretrainer::new(cfg).unwrap();
        p.round().unwrap();
        let old = p.dpt().valid();
        let m = p.round().unwrap();
        let new = p.dpt().valid();
        let segments: usize = m.task_mix.values().sum();
        let eps = p.buffer().episodes();
        let first = eps.len() - segments;
        let mean_under = |model: &bsp_nn::Dpt| {
            let mut all = Vec::new();
            for (e, ep) in eps.iter().enumerate().skip(first) {
                let windows: Vec<_> = (0..ep.steps())
                    .map(|t| bsp_nn::intrinsic::window_for(e, t, horizon))
                    .collect();
                all.extend(
                    bsp_nn::intrinsic::rewards_for_windows(
                        model,
                        p.buffer(),
                        &windows,
                        Some(p.normalizer()),
                        batch,
                        &Device::flex(),
                    )
                    .unwrap(),
                );
            }
            all.iter().map(|&x| x as f64).sum::<f64>() / all.len() as f64
        };
        let (under_old, under_new) = (mean_under(&old), mean_under(&new));
        assert!(
            (under_old - under_new).abs() > 1e-4 * under_new.abs(),
            "{score}: the round's updates did not move the reward ({under_old} vs {under_new})"
        );
        let (want, other) = if before {
            (under_old, under_new)
        } else {
            (under_new, under_old)
        };
        let close = |x: f64| (x - m.intrinsic_mean).abs() <= 1e-9 * x.abs().max(1.0);
        assert!(
            close(want) && !close(other),
            "{score}: logged mean {} vs old weights {under_old}, new {under_new}",
            m.intrinsic_mean
        );
    }
}

/// Issue 15: the intrinsic-reward normaliser on a known sequence: `reward` divides by the running std of the raw
/// rewards, `return` by that of the discounted return R_t = gamma R_{t-1} + r_t (RND), `none` leaves it.
#[test]
fn the_intrinsic_normaliser_divides_by_the_running_std_it_should() {
    use bsp_pipeline::pretrain::{IntrinsicConfig, RewardNorm, observe_rewards, scaled_reward};
    let rewards = [1.0f32, 1.0, 1.0, 3.0];
    let pop_std = |xs: &[f64]| {
        let m = xs.iter().sum::<f64>() / xs.len() as f64;
        (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / xs.len() as f64).sqrt()
    };
    for (norm, seen) in [
        (RewardNorm::Reward, vec![1.0, 1.0, 1.0, 3.0]),
        // gamma 0.5: 1, 1.5, 1.75, 3.875
        (RewardNorm::Return, vec![1.0, 1.5, 1.75, 3.875]),
    ] {
        let cfg = IntrinsicConfig {
            normalize: norm,
            gamma: 0.5,
            ..IntrinsicConfig::default()
        };
        let mut stats = bsp_core::Welford::new(1);
        observe_rewards(&mut stats, &rewards, &cfg);
        let std = (pop_std(&seen).powi(2) + 1e-8).sqrt();
        let got = scaled_reward(&stats, 2.0, norm) as f64;
        assert!(
            (got - 2.0 / std).abs() < 1e-6,
            "{norm:?}: {got} vs {}",
            2.0 / std
        );
    }
    let stats = bsp_core::Welford::new(1);
    assert_eq!(scaled_reward(&stats, 2.5, RewardNorm::None), 2.5);
    // The older boolean still reads.
    let c: IntrinsicConfig = toml::from_str("normalize = true").unwrap();
    assert_eq!(c.normalize, RewardNorm::Reward);
    let c: IntrinsicConfig = toml::from_str("normalize = \"return\"").unwrap();
    assert_eq!(c.normalize, RewardNorm::Return);
    assert!(toml::from_str::<IntrinsicConfig>("normalize = \"rnd\"").is_err());
}
