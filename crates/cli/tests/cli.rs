//! The `bsp` command line run as a user runs it: environments, probes, benches, recording, DPT and agent training.
#[allow(dead_code)]
mod common;
use common::{bsp, bsp_line, bsp_ok, bsp_ok_line, has_files, reference};
use std::path::PathBuf;
use std::process::Command;

#[test]
fn env_reset_prints_dm_control_state_as_json() {
    let out = bsp_ok(&["env", "reset", "--task", "humanoid-run", "--seed", "42"]);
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
    let ok = bsp_ok(&["env", "replay", trace.to_str().unwrap()]);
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
    for line in [
        "env reset --task walker-fly".to_string(),
        format!("train --task walker-fly --out {out}"),
        format!("train --algo sac --task walker-fly --out {out}"),
        format!("finetune --task walker-fly --init random --out {out}"),
        format!("finetune --algo sac --task walker-fly --init random --out {out}"),
    ] {
        let o = bsp_line(&line);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("unknown task `walker-fly`")
                && err.contains("humanoid-stand")
                && !err.contains("preset"),
            "{line}: {err}"
        );
    }
    // A known task without a preset lists the tasks that have one.
    let o = bsp_line(&format!("train --algo ddpg --task walker-run --out {out}"));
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
        &common::SMALL_PRETRAIN[..],
        &[
            "rounds=1",
            "env.reward_in_obs=true",
            "intrinsic.task_reward_weight=1",
        ],
    ]
    .concat();
    for s in &sets {
        args.extend(["--set", s]);
    }
    bsp_ok(&args);
    let finetune = |extra: &[&str], name: &str| {
        let out_dir = dir.join(name);
        let mut line = format!(
            "finetune --algo sac --task walker-stand --init {} --log --out {} --set total_steps=300 \
             --set sac.learning_starts=100 --set sac.batch_size=32 --set eval.episodes=1",
            pre.display(),
            out_dir.display()
        );
        for s in extra {
            line += &format!(" --set {s}");
        }
        (bsp_line(&line), out_dir)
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
        let o = bsp_line(&format!(
            "probe --task {task} --episodes 1 --json --out {}",
            out.display()
        ));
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
    let humanoid = dir.join("humanoid-stand.toml");
    let o = bsp_line(&format!(
        "train --task walker-stand --auto-config {} --set ppo.log_std_init=-1.0 --set total_steps=256 \
         --set ppo.n_envs=2 --set ppo.n_steps=128 --set ppo.minibatch_size=64 --set ppo.epochs=1 \
         --set eval.every=0 --set eval.episodes=1 --out {}",
        humanoid.display(),
        run.display()
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cfg: toml::Value =
        toml::from_str(&std::fs::read_to_string(run.join("config.toml")).unwrap()).unwrap();
    assert_eq!(cfg["ppo"]["ent_coef"].as_float().unwrap(), 0.0014);
    assert_eq!(cfg["ppo"]["log_std_init"].as_float().unwrap(), -1.0);
    let o = bsp_line(&format!(
        "train --algo tdmpc2 --auto-config {}",
        humanoid.display()
    ));
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no TD-MPC2 settings"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn rollout_prints_a_return_per_task() {
    let out = bsp_ok(&["rollout", "--task", "walker-stand,humanoid-walk"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("walker-stand") && text.contains("humanoid-walk"),
        "{text}"
    );
}

#[test]
fn bench_env_reports_every_figure_as_json() {
    let out = bsp_ok_line(
        "bench env --json --steps 2000 --rounds 1 --envs 2 --body walker --vs-dm-control",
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
    let out = bsp_ok_line(
        "bench env --vs-playground --json --steps 1000 --rounds 1 --envs 2 --body playground-cheetah",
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
    let out = bsp_ok_line(&format!(
        "env record --task walker --steps 1500 --out {}",
        out_dir.display()
    ));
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
    bsp_ok_line(&format!(
        "env record --task walker-walk --steps 3000 --out {}",
        data.display()
    ));
    let run = root.join("run");
    let out = bsp_ok_line(&format!(
        "dpt train --data {} --out {} --steps 4 --batch 8 --eval-every 2",
        data.display(),
        run.display()
    ));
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
    let ev = bsp_ok_line(&format!(
        "dpt eval --model {} --data {} --windows 64 --k 3 --json",
        run.display(),
        data.display()
    ));
    let r: serde_json::Value = serde_json::from_slice(&ev.stdout).unwrap();
    assert_eq!(r["k_step"].as_array().unwrap().len(), 3);
    assert_eq!(r["windows"].as_u64(), Some(64));
    let (e, c) = (
        r["next_state"].as_f64().unwrap(),
        r["copy_last"].as_f64().unwrap(),
    );
    assert!(e.is_finite() && c > 0.0 && (r["ratio"].as_f64().unwrap() - e / c).abs() < 1e-12);
    // A directory without a checkpoint is a clear error naming what it looked for.
    let bad = bsp_line(&format!(
        "dpt eval --model {} --data {}",
        data.display(),
        data.display()
    ));
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("no DPT checkpoint here"));
}

#[test]
fn bench_dpt_reports_inference_and_training_throughput() {
    let out = bsp_ok_line("bench dpt --json --reps 1 --infer-batch 2 --train-batch 4 --window 4");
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
    bsp_ok(&args);
    has_files(
        &out,
        &[
            "config.toml",
            "metrics.jsonl",
            "eval.csv",
            "final_eval.json",
            "checkpoints/final/model.safetensors",
            "checkpoints/final/normalizer.json",
            "tb/events.out.tfevents.bsp",
        ],
    );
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
    let bad = bsp_line(&format!(
        "train --task walker-stand --set ppo.learning_rate=1 --out {o}"
    ));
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
    let runs = [
        (
            train.clone(),
            format!(
                "train --algo ppo --config {ppo} --set total_steps=256 --set ppo.n_envs=2 --set ppo.n_steps=128 \
                 --set ppo.minibatch_size=128"
            ),
        ),
        (
            finetune.clone(),
            format!(
                "finetune --algo sac --init random --config {sac} --set total_steps=64 \
                 --set sac.learning_starts=32 --set sac.batch_size=16"
            ),
        ),
    ];
    for (dir, line) in &runs {
        let d = dir.to_str().unwrap();
        bsp_ok_line(&format!(
            "{line} --set eval.episodes=1 --set eval.every=0 --out {d}"
        ));
        let args = common::argv(line);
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
        let again = bsp(&[&args[0], "--resume", d, "--task", "walker-stand"]);
        let err = String::from_utf8_lossy(&again.stderr);
        assert!(
            !again.status.success() && err.contains("--task cannot be given beside it"),
            "{err}"
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}
