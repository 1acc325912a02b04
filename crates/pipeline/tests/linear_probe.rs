//! Issue 39's reuse of stage 1: a pretraining run's buffer keeps the reward inputs that relabel its transitions
//! for any task of the body, and the linear probes read every candidate output of its DPT.
use bsp_pipeline::finetune::stage1_transitions;
use bsp_pipeline::linear_probe::{Backbone, FEATURES, probes, table};
use bsp_pipeline::pretrain::{PretrainConfig, run};

fn tempdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("bsp-probe-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn tiny() -> PretrainConfig {
    let sets: Vec<String> = [
        "rounds=2",
        "collect.n_envs=2",
        "collect.n_steps=60",
        "ppo.epochs=1",
        "ppo.minibatch_size=40",
        "actor.hidden=[16]",
        "critic.hidden=[16]",
    ]
    .iter()
    .chain(&bsp_pipeline::pretrain::TINY)
    .map(|s| s.to_string())
    .collect();
    PretrainConfig::parse(
        bsp_agents::presets::preset("pretrain", "walker").unwrap(),
        &sets,
    )
    .unwrap()
}

#[test]
fn stage_ones_buffer_relabels_and_the_probes_read_every_output() {
    let dir = tempdir("run");
    run(Some(tiny()), &dir, false, |_| {}).unwrap();
    // The buffer of the last checkpoint: every transition, with its reward inputs; task rewards themselves dropped.
    let data = stage1_transitions(&dir).unwrap();
    let n: usize = data.episodes.iter().map(|e| e.steps()).sum();
    assert_eq!(n, 2 * 2 * 60);
    assert_eq!(
        data.meta.reward_inputs,
        bsp_env::Body::Walker.reward_inputs()
    );
    for e in &data.episodes {
        assert!(e.rewards.iter().all(|&r| r == 0.0));
        let run = e.relabel(bsp_env::TaskId::WalkerRun).unwrap();
        let stand = e.relabel(bsp_env::TaskId::WalkerStand).unwrap();
        assert_eq!(run.len(), e.steps());
        assert!(run.iter().zip(&stand).all(|(r, s)| r <= s && *r >= 0.0));
    }
    // A run without a finished buffer is refused by name.
    let e = stage1_transitions(&dir.join("nowhere"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("finetune.replay_init"), "{e}");

    let b = Backbone::pretrained(&dir).unwrap();
    let r = Backbone::random_like(&b, 0).unwrap();
    assert_ne!(b.net.params, r.net.params);
    assert_eq!(b.normalizer.stats.count, r.normalizer.stats.count);
    let probe_data = bsp_data::record::record_random("walker", 5000, 1, |_| {}).unwrap();
    let tab = table(&b, &probe_data, 4, 1).unwrap();
    assert_eq!(tab.t.len(), 5000);
    let d = 16;
    for ((w, v), f) in tab.features.iter().zip(FEATURES) {
        let want = match f {
            "obs" => 24,
            "state+action+query" => 3 * d,
            _ => d,
        };
        assert_eq!(*w, want, "{f}");
        assert_eq!(v.len(), 5000 * want, "{f}");
        assert!(v.iter().all(|x| x.is_finite()), "{f}");
    }
    // The query with the action given is another row than with it masked; the concatenation is its parts.
    assert_ne!(tab.features[3].1, tab.features[4].1);
    assert_eq!(&tab.features[5].1[..d], &tab.features[1].1[..d]);
    assert_eq!(&tab.features[5].1[2 * d..3 * d], &tab.features[3].1[..d]);
    let scores = probes(&tab, &probe_data, 0.99, true, 0).unwrap();
    let targets = 1 + 3 + 1;
    assert_eq!(scores.len(), FEATURES.len() * targets);
    assert!(scores.iter().all(|s| s.r2.is_finite() && s.r2 <= 1.0));
    // The observation linearly predicts walker-stand's reward well (torso height and upright are in it).
    let stand = scores
        .iter()
        .find(|s| s.feature == "obs" && s.target == "reward:walker-stand")
        .unwrap();
    assert!(stand.r2 > 0.5, "{stand:?}");
    // A backbone of another body is refused by name.
    let cheetah = bsp_data::record::record_random("cheetah-run", 100, 1, |_| {}).unwrap();
    let e = table(&b, &cheetah, 4, 1).err().unwrap().to_string();
    assert!(e.contains("wide"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
