//! Fuzzing of the three parsers that read files a user hands in: the run configurations (TOML text and `--set`
//! overrides), dm_control traces (`bsp env replay`) and checkpoints (DPT weights and config, optimiser moments,
//! normaliser). Inputs are valid files mutated byte by byte, cut short and spliced, and random `--set` strings; the
//! property is that every one is either accepted or refused with an error (never a panic, an abort or a hang), and
//! that an accepted configuration survives its own round trip.
//!
//! CI runs each target with proptest's default case count (`PROPTEST_CASES` raises it; docs/reliability.md gives
//! the long run and its time).
use bsp_agents::RunConfig;
use bsp_nn::DptConfig;
use bsp_pipeline::pretrain::PretrainConfig;
use burn::tensor::Device;
use proptest::prelude::*;
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bsp-fuzz-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A mutation of `base`: byte flips, insertions and deletions at random places, or a cut.
fn mutate(base: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let n = base.len().max(1);
    prop_oneof![
        prop::collection::vec((0..n, any::<u8>(), 0..3u8), 1..8).prop_map({
            let base = base.clone();
            move |edits| {
                let mut b = base.clone();
                for (at, byte, op) in edits {
                    let at = at.min(b.len());
                    match op {
                        0 if at < b.len() => b[at] = byte,
                        1 => b.insert(at, byte),
                        _ if at < b.len() => {
                            b.remove(at);
                        }
                        _ => {}
                    }
                }
                b
            }
        }),
        (0..n).prop_map({
            let base = base.clone();
            move |cut| base[..cut].to_vec()
        }),
    ]
}

const KEYS: [&str; 16] = [
    "seed",
    "total_steps",
    "ppo.lr",
    "ppo.n_envs",
    "ppo.n_steps",
    "ppo.minibatch_size",
    "ppo.target_kl",
    "ppo.log_std_init",
    "actor.kind",
    "actor.history",
    "actor.dpt.heads",
    "eval.every",
    "env.task",
    "env.dead_end.patience",
    "rounds",
    "dpt_train.batch",
];

const VALUES: [&str; 14] = [
    "none",
    "0",
    "1",
    "-1",
    "3",
    "1e300",
    "nan",
    "inf",
    "\"dpt\"",
    "\"walker\"",
    "true",
    "[1, 2]",
    "{a = 1}",
    "99999999999999999999",
];

fn sets() -> impl Strategy<Value = Vec<String>> {
    prop::collection::vec(
        (0..KEYS.len(), 0..VALUES.len(), "[a-z_.=]{0,6}").prop_map(|(k, v, junk)| {
            if junk.len() == 5 {
                junk
            } else {
                format!("{}={}", KEYS[k], VALUES[v])
            }
        }),
        0..4,
    )
}

proptest! {
    #![proptest_config(ProptestConfig { failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn run_configs_are_accepted_or_refused(
        text in mutate(bsp_agents::presets::preset("ppo", "walker-stand").unwrap().as_bytes().to_vec()),
        sets in sets(),
    ) {
        let text = String::from_utf8_lossy(&text).to_string();
        if let Ok(cfg) = RunConfig::parse(&text, &sets) {
            prop_assert_eq!(RunConfig::parse(&cfg.to_toml(), &[]).unwrap(), cfg);
        }
    }

    #[test]
    fn pretrain_configs_are_accepted_or_refused(
        text in mutate(include_str!("../../../configs/pretrain/walker.toml").as_bytes().to_vec()),
        sets in sets(),
    ) {
        let text = String::from_utf8_lossy(&text).to_string();
        if let Ok(cfg) = PretrainConfig::parse(&text, &sets) {
            prop_assert_eq!(PretrainConfig::parse(&cfg.to_toml(), &[]).unwrap(), cfg);
        }
    }
}

/// A short valid trace of walker-stand (its reset state and 5 steps), as `bsp env replay` reads it.
fn valid_trace() -> Vec<u8> {
    use bsp_env::{ControlEnv, Env, TaskId};
    let mut env = ControlEnv::new(TaskId::WalkerStand, 3).unwrap();
    let r = env.reset(Some(3)).unwrap();
    let d = env.physics().data();
    let mut out = serde_json::json!({"task": "walker-stand", "qpos": d.qpos(), "qvel": d.qvel(), "obs": r.obs})
        .to_string();
    for i in 0..5 {
        let a = vec![0.1 * i as f64; 6];
        let t = env.step(&a).unwrap();
        out.push('\n');
        out.push_str(
            &serde_json::json!({"action": a, "reward": t.reward, "obs": t.obs}).to_string(),
        );
    }
    out.into_bytes()
}

proptest! {
    #![proptest_config(ProptestConfig { failure_persistence: None, cases: cases(128), ..ProptestConfig::default() })]

    #[test]
    fn traces_are_replayed_or_refused(bytes in mutate(valid_trace())) {
        let d = tmp("trace");
        let p = d.join(format!("{}.jsonl", bytes.len()));
        std::fs::write(&p, &bytes).unwrap();
        if let Ok(r) = bsp_env::trace::replay(&p) {
            // Whatever is accepted was compared step by step.
            prop_assert!(r.steps >= 1);
        }
    }
}

/// A small DPT checkpoint directory's files: (model.safetensors, model.json, normalizer.json, moments).
fn valid_checkpoint() -> [Vec<u8>; 4] {
    let device = Device::flex();
    let cfg = DptConfig {
        d_model: 16,
        layers: 1,
        heads: 2,
        ..DptConfig::new(4, 2)
    };
    let model = cfg.init(5, &device).unwrap();
    let d = tmp("ckpt-valid");
    bsp_nn::checkpoint::save(&model, &cfg, &d).unwrap();
    let norm = bsp_core::ObsNormalizer::new(4, Some(10.0), 1e-8).unwrap();
    norm.save(&d.join("normalizer.json")).unwrap();
    let moments = vec![
        Some(bsp_nn::optim::AdamMoments {
            m: vec![0.5; 6],
            v: vec![0.25; 6],
            steps: 3,
        }),
        None,
    ];
    bsp_nn::optim::save_moments(&d.join("optim.safetensors"), &moments).unwrap();
    [
        "model.safetensors",
        "model.json",
        "normalizer.json",
        "optim.safetensors",
    ]
    .map(|f| std::fs::read(d.join(f)).unwrap())
}

fn checkpoint_files() -> &'static [Vec<u8>; 4] {
    static FILES: std::sync::OnceLock<[Vec<u8>; 4]> = std::sync::OnceLock::new();
    FILES.get_or_init(valid_checkpoint)
}

fn one_file_mutated() -> impl Strategy<Value = (usize, Vec<u8>)> {
    (0..4usize).prop_flat_map(|which| (Just(which), mutate(checkpoint_files()[which].clone())))
}

proptest! {
    #![proptest_config(ProptestConfig { failure_persistence: None, cases: cases(128), ..ProptestConfig::default() })]

    #[test]
    fn checkpoints_are_loaded_or_refused((which, bad) in one_file_mutated()) {
        let files = checkpoint_files();
        let d = tmp(&format!("ckpt-{which}-{}", bad.len()));
        let names = ["model.safetensors", "model.json", "normalizer.json", "optim.safetensors"];
        for (i, f) in names.iter().enumerate() {
            std::fs::write(d.join(f), if i == which { &bad } else { &files[i] }).unwrap();
        }
        let _ = bsp_nn::checkpoint::load(&d, &Device::flex());
        let _ = bsp_core::ObsNormalizer::load(&d.join("normalizer.json"), 4);
        let _ = bsp_nn::optim::load_moments(&d.join("optim.safetensors"));
        std::fs::remove_dir_all(&d).unwrap();
    }
}

/// `PROPTEST_CASES` if set (the long run), else `default` (CI).
fn cases(default: u32) -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}
