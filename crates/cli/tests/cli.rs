//! The `bsp` command line run as a user runs it.
use std::path::PathBuf;
use std::process::{Command, Output};

fn bsp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bsp"))
        .args(args)
        .output()
        .expect("run bsp")
}

fn reference(rel: &str) -> PathBuf {
    let p = PathBuf::from(env!("BSP_DEFAULT_REFERENCE_DIR")).join(rel);
    assert!(
        p.exists(),
        "{} missing: run `bash scripts/test.sh`",
        p.display()
    );
    p
}

#[test]
fn env_reset_prints_dm_control_state_as_json() {
    let out = bsp(&["env", "reset", "--task", "humanoid-run", "--seed", "42"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let text = std::fs::read_to_string(reference("resets.jsonl")).unwrap();
    let want: serde_json::Value = text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .find(|v| v["task"] == "humanoid-run" && v["seed"] == 42 && v["episode"] == 1)
        .unwrap();
    // Within 1e-15: the reference's humanoid quaternion and extremities go through numpy's OpenBLAS, whose kernel
    // the reference machine's CPU picks (1 ulp apart on an AVX2 machine; crates/env/tests/parity.rs, HUMANOID_ULPS).
    for key in ["qpos", "qvel", "obs"] {
        let (g, w) = (got[key].as_array().unwrap(), want[key].as_array().unwrap());
        assert_eq!(g.len(), w.len(), "{key} length");
        for (i, (a, b)) in g.iter().zip(w).enumerate() {
            let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
            assert!((a - b).abs() <= 1e-15, "{key}[{i}]: {a} vs {b}");
        }
    }
}

#[test]
fn env_replay_passes_a_dm_control_trace_and_fails_a_tampered_one() {
    let trace = reference("traces/walker-run-out.jsonl");
    let ok = bsp(&["env", "replay", trace.to_str().unwrap()]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert!(String::from_utf8_lossy(&ok.stdout).contains("1000 steps"));

    let text = std::fs::read_to_string(&trace).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let mut step: serde_json::Value = serde_json::from_str(&lines[500]).unwrap();
    step["reward"] = serde_json::json!(step["reward"].as_f64().unwrap() + 1e-6);
    lines[500] = step.to_string();
    let tampered = std::env::temp_dir().join(format!("bsp-tampered-{}.jsonl", std::process::id()));
    std::fs::write(&tampered, lines.join("\n")).unwrap();
    let bad = bsp(&["env", "replay", tampered.to_str().unwrap(), "--json"]);
    assert!(!bad.status.success());
    let report: serde_json::Value = serde_json::from_slice(&bad.stdout).unwrap();
    assert_eq!(report["report"]["max_reward_diff_step"], 500);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("beyond tolerance"));
}

#[test]
fn unknown_task_is_a_clear_error() {
    let out_dir = std::env::temp_dir().join(format!("bsp-cli-unknown-task-{}", std::process::id()));
    let out = out_dir.to_str().unwrap();
    // Issue 41 item 4: every command that takes --task names an unknown one as such, not as a missing preset.
    for args in [
        vec!["env", "reset", "--task", "walker-fly"],
        vec!["train", "--task", "walker-fly", "--out", out],
        vec![
            "train",
            "--algo",
            "sac",
            "--task",
            "walker-fly",
            "--out",
            out,
        ],
        vec![
            "finetune",
            "--task",
            "walker-fly",
            "--init",
            "random",
            "--out",
            out,
        ],
        vec![
            "finetune",
            "--algo",
            "sac",
            "--task",
            "walker-fly",
            "--init",
            "random",
            "--out",
            out,
        ],
    ] {
        let o = bsp(&args);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("unknown task `walker-fly`")
                && err.contains("humanoid-stand")
                && !err.contains("preset"),
            "{args:?}: {err}"
        );
    }
    // A known task without a preset lists the tasks that have one.
    let o = bsp(&[
        "train",
        "--algo",
        "ddpg",
        "--task",
        "walker-run",
        "--out",
        out,
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no ddpg preset for task \"walker-run\" (presets: walker-stand")
            && err.contains("--config FILE"),
        "{err}"
    );
    assert!(!out_dir.exists());
}

#[test]
fn finetune_refuses_an_init_that_is_not_a_pretraining_run() {
    // Checked by the command before it trains (the configuration itself does not read the disk), for both algorithms.
    let dir = std::env::temp_dir().join(format!("bsp-cli-bad-init-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for algo in ["ppo", "sac", "ddpg"] {
        let out = bsp(&[
            "finetune",
            "--algo",
            algo,
            "--task",
            "walker-stand",
            "--init",
            dir.to_str().unwrap(),
            "--out",
            dir.join("out").to_str().unwrap(),
        ]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("not a pretraining run directory") && err.contains("bsp pretrain"),
            "{algo}: {err}"
        );
        assert!(
            !dir.join("out").exists(),
            "{algo}: a run directory was made"
        );
    }
    // A configuration file of the other off-policy algorithm is refused by name, before any run directory.
    let sac_file = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../configs/finetune/sac/walker-stand.toml"
    ));
    let out = bsp(&[
        "finetune",
        "--algo",
        "ddpg",
        "--init",
        "random",
        "--config",
        sac_file.to_str().unwrap(),
        "--out",
        dir.join("out").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("algo = \"sac\"") && err.contains("--algo"),
        "{err}"
    );
    assert!(!dir.join("out").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The full-observation ablation end to end: a pretraining run whose states carry the reward (and whose explorer
/// is paid it) fine-tunes only with the same state layout, and says so when it is not given.
#[test]
fn a_full_observation_backbone_fine_tunes_with_its_reward_feature() {
    let dir = std::env::temp_dir().join(format!("bsp-cli-full-obs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let pre = dir.join("pre");
    let mut args = vec![
        "pretrain",
        "--body",
        "walker",
        "--log",
        "--out",
        pre.to_str().unwrap(),
    ];
    let sets = [
        "collect.n_envs=2",
        "collect.n_steps=200",
        "ppo.minibatch_size=200",
        "ppo.epochs=2",
        "dpt_train.updates_per_round=4",
        "dpt_train.batch=8",
        "probe.episodes=1",
        "probe.windows=16",
        "probe.coverage_states=50",
        "rounds=1",
        "env.reward_in_obs=true",
        "intrinsic.task_reward_weight=1",
    ];
    for s in &sets {
        args.extend(["--set", s]);
    }
    let out = bsp(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let finetune = |extra: &[&str], name: &str| {
        let out_dir = dir.join(name);
        let mut a = vec![
            "finetune",
            "--algo",
            "sac",
            "--task",
            "walker-stand",
            "--init",
            pre.to_str().unwrap(),
            "--log",
            "--out",
            out_dir.to_str().unwrap(),
        ];
        for s in [
            "total_steps=300",
            "sac.learning_starts=100",
            "sac.batch_size=32",
            "eval.episodes=1",
        ] {
            a.extend(["--set", s]);
        }
        for s in extra {
            a.extend(["--set", s]);
        }
        (bsp(&a), out_dir)
    };
    let (bad, bad_dir) = finetune(&[], "without");
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("--set env.reward_in_obs=true"),
        "{err}"
    );
    assert!(!bad_dir.join("eval.csv").exists());
    let (good, good_dir) = finetune(&["env.reward_in_obs=true"], "with");
    assert!(
        good.status.success(),
        "{}",
        String::from_utf8_lossy(&good.stderr)
    );
    assert!(good_dir.join("final_eval.json").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn probe_derives_a_preset_on_every_task() {
    let dir = std::env::temp_dir().join(format!("bsp-cli-probe-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let list = bsp(&["env", "list"]);
    let listed = String::from_utf8_lossy(&list.stdout).to_string();
    for task in [
        "walker-stand",
        "walker-walk",
        "walker-run",
        "humanoid-stand",
        "humanoid-walk",
        "humanoid-run",
        "cheetah-run",
        "playground-walker-run",
    ] {
        assert!(
            listed.contains(task),
            "{task} not in `bsp env list`: {listed}"
        );
        let out = dir.join(format!("{task}.toml"));
        let o = bsp(&[
            "probe",
            "--task",
            task,
            "--episodes",
            "1",
            "--json",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(
            o.status.success(),
            "{task}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["probe"]["steps"], 1000, "{task}");
        assert!(
            v["derived"]["pretrain"].as_array().unwrap().len() >= 5,
            "{task}"
        );
        let preset: toml::Value = toml::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        assert!(
            preset["train-ppo"]["ppo.ent_coef"].as_float().unwrap() > 0.0,
            "{task}"
        );
    }
    // --auto-config applies the command's table, and a --set beside it wins. Humanoid's probe derives an
    // entropy weight (0.0014) unlike the walker preset's (0.005).
    let run = dir.join("run");
    let o = bsp(&[
        "train",
        "--task",
        "walker-stand",
        "--auto-config",
        dir.join("humanoid-stand.toml").to_str().unwrap(),
        "--set",
        "ppo.log_std_init=-1.0",
        "--set",
        "total_steps=256",
        "--set",
        "ppo.n_envs=2",
        "--set",
        "ppo.n_steps=128",
        "--set",
        "ppo.minibatch_size=64",
        "--set",
        "ppo.epochs=1",
        "--set",
        "eval.every=0",
        "--set",
        "eval.episodes=1",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cfg: toml::Value =
        toml::from_str(&std::fs::read_to_string(run.join("config.toml")).unwrap()).unwrap();
    assert_eq!(cfg["ppo"]["ent_coef"].as_float().unwrap(), 0.0014);
    assert_eq!(cfg["ppo"]["log_std_init"].as_float().unwrap(), -1.0);
    let o = bsp(&[
        "train",
        "--algo",
        "tdmpc2",
        "--auto-config",
        dir.join("humanoid-stand.toml").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no TD-MPC2 settings"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn rollout_prints_a_return_per_task() {
    let out = bsp(&["rollout", "--task", "walker-stand,humanoid-walk"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("walker-stand") && text.contains("humanoid-walk"),
        "{text}"
    );
}

#[test]
fn bench_env_reports_every_figure_as_json() {
    let out = bsp(&[
        "bench",
        "env",
        "--json",
        "--steps",
        "2000",
        "--rounds",
        "1",
        "--envs",
        "2",
        "--body",
        "walker",
        "--vs-dm-control",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let r = &v["results"][0];
    assert_eq!(r["body"], "walker");
    for key in [
        "bare_mj_step_steps_per_sec",
        "env_steps_per_sec",
        "vec_n_threads_steps_per_sec",
        "ratio_vs_dm_control",
    ] {
        assert!(r[key].as_f64().unwrap() > 0.0, "{key}: {r}");
    }
}

/// Issue 40 item 3: `bench env --vs-playground` times bsp's Playground task, its dm_control twin and Playground's
/// own env (the venv `bash scripts/test.sh` makes) side by side; a dm_control body is refused by name.
#[test]
fn bench_env_vs_playground_times_all_three_and_refuses_a_dm_control_body() {
    let o = bsp(&["bench", "env", "--vs-playground", "--body", "walker"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("walker is dm_control's") && err.contains("playground-walker"),
        "{err}"
    );
    let out = bsp(&[
        "bench",
        "env",
        "--vs-playground",
        "--json",
        "--steps",
        "1000",
        "--rounds",
        "1",
        "--envs",
        "2",
        "--body",
        "playground-cheetah",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let r = &v["results"][0];
    assert_eq!(r["task"], "playground-cheetah-run");
    assert_eq!(r["twin"], "cheetah-run");
    for key in [
        "bsp_env_steps_per_sec",
        "twin_env_steps_per_sec",
        "playground_batch1_steps_per_sec",
        "bsp_vec_steps_per_sec",
        "playground_batch_steps_per_sec",
        "ratio_batch",
    ] {
        assert!(r[key].as_f64().unwrap() > 0.0, "{key}: {r}");
    }
}

#[test]
fn env_record_writes_trajectories_that_python_safetensors_reads() {
    let out_dir = std::env::temp_dir().join(format!("bsp-record-{}", std::process::id()));
    let out = bsp(&[
        "env",
        "record",
        "--task",
        "walker",
        "--steps",
        "1500",
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("recorded 1500 steps in 2 episodes"));
    let data = bsp_data::Dataset::load(&out_dir).unwrap();
    assert_eq!(
        data.episodes.iter().map(|e| e.steps()).collect::<Vec<_>>(),
        [1000, 500]
    );

    let python = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.cache/venv/bin/python");
    let script = "import sys; from safetensors.numpy import load_file; t = load_file(sys.argv[1]); \
                  print(t['obs'].shape, t['actions'].shape, t['rewards'].shape, t['episode_steps'].tolist())";
    let py = Command::new(python)
        .args(["-c", script])
        .arg(out_dir.join("trajectories.safetensors"))
        .output()
        .unwrap();
    assert!(
        py.status.success(),
        "{}",
        String::from_utf8_lossy(&py.stderr)
    );
    assert_eq!(
        String::from_utf8_lossy(&py.stdout).trim(),
        "(1502, 24) (1500, 6) (1500,) [1000, 500]"
    );
}

#[test]
fn dpt_train_runs_on_recorded_data_and_writes_metrics() {
    let root = std::env::temp_dir().join(format!("bsp-dpt-{}", std::process::id()));
    let data = root.join("data");
    let rec = bsp(&[
        "env",
        "record",
        "--task",
        "walker-walk",
        "--steps",
        "3000",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(
        rec.status.success(),
        "{}",
        String::from_utf8_lossy(&rec.stderr)
    );
    let run = root.join("run");
    let out = bsp(&[
        "dpt",
        "train",
        "--data",
        data.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--steps",
        "4",
        "--batch",
        "8",
        "--eval-every",
        "2",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("copy-last-state"));
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = metrics
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(
        lines
            .iter()
            .map(|l| l["step"].as_u64().unwrap())
            .collect::<Vec<_>>(),
        [2, 4]
    );
    assert!(
        lines
            .iter()
            .all(|l| l["heldout_next_state_error"].as_f64().unwrap().is_finite())
    );
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(
        config.contains("[model]") && config.contains("[train]"),
        "{config}"
    );
    // bsp dpt eval on the run (its checkpoints/final/) and the same data: 1-step and k-step beside copy-last.
    let ev = bsp(&[
        "dpt",
        "eval",
        "--model",
        run.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--windows",
        "64",
        "--k",
        "3",
        "--json",
    ]);
    assert!(
        ev.status.success(),
        "{}",
        String::from_utf8_lossy(&ev.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&ev.stdout).unwrap();
    assert_eq!(r["k_step"].as_array().unwrap().len(), 3);
    assert_eq!(r["windows"].as_u64(), Some(64));
    let (e, c) = (
        r["next_state"].as_f64().unwrap(),
        r["copy_last"].as_f64().unwrap(),
    );
    assert!(e.is_finite() && c > 0.0 && (r["ratio"].as_f64().unwrap() - e / c).abs() < 1e-12);
    // A directory without a checkpoint is a clear error naming what it looked for.
    let bad = bsp(&[
        "dpt",
        "eval",
        "--model",
        data.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("no DPT checkpoint here"));
}

#[test]
fn bench_dpt_reports_inference_and_training_throughput() {
    let out = bsp(&[
        "bench",
        "dpt",
        "--json",
        "--reps",
        "1",
        "--infer-batch",
        "2",
        "--train-batch",
        "4",
        "--window",
        "4",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = v["rows"].as_array().unwrap();
    // Each kind on burn-flex and on the host engine with 1 and 2 threads.
    let got: Vec<(&str, &str)> = rows
        .iter()
        .map(|r| (r["kind"].as_str().unwrap(), r["engine"].as_str().unwrap()))
        .collect();
    let mut want = Vec::new();
    for kind in ["inference", "train update"] {
        for engine in ["burn-flex", "host 1 thread", "host 2 threads"] {
            want.push((kind, engine));
        }
    }
    assert_eq!(got, want);
    assert!(rows.iter().all(
        |r| r["tokens_per_sec"].as_f64().unwrap() > 0.0 && r["gflops"].as_f64().unwrap() > 0.0
    ));
    assert!(v["fma_peak_gflops"].as_f64().unwrap() > 0.0);
}

#[test]
fn train_writes_a_run_directory_and_refuses_unknown_keys() {
    let out = std::env::temp_dir().join(format!("bsp-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let o = out.to_str().unwrap();
    let sets = [
        "total_steps=512",
        "ppo.n_envs=2",
        "ppo.n_steps=128",
        "ppo.minibatch_size=128",
        "ppo.epochs=2",
        "eval.episodes=1",
        "eval.every=0",
    ];
    let mut args = vec![
        "train",
        "--algo",
        "ppo",
        "--task",
        "walker-stand",
        "--out",
        o,
    ];
    for s in &sets {
        args.extend(["--set", s]);
    }
    let run = bsp(&args);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    for f in [
        "config.toml",
        "metrics.jsonl",
        "eval.csv",
        "final_eval.json",
        "checkpoints/final/model.safetensors",
        "checkpoints/final/normalizer.json",
        "tb/events.out.tfevents.bsp",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    // TensorBoard's file is written from the logs: the same bytes again from the same logs.
    let tb = std::fs::read(out.join("tb/events.out.tfevents.bsp")).unwrap();
    assert!(
        tb.windows(b"brain.Event:2".len())
            .any(|w| w == b"brain.Event:2")
    );
    assert!(
        tb.windows(b"eval/mean_return".len())
            .any(|w| w == b"eval/mean_return")
    );
    let metrics = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(metrics.lines().next().unwrap()).unwrap();
    for key in [
        "policy_loss",
        "value_loss",
        "entropy_loss",
        "smoothness_loss",
        "approx_kl",
        "clip_fraction",
        "explained_variance",
        "log_std_mean",
        "action_saturation",
        "sps",
    ] {
        assert!(first.get(key).is_some(), "metric {key} missing");
    }
    // The same directory again is refused rather than overwritten.
    let again = bsp(&args);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("holds a finished run"));
    let bad = bsp(&[
        "train",
        "--task",
        "walker-stand",
        "--set",
        "ppo.learning_rate=1",
        "--out",
        o,
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("learning_rate"));
    let _ = std::fs::remove_dir_all(&out);
}

/// `--config FILE` without `--task` runs the file's own task (before, the flag's default walker-stand replaced it
/// silently: a walker-walk configuration trained walker-stand); beside `--resume`, `--task` is refused by name.
#[test]
fn a_configuration_file_runs_its_own_task() {
    let root = std::env::temp_dir().join(format!("bsp-cli-config-task-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let preset = |rel: &str| {
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs"))
            .join(rel)
            .display()
            .to_string()
    };
    let train = root.join("train");
    let finetune = root.join("finetune");
    let (ppo, sac) = (
        preset("ppo/walker-walk.toml"),
        preset("finetune/sac/walker-walk.toml"),
    );
    let runs: [(PathBuf, Vec<&str>); 2] = [
        (
            train.clone(),
            vec![
                "train",
                "--algo",
                "ppo",
                "--config",
                &ppo,
                "--set",
                "total_steps=256",
                "--set",
                "ppo.n_envs=2",
                "--set",
                "ppo.n_steps=128",
                "--set",
                "ppo.minibatch_size=128",
            ],
        ),
        (
            finetune.clone(),
            vec![
                "finetune",
                "--algo",
                "sac",
                "--init",
                "random",
                "--config",
                &sac,
                "--set",
                "total_steps=64",
                "--set",
                "sac.learning_starts=32",
                "--set",
                "sac.batch_size=16",
            ],
        ),
    ];
    for (dir, args) in &runs {
        let mut a = args.clone();
        let d = dir.to_str().unwrap();
        a.extend([
            "--set",
            "eval.episodes=1",
            "--set",
            "eval.every=0",
            "--out",
            d,
        ]);
        let out = bsp(&a);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let cfg: toml::Table = std::fs::read_to_string(dir.join("config.toml"))
            .unwrap()
            .parse()
            .unwrap();
        assert_eq!(
            cfg["env"]["task"].as_str(),
            Some("walker-walk"),
            "{}",
            args[0]
        );
        let again = bsp(&[args[0], "--resume", d, "--task", "walker-stand"]);
        let err = String::from_utf8_lossy(&again.stderr);
        assert!(
            !again.status.success() && err.contains("--task cannot be given beside it"),
            "{err}"
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn pretrain_resumes_and_finetune_experiment_leaves_a_report_with_plots() {
    let tmp = std::env::temp_dir().join(format!("bsp-pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let run_dir = tmp.join("pretrain");
    let small = [
        "collect.n_envs=2",
        "collect.n_steps=100",
        "ppo.minibatch_size=100",
        "ppo.epochs=2",
        "dpt_train.updates_per_round=2",
        "dpt_train.batch=8",
        "probe.episodes=1",
        "probe.windows=16",
        "probe.coverage_states=50",
    ];
    let mut args = vec![
        "pretrain",
        "--body",
        "walker",
        "--algo",
        "ppo",
        "--log",
        "--out",
        run_dir.to_str().unwrap(),
    ];
    for s in small.iter().chain(&["rounds=1"]) {
        args.extend(["--set", s]);
    }
    let o = bsp(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in [
        "config.toml",
        "metrics.jsonl",
        "dpt/model.safetensors",
        "dpt/normalizer.json",
        "buffer.json",
    ] {
        assert!(run_dir.join(f).exists(), "{f} missing");
    }
    let m: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(run_dir.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    for k in [
        "mlm_loss_train",
        "mlm_loss_heldout",
        "next_state_error_heldout",
        "intrinsic_mean",
        "intrinsic_std",
        "task_mix",
        "truncations",
        "action_saturation",
        "coverage_knn_entropy",
    ] {
        assert!(m.get(k).is_some(), "metric {k} missing");
    }
    // A second start into the same directory is refused; --resume of a finished run changes nothing.
    let again = bsp(&args);
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));
    let resumed = bsp(&["pretrain", "--resume", run_dir.to_str().unwrap(), "--log"]);
    assert!(
        resumed.status.success(),
        "{}",
        String::from_utf8_lossy(&resumed.stderr)
    );
    // Unknown keys and the task reward in the dead-end rule are refused by name.
    let bad = bsp(&[
        "pretrain",
        "--set",
        "dpt_train.epochs=3",
        "--out",
        tmp.join("bad").to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("epochs"));
    // Fine-tuning both inits through the experiment, then the report.
    let mut args = vec![
        "experiment",
        "finetune-walker",
        "--tasks",
        "walker-stand",
        "--seeds",
        "1",
        "--steps",
        "128",
        "--pretrain-steps",
        "1",
        "--no-baseline",
        "--variants",
        "ppo-pretrained,ppo-random,sac-pretrained,ppo-pretrained-fresh-norm,ppo-random-pretrained-norm,\
         sac-pretrained-fresh-norm",
    ];
    let runs = tmp.join("runs");
    let results = tmp.join("results");
    args.extend([
        "--runs",
        runs.to_str().unwrap(),
        "--results",
        results.to_str().unwrap(),
    ]);
    for s in &small {
        args.extend(["--pretrain-set", s]);
    }
    for s in [
        "eval.episodes=1",
        "eval.every=0",
        "ppo.n_envs=2",
        "ppo.n_steps=64",
        "ppo.minibatch_size=64",
        "ppo.epochs=1",
        "actor.history=4",
    ] {
        args.extend(["--set", s]);
    }
    for s in [
        "eval.episodes=1",
        "eval.every=0",
        "sac.batch_size=16",
        "actor.history=4",
        "actor.mlp.hidden=[16, 16]",
        "critic.hidden=[16, 16]",
    ] {
        args.extend(["--sac-set", s]);
    }
    let o = bsp(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let res = results.join("finetune-walker");
    let pre = std::fs::read_to_string(res.join("config-walker-stand-ppo-pretrained.toml")).unwrap();
    let rnd = std::fs::read_to_string(res.join("config-walker-stand-ppo-random.toml")).unwrap();
    // SAC's pretrained arm reads the same pretraining run through its frozen DPT actor.
    let sac = std::fs::read_to_string(res.join("config-walker-stand-sac-pretrained.toml")).unwrap();
    assert!(sac.contains("algo = \"sac\"") && sac.contains("pretrain-explorers/walker-ppo-seed0"));
    // The cells this sitting did not run are listed as not run yet.
    let readme = std::fs::read_to_string(res.join("README.md")).unwrap();
    assert!(
        readme.contains("**Partial**") && readme.contains("walker-run sac-random"),
        "{readme}"
    );
    // The pretrained arm loads pretrain-explorers' walker-ppo run of its seed (shared by the two experiments).
    assert!(
        pre.contains("pretrain-explorers/walker-ppo-seed0") && rnd.contains("init = \"random\"")
    );
    // The two arms' resolved configs differ only in finetune.init.
    let diff: Vec<(&str, &str)> = pre
        .lines()
        .zip(rnd.lines())
        .filter(|(a, b)| a != b)
        .collect();
    assert_eq!(diff.len(), 1, "{diff:?}");
    let o = bsp(&["report", res.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let html = std::fs::read_to_string(res.join("report.html")).unwrap();
    assert!(
        html.matches("data:image/png;base64,").count() >= 2,
        "the report has no plots"
    );
    assert!(html.contains("TD-MPC2") && res.join("report.md").exists());
    // A later sitting runs another task: walker-stand's results (same configuration) are carried over from the
    // CSVs, with its run directories gone.
    let stand_csv = std::fs::read_to_string(res.join("walker-stand-ppo-random-seed0.csv")).unwrap();
    for v in ["ppo-random", "ppo-pretrained", "sac-pretrained"] {
        std::fs::remove_dir_all(
            runs.join("finetune-walker")
                .join(format!("walker-stand-{v}-seed0")),
        )
        .unwrap();
    }
    let mut walk = args.clone();
    walk[3] = "walker-walk";
    let o = bsp(&walk);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains(
            "walker-stand ppo-random: 1 seed(s) finished earlier, carried into the results"
        )
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(res.join("summary.json")).unwrap()).unwrap();
    let tasks: std::collections::BTreeSet<&str> = summary["entries"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["task"].as_str().unwrap())
        .collect();
    assert_eq!(tasks, ["walker-stand", "walker-walk"].into_iter().collect());
    // The command regenerates the whole experiment (every task and variant).
    let command = summary["command"].as_str().unwrap();
    assert!(
        !command.contains("--tasks") && !command.contains("--variants"),
        "{command}"
    );
    assert_eq!(
        std::fs::read_to_string(res.join("walker-stand-ppo-random-seed0.csv")).unwrap(),
        stand_csv
    );
    assert!(res.join("learning_curve_walker-walk.png").exists());
    // Each pretrained cell's seed records the backbone it was fine-tuned from (one pretraining run: one digest),
    // and a carried seed whose recorded backbone this sitting's pretraining run does not reproduce is refused by
    // name, with the file to delete.
    let backbones = std::fs::read_to_string(res.join("backbones.csv")).unwrap();
    let rows: Vec<Vec<&str>> = backbones
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert!(
        rows.iter()
            .any(|r| r[..3] == ["walker-stand", "sac-pretrained", "0"])
            && rows
                .iter()
                .any(|r| r[..3] == ["walker-walk", "ppo-pretrained", "0"])
            && rows.iter().all(|r| r[3].len() == 64 && r[3] == rows[0][3])
            && !rows.iter().any(|r| r[1] == "ppo-random"),
        "{backbones}"
    );
    let tampered = backbones.replace(
        &format!("walker-stand,sac-pretrained,0,{}", rows[0][3]),
        &format!("walker-stand,sac-pretrained,0,{}", "0".repeat(64)),
    );
    assert_ne!(tampered, backbones);
    std::fs::write(res.join("backbones.csv"), &tampered).unwrap();
    let o = bsp(&walk);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("walker-stand-sac-pretrained-seed0.csv")
            && !err.contains("walker-stand-ppo-pretrained-seed0.csv")
            && err.contains("do not reproduce"),
        "{err}"
    );
    std::fs::write(res.join("backbones.csv"), &backbones).unwrap();
    // A later session on a fresh machine (no run directory outlives a session, pretraining's included): the
    // seeds in the committed results are not run again, the pretrained arms' included, and nothing changes.
    let pre_cfg = std::fs::read_to_string(res.join("config-pretrain.toml")).unwrap();
    std::fs::remove_dir_all(&runs).unwrap();
    let o = bsp(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8_lossy(&o.stdout);
    for v in [
        "ppo-random",
        "ppo-pretrained",
        "sac-pretrained",
        "ppo-pretrained-fresh-norm",
        "ppo-random-pretrained-norm",
        "sac-pretrained-fresh-norm",
    ] {
        assert!(
            out.contains(&format!(
                "walker-stand {v} seed 0: in the committed results, kept"
            )),
            "{out}"
        );
    }
    assert!(
        !runs.join("pretrain-explorers").exists()
            && !runs
                .join("finetune-walker")
                .join("walker-stand-ppo-random-seed0")
                .exists(),
        "a carried seed was run again"
    );
    assert_eq!(
        std::fs::read_to_string(res.join("walker-stand-ppo-random-seed0.csv")).unwrap(),
        stand_csv
    );
    assert_eq!(
        std::fs::read_to_string(res.join("config-pretrain.toml")).unwrap(),
        pre_cfg
    );
    assert!(
        std::fs::read_to_string(res.join("config-walker-stand-sac-pretrained.toml"))
            .unwrap()
            .contains("pretrain-explorers/walker-ppo-seed0")
    );
    // --sitting-seeds: a sitting runs the first seeds only; the experiment keeps its seed count and lists the rest.
    let mut first = args.clone();
    let i = first.iter().position(|a| *a == "--seeds").unwrap();
    first[i + 1] = "2";
    let results2 = tmp.join("results2");
    let i = first.iter().position(|a| *a == "--results").unwrap();
    first[i + 1] = results2.to_str().unwrap();
    first.extend(["--sitting-seeds", "1"]);
    let o = bsp(&first);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Seed 1 is neither run nor said to be kept.
    assert!(
        !String::from_utf8_lossy(&o.stdout).contains("seed 1:"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    assert!(
        !runs
            .join("finetune-walker")
            .join("walker-stand-ppo-random-seed1")
            .exists()
            && !runs
                .join("pretrain-explorers")
                .join("walker-ppo-seed1")
                .exists()
    );
    let readme2 =
        std::fs::read_to_string(results2.join("finetune-walker").join("README.md")).unwrap();
    assert!(
        readme2.contains("walker-stand ppo-random (1 of 2 seeds)"),
        "{readme2}"
    );
    let s2: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(results2.join("finetune-walker").join("summary.json")).unwrap(),
    )
    .unwrap();
    let c2 = s2["command"].as_str().unwrap();
    assert!(
        c2.contains("--seeds 2") && !c2.contains("--sitting-seeds"),
        "{c2}"
    );
    // Another budget is another experiment: nothing is carried, and walker-stand is not in the summary.
    let mut other = walk.clone();
    let i = other.iter().position(|a| *a == "128").unwrap();
    other[i] = "192";
    let runs2 = tmp.join("runs2");
    let i = other.iter().position(|a| *a == "--runs").unwrap();
    other[i + 1] = runs2.to_str().unwrap();
    // Into the same results directory it is refused (another configuration), and replaces it whole with --force.
    let o = bsp(&other);
    assert!(
        !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--force"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    other.push("--force");
    let o = bsp(&other);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary = std::fs::read_to_string(res.join("summary.json")).unwrap();
    assert!(!summary.contains("walker-stand"), "carried across budgets");
    assert!(
        !res.join("walker-stand-ppo-random-seed0.csv").exists(),
        "a file of the old configuration kept"
    );
}

/// `bsp experiment tdmpc2-walker` with a small model: the seeds run as jobs, the results follow the contract
/// (per-seed CSVs, summary.json with one entry per eval step, plots, README with the settings and the cost), and
/// `--collect-only` rewrites them from the finished runs without starting any.
#[test]
fn tdmpc2_experiment_writes_the_results_contract() {
    let tmp = std::env::temp_dir().join(format!("bsp-tdmpc2-exp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let (runs, results) = (tmp.join("runs"), tmp.join("results"));
    let mut args = vec![
        "experiment".to_string(),
        "tdmpc2-walker".into(),
        "--tasks".into(),
        "walker-stand".into(),
        "--seeds".into(),
        "2".into(),
        "--steps".into(),
        "600".into(),
        "--runs".into(),
        runs.display().to_string(),
        "--results".into(),
        results.display().to_string(),
    ];
    for s in [
        "tdmpc2.seed_steps=100",
        "tdmpc2.enc_dim=32",
        "tdmpc2.mlp_dim=32",
        "tdmpc2.latent_dim=16",
        "tdmpc2.batch_size=16",
        "tdmpc2.num_samples=32",
        "tdmpc2.num_elites=8",
        "tdmpc2.num_pi_trajs=4",
        "tdmpc2.iterations=2",
        "tdmpc2.log_every=50",
        "eval.episodes=1",
        "eval.every=300",
    ] {
        args.extend(["--set".to_string(), s.to_string()]);
    }
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = bsp(&refs);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dir = results.join("tdmpc2-walker");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let entries = summary["entries"].as_array().unwrap();
    let steps: Vec<u64> = entries
        .iter()
        .map(|e| e["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, [0, 300, 600]);
    assert!(
        entries
            .iter()
            .all(|e| e["seeds"] == 2 && e["variant"] == "tdmpc2")
    );
    for f in [
        "walker-stand-tdmpc2-seed0.csv",
        "walker-stand-tdmpc2-seed1.csv",
        "learning_curve_walker-stand.png",
        "learning_curve_walker-stand.svg",
        "eval_curves.csv",
        "config-walker-stand-seed0.toml",
    ] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    let readme = std::fs::read_to_string(dir.join("README.md")).unwrap();
    assert!(
        readme.contains("Complete.") && readme.contains("MPPI 2 iterations x 32 samples"),
        "{readme}"
    );
    assert!(readme.contains("The authors at 100000 environment steps (3 seeds)"));
    args.push("--collect-only".into());
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let again = bsp(&refs);
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    let _ = std::fs::remove_dir_all(&tmp);
}

/// ddpg-divergence, ablations-walker and cheetah-autoconfig at a tiny scale (one 400-step pretraining round, 300
/// fine-tuning steps): all write the results contract, the DDPG runs log saturation, ablations-walker's BSP arm is
/// finetune-walker's `sac-pretrained` run (shared) and its full-observation arm fine-tunes with the reward feature;
/// a second sitting without the run directories carries the committed seeds, and not one whose recorded
/// configuration differs.
#[test]
fn ddpg_and_ablation_experiments_write_the_results_contract() {
    let tmp = std::env::temp_dir().join(format!("bsp-issue19-exp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let (runs, results) = (tmp.join("runs"), tmp.join("results"));
    let pre = [
        "collect.n_envs=2",
        "collect.n_steps=200",
        "ppo.minibatch_size=200",
        "ppo.epochs=2",
        "dpt_train.updates_per_round=4",
        "dpt_train.batch=8",
        "probe.episodes=1",
        "probe.windows=16",
        "probe.coverage_states=50",
    ];
    let small = [
        "sac.learning_starts=100",
        "sac.batch_size=32",
        "sac.log_every=100",
        "eval.episodes=1",
        "eval.every=300",
    ];
    let go = |name: &str, extra: &[&str], set_flag: &str| {
        let mut a: Vec<String> = [
            "experiment",
            name,
            "--seeds",
            "1",
            "--steps",
            "300",
            "--pretrain-steps",
            "400",
            "--runs",
            runs.to_str().unwrap(),
            "--results",
            results.to_str().unwrap(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        a.extend(extra.iter().map(|s| s.to_string()));
        if name != "cheetah-autoconfig" {
            a.extend(["--tasks".into(), "walker-stand".into()]);
        }
        for s in pre {
            a.extend(["--pretrain-set".into(), s.into()]);
        }
        // (cheetah-autoconfig: the probe's learning_starts must not be overridden)
        for s in small
            .iter()
            .filter(|s| name != "cheetah-autoconfig" || !s.starts_with("sac.learning_starts"))
        {
            a.extend([set_flag.to_string(), s.to_string()]);
        }
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        let o = bsp(&refs);
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let dir = results.join(name);
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(summary["experiment"], name);
        (dir, summary, String::from_utf8_lossy(&o.stdout).to_string())
    };
    let ddpg_args: [&str; 2] = ["--variants", "ddpg,sac-soft"];
    let (dir, summary, _) = go("ddpg-divergence", &ddpg_args, "--set");
    let variants: Vec<&str> = summary["entries"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["variant"].as_str().unwrap())
        .collect();
    assert!(
        variants.contains(&"ddpg") && variants.contains(&"sac-soft"),
        "{variants:?}"
    );
    let metrics = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    assert!(metrics.starts_with("task,variant,seed,step,action_saturation"));
    assert!(
        metrics
            .lines()
            .any(|l| l.starts_with("walker-stand,ddpg,0,"))
    );
    for f in [
        "saturation_walker-stand.png",
        "saturation_walker-stand.svg",
        "README.md",
    ] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    let abl_args: [&str; 2] = ["--variants", "bsp,full-obs"];
    let (dir, summary, _) = go("ablations-walker", &abl_args, "--sac-set");
    assert_eq!(
        summary["entries"].as_array().unwrap().len(),
        4,
        "2 variants x evals at 0 and 300"
    );
    assert!(
        runs.join("finetune-walker/walker-stand-sac-pretrained-seed0/final_eval.json")
            .exists()
    );
    let cfg = std::fs::read_to_string(
        runs.join("ablations-walker/walker-stand-full-obs-seed0/config.toml"),
    )
    .unwrap();
    assert!(cfg.contains("reward_in_obs = true"), "{cfg}");
    let pre_csv = std::fs::read_to_string(dir.join("pretrain.csv")).unwrap();
    assert_eq!(pre_csv.lines().count(), 3, "{pre_csv}");
    // cheetah-autoconfig: the probe's preset reaches the auto-config arm's runs and only them.
    let (dir, summary, _) = go("cheetah-autoconfig", &[], "--sac-set");
    assert_eq!(summary["entries"].as_array().unwrap().len(), 4);
    assert!(dir.join("cheetah-run-probe.toml").exists());
    let cfg = |v: &str| {
        std::fs::read_to_string(runs.join(format!(
            "cheetah-autoconfig/cheetah-run-{v}-seed0/config.toml"
        )))
        .unwrap()
    };
    assert!(cfg("auto-config").contains("learning_starts = 300"));
    assert!(cfg("walker-presets").contains("learning_starts = 100"));
    // Across sittings: with the run directories gone, a second sitting carries every committed seed (its recorded
    // configurations are this invocation's), trains nothing and writes the same per-seed files.
    let files = |name: &str| -> Vec<(String, String)> {
        let mut v: Vec<(String, String)> = std::fs::read_dir(results.join(name))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| {
                p.extension().is_some_and(|x| x == "csv" || x == "toml")
                    && !p.ends_with("cheetah-run-probe.toml")
            })
            .map(|p| {
                (
                    p.file_name().unwrap().to_string_lossy().to_string(),
                    std::fs::read_to_string(&p).unwrap(),
                )
            })
            .collect();
        v.sort();
        v
    };
    let names = ["ddpg-divergence", "ablations-walker", "cheetah-autoconfig"];
    let before: Vec<_> = names.iter().map(|n| files(n)).collect();
    assert!(
        before[0]
            .iter()
            .any(|f| f.0 == "config-pretrain-walker.toml")
            && before[1]
                .iter()
                .any(|f| f.0 == "config-walker-stand-bsp.toml")
            && before[2]
                .iter()
                .any(|f| f.0 == "config-pretrain-auto-config.toml"),
        "recorded configurations missing"
    );
    // A reading written into a README is carried by the next sitting, once.
    let readme = results.join("ddpg-divergence/README.md");
    let text = std::fs::read_to_string(&readme).unwrap();
    std::fs::write(
        &readme,
        text.replace(
            "(Not written yet: the runs are not finished.)",
            "Read by hand.",
        ),
    )
    .unwrap();
    std::fs::rename(&runs, tmp.join("runs-gone")).unwrap();
    let (_, _, out) = go("ddpg-divergence", &ddpg_args, "--set");
    assert!(
        out.contains("walker-stand sac-soft seed 0: in the committed results, kept"),
        "{out}"
    );
    let (_, _, out) = go("ablations-walker", &abl_args, "--sac-set");
    assert!(
        out.contains("walker-stand bsp seed 0: in the committed results, kept"),
        "{out}"
    );
    go("cheetah-autoconfig", &[], "--sac-set");
    fn walk(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else {
                out.push(p);
            }
        }
    }
    let mut trained = Vec::new();
    walk(&runs, &mut trained);
    trained.retain(|p| p.ends_with("config.toml"));
    assert!(
        trained.is_empty(),
        "a carried seed was trained again: {trained:?}"
    );
    for (n, b) in names.iter().zip(&before) {
        assert_eq!(&files(n), b, "{n}: the carried results differ");
        let text = std::fs::read_to_string(results.join(n).join("README.md")).unwrap();
        assert_eq!(text.matches("## Reading").count(), 1, "{n}: {text}");
    }
    let text = std::fs::read_to_string(&readme).unwrap();
    assert_eq!(text.matches("Read by hand.").count(), 1, "{text}");
    assert!(!text.contains("Not written yet"), "{text}");
    // A recorded configuration that is not this invocation's is not carried: the seed is listed as not finished.
    let rec = results.join("ddpg-divergence/config-walker-stand-ddpg.toml");
    let text = std::fs::read_to_string(&rec).unwrap();
    assert!(text.contains("tau = 0.005"), "{text}");
    std::fs::write(&rec, text.replace("tau = 0.005", "tau = 0.01")).unwrap();
    let mut again: Vec<&str> = vec!["--collect-only"];
    again.extend(ddpg_args);
    let (_, _, _) = go("ddpg-divergence", &again, "--set");
    let readme = std::fs::read_to_string(results.join("ddpg-divergence/README.md")).unwrap();
    assert!(
        readme.contains("walker-stand ddpg seed 0")
            && !readme.contains("walker-stand sac-soft seed 0"),
        "{readme}"
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}

/// `bsp sweep`: a spec expands into runs (listed with their array indices), runs here two at a time, a second
/// invocation keeps what finished, one index alone is what an array task runs, `--collect` writes the results
/// contract, and `--slurm --dry-run` prints the job array without submitting.
#[test]
fn a_sweep_runs_locally_resumes_and_collects_and_writes_its_job_array() {
    let tmp = std::env::temp_dir().join(format!("bsp-sweep-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let spec = tmp.join("sweep.toml");
    std::fs::write(
        &spec,
        format!(
            "name = \"smoke\"\ntasks = [\"walker-stand\"]\nseeds = 2\nsteps = 400\nruns = \"{}\"\n\
             [variants.sac-mlp]\ncommand = \"train\"\nalgo = \"sac\"\nsets = [\"sac.batch_size=32\", \
             \"actor.mlp.hidden=[32, 32]\", \"critic.hidden=[32, 32]\", \"eval.episodes=1\", \"eval.every=200\"]\n\
             [variants.ddpg-random]\ncommand = \"finetune\"\nalgo = \"ddpg\"\ninit = \"random\"\nsets = \
             [\"sac.batch_size=32\", \"actor.history=4\", \"eval.episodes=1\", \"eval.every=200\"]\n\
             [slurm]\ntime = \"00:10:00\"\nmax_parallel = 2\n",
            tmp.join("runs").display()
        ),
    )
    .unwrap();
    let s = spec.to_str().unwrap();
    let list = bsp(&["sweep", s, "--list"]);
    let listed = String::from_utf8_lossy(&list.stdout).to_string();
    assert_eq!(listed.lines().count(), 4, "{listed}");
    assert!(
        listed.starts_with("0\twalker-stand ddpg-random seed 0"),
        "{listed}"
    );
    // Index 3 alone (what array task 3 runs), then the whole sweep: the finished run is kept.
    let one = bsp(&["sweep", s, "--index", "3"]);
    assert!(
        one.status.success(),
        "{}",
        String::from_utf8_lossy(&one.stderr)
    );
    assert!(
        tmp.join("runs/smoke/walker-stand-sac-mlp-seed1/final_eval.json")
            .exists()
    );
    let all = bsp(&["sweep", s, "--jobs", "2"]);
    let out = String::from_utf8_lossy(&all.stdout).to_string();
    assert!(
        all.status.success(),
        "{}",
        String::from_utf8_lossy(&all.stderr)
    );
    assert!(
        out.contains("walker-stand sac-mlp seed 1: done earlier, kept"),
        "{out}"
    );
    let results = tmp.join("results");
    let c = bsp(&[
        "sweep",
        s,
        "--collect",
        "--results",
        results.to_str().unwrap(),
    ]);
    assert!(c.status.success(), "{}", String::from_utf8_lossy(&c.stderr));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("smoke/summary.json")).unwrap())
            .unwrap();
    let entries = summary["entries"].as_array().unwrap();
    let mut cells: Vec<(String, u64)> = entries
        .iter()
        .map(|e| {
            (
                e["variant"].as_str().unwrap().to_string(),
                e["step"].as_u64().unwrap(),
            )
        })
        .collect();
    cells.sort();
    let want: Vec<(String, u64)> = ["ddpg-random", "sac-mlp"]
        .iter()
        .flat_map(|v| [(v.to_string(), 0), (v.to_string(), 400)])
        .collect();
    assert_eq!(cells, want, "2 variants x evaluations at 0 and the end");
    assert!(entries.iter().all(|e| e["seeds"] == 2));
    let readme = std::fs::read_to_string(results.join("smoke/README.md")).unwrap();
    assert!(readme.contains("Complete."), "{readme}");
    let dry = bsp(&["sweep", s, "--slurm", "--dry-run"]);
    let script = String::from_utf8_lossy(&dry.stdout).to_string();
    assert!(
        script.contains("#SBATCH --array=0-3%2")
            && script.contains("--index \"$SLURM_ARRAY_TASK_ID\"")
    );
    assert!(
        !tmp.join("runs/smoke/sweep.sbatch").exists(),
        "a dry run writes nothing"
    );
    let bad = bsp(&["sweep", s, "--index", "9"]);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("the sweep has 4 runs"));
    std::fs::remove_dir_all(&tmp).unwrap();
}

/// Issue 39's two experiments at a tiny budget: body-reuse's arms (from scratch, critic features, stage 1's data
/// relabelled, the random-data twin, the body model and its random-init twin) and the linear probes of the backbones over the trained policy's episodes,
/// each writing the results contract; and the commands' bad input named.
#[test]
fn body_reuse_and_linear_probes_write_the_results_contract() {
    let tmp = std::env::temp_dir().join(format!("bsp-issue39-exp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let (runs, results) = (tmp.join("runs"), tmp.join("results"));
    let pre = [
        "collect.n_envs=2",
        "collect.n_steps=200",
        "ppo.minibatch_size=200",
        "ppo.epochs=2",
        "dpt.d_model=16",
        "dpt.heads=2",
        "dpt_train.updates_per_round=4",
        "dpt_train.batch=8",
        "probe.episodes=1",
        "probe.windows=16",
        "probe.coverage_states=50",
    ];
    let small = [
        "sac.learning_starts=100",
        "sac.batch_size=32",
        "sac.log_every=100",
        "eval.episodes=1",
        "eval.every=300",
        "actor.dpt={ d_model = 16, layers = 2, heads = 2 }",
    ];
    let go = |name: &str, extra: &[&str]| {
        let mut a: Vec<String> = [
            "experiment",
            name,
            "--seeds",
            "1",
            "--steps",
            "300",
            "--pretrain-steps",
            "400",
            "--runs",
            runs.to_str().unwrap(),
            "--results",
            results.to_str().unwrap(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        a.extend(extra.iter().map(|s| s.to_string()));
        for s in pre {
            a.extend(["--pretrain-set".into(), s.into()]);
        }
        for s in small {
            // The MLP arms have no DPT to size.
            if name == "linear-probes" && s.starts_with("actor.dpt") {
                continue;
            }
            a.extend(["--sac-set".into(), s.into()]);
        }
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        let o = bsp(&refs);
        assert!(
            o.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let dir = results.join(name);
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(summary["experiment"], name);
        (dir, summary)
    };
    let (dir, summary) = go(
        "body-reuse",
        &[
            "--tasks",
            "walker-run",
            "--variants",
            "critic-features,critic-features-random,data,data-random,model,model-random",
        ],
    );
    let variants: Vec<&str> = summary["entries"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["variant"].as_str().unwrap())
        .collect();
    for v in [
        "critic-features",
        "critic-features-random",
        "data",
        "data-random",
        "model",
        "model-random",
    ] {
        assert!(variants.contains(&v), "{v}: {variants:?}");
        assert!(
            dir.join(format!("walker-run-{v}-seed0.csv")).exists(),
            "{v}"
        );
        let cfg = std::fs::read_to_string(dir.join(format!("config-walker-run-{v}.toml"))).unwrap();
        assert_eq!(
            cfg.contains("critic_features = true"),
            v.starts_with("critic"),
            "{v}"
        );
        assert_eq!(cfg.contains("replay_init"), v.starts_with("data"), "{v}");
        assert_eq!(cfg.contains("model_lr"), v.starts_with("model"), "{v}");
        assert_eq!(
            cfg.contains("model_init = \"random\""),
            v == "model-random",
            "{v}"
        );
    }
    // The model arms log the body model's one-step error on the task's transitions as they run.
    let metrics = std::fs::read_to_string(
        runs.join("body-reuse")
            .join("walker-run-model-seed0")
            .join("metrics.jsonl"),
    )
    .unwrap();
    assert!(metrics.contains("\"model_error_ratio\""), "{metrics}");
    for f in [
        "comparisons.json",
        "learning_curve_walker-run.png",
        "learning_curve_walker-run.svg",
    ] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    let readme = std::fs::read_to_string(dir.join("README.md")).unwrap();
    assert!(
        readme.contains("**Partial**") && readme.contains("cheetah-run"),
        "{readme}"
    );
    // The data arm's run started from the relabelled transitions: its replay holds them beside its own.
    let log = std::fs::read_to_string(
        runs.join("body-reuse")
            .join("walker-run-data-seed0")
            .join("config.toml"),
    )
    .unwrap();
    assert!(log.contains("replay_init"), "{log}");

    let (dir, summary) = go("linear-probes", &[]);
    let entries = summary["entries"].as_array().unwrap();
    // 2 data sets x their targets (next state, 3 rewards, and the return on the policy's) x 2 backbones x 6 features.
    assert_eq!(entries.len(), (5 + 4) * 2 * 6);
    assert!(
        entries
            .iter()
            .all(|e| e["per_seed"].as_array().unwrap().len() == 1)
    );
    for f in [
        "sac-pretrained-seed0.csv",
        "random-random-init-seed0.csv",
        "r2_sac.png",
        "r2_random.svg",
        "README.md",
    ] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    let data = runs.join("linear-probes").join("data-sac");
    let probe = bsp(&[
        "dpt",
        "linear-probe",
        "--backbone",
        runs.join("pretrain-explorers")
            .join("walker-ppo-seed0")
            .to_str()
            .unwrap(),
        "--random-seed",
        "3",
        "--data",
        data.to_str().unwrap(),
        "--returns",
        "--json",
    ]);
    assert!(
        probe.status.success(),
        "{}",
        String::from_utf8_lossy(&probe.stderr)
    );
    let scores: serde_json::Value = serde_json::from_slice(&probe.stdout).unwrap();
    assert_eq!(scores.as_array().unwrap().len(), 6 * 5);
    // Bad input, named.
    let o = bsp(&[
        "env",
        "record",
        "--policy",
        "sac",
        "--out",
        tmp.join("x").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--model"));
    let o = bsp(&[
        "dpt",
        "linear-probe",
        "--backbone",
        tmp.join("nowhere").to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("nowhere"));
    std::fs::remove_dir_all(&tmp).unwrap();
}
