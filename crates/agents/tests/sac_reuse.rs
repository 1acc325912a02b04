//! SAC's stage-2 reuse (`bsp_agents::sac`): the DPT's features for the actor and the critics, the replay started
//! with relabelled transitions, the body model imagining transitions.
#[allow(dead_code)]
mod common;
use bsp_agents::sac::{Sac, SacRunConfig};
use bsp_core::RandomState;
use common::*;

/// SAC's walker-stand preset with `sets` is refused, its error saying `says`.
fn refused_by_name(sets: &[&str], says: &str) {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let e = SacRunConfig::parse(
        bsp_agents::presets::preset("sac", "walker-stand").unwrap(),
        &sets,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains(says), "{sets:?}: {e}");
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
        refused_by_name(&sets, key);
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
        bsp_agents::presets::preset("sac", "walker-stand").unwrap(),
        &[
            "env.task=\"walker\"".into(),
            "finetune.replay_init=\"/x\"".into(),
        ],
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("env.task must be a task"), "{e}");
    let e = SacRunConfig::parse(
        bsp_agents::presets::preset("sac", "walker-stand").unwrap(),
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

/// `finetune.replay_updates`: N gradient steps on the filled replay before the first environment step (the
/// offline phase on stage 1's relabelled transitions), once: the first iteration (no online update yet, the
/// replay's first 100 transitions are `learning_starts`) has made exactly N, the weights are others than without
/// it, the run is a function of its seed, and an agent resumed from a checkpoint after it does not make them again.
/// Refused by name: without `replay_init`, 0 and PPO's; left out of the written configuration when unset.
#[test]
fn replay_updates_train_on_the_filled_replay_before_the_first_step() {
    let data = bsp_data::record::record_random("walker", 600, 3, |_| {}).unwrap();
    let build = |extra: &[&str]| {
        let mut sets = vec!["finetune.replay_init=\"/some/run\""];
        sets.extend_from_slice(extra);
        let mut cfg = config(&sets);
        cfg.env.task = "walker-run".into();
        let mut sac = Sac::new(cfg, None).unwrap();
        sac.prefill(&data).unwrap();
        sac
    };
    let first = |extra: &[&str]| {
        let mut sac = build(extra);
        sac.iterate().unwrap();
        sac
    };
    let plain = first(&[]);
    let mut off = first(&["finetune.replay_updates=7"]);
    assert_eq!(plain.gradient_steps, 0);
    assert_eq!(off.gradient_steps, 7);
    assert_ne!(off.actor.params, plain.actor.params);
    assert_ne!(off.q[0].params, plain.q[0].params);
    assert_eq!(
        first(&["finetune.replay_updates=7"]).actor.params,
        off.actor.params
    );
    assert!(!plain.cfg.to_toml().contains("replay_updates"));
    assert!(off.cfg.to_toml().contains("replay_updates = 7"));
    // A checkpoint after the first iteration, loaded into a new agent: its second iteration is the same.
    let dir = std::env::temp_dir().join(format!("bsp-replay-updates-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    off.save_state(&dir).unwrap();
    let mut resumed = build(&["finetune.replay_updates=7"]);
    resumed.load_state(&dir).unwrap();
    resumed.iterate().unwrap();
    off.iterate().unwrap();
    assert_eq!(resumed.gradient_steps, off.gradient_steps);
    assert_eq!(resumed.actor.params, off.actor.params);
    std::fs::remove_dir_all(&dir).unwrap();
    refused_by_name(&["finetune.replay_updates=10"], "set replay_init too");
    refused_by_name(
        &["finetune.replay_init=\"/x\"", "finetune.replay_updates=0"],
        "at least 1",
    );
    let e = bsp_agents::RunConfig::parse(
        bsp_agents::presets::preset("ppo", "walker-stand").unwrap(),
        &["finetune.replay_updates=10".to_string()],
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("PPO has none"), "{e}");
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
    let base = bsp_agents::presets::preset("sac", "walker-stand").unwrap();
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
        bsp_agents::presets::preset("ppo", "walker-stand").unwrap(),
        &["finetune.model=\"/r\"".into()],
    );
    let e = ppo.err().unwrap().to_string();
    assert!(e.contains("SAC's"), "{e}");
    let _ = std::fs::remove_dir_all(&run);
}
