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
    for key in ["qpos", "qvel", "obs"] {
        assert_eq!(got[key], want[key], "{key}");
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
    let out = bsp(&["env", "reset", "--task", "walker-fly"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("unknown task `walker-fly`") && err.contains("humanoid-stand"),
        "{err}"
    );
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
    assert_eq!(rows.len(), 2);
    assert_eq!(
        (rows[0]["kind"].as_str(), rows[1]["kind"].as_str()),
        (Some("inference"), Some("train update"))
    );
    assert!(
        rows.iter()
            .all(|r| r["tokens_per_sec"].as_f64().unwrap() > 0.0)
    );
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
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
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
    assert!(String::from_utf8_lossy(&again.stderr).contains("already holds a run"));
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
