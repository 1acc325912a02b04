//! One test per finding of issue 16's review: results directories that cannot be clobbered, directories bsp did
//! not make left alone, runs retried in place, sizes bounded by memory, strict traces, no silent overwrites, clear
//! checkpoint errors, the divergence guard, and the smaller flag and message fixes.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

#[allow(dead_code)]
mod common;
use common::bsp;

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

fn ok(o: &Output) {
    assert!(o.status.success(), "{}", stderr(o));
}

/// A failure (exit 1, not an abort) whose message contains every one of `words`.
fn refused(o: &Output, words: &[&str]) {
    assert_eq!(o.status.code(), Some(1), "{}", stderr(o));
    for w in words {
        assert!(stderr(o).contains(w), "{w:?} not in: {}", stderr(o));
    }
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bsp-rel-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

fn names(d: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(d)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    v.sort();
    v
}

const SMALL: [&str; 7] = [
    "ppo.n_envs=2",
    "ppo.n_steps=128",
    "ppo.minibatch_size=128",
    "ppo.epochs=1",
    "eval.episodes=1",
    "eval.every=256",
    "total_steps=512",
];

fn with_sets<'a>(mut a: Vec<&'a str>, sets: &[&'a str]) -> Vec<&'a str> {
    for s in sets {
        a.extend(["--set", s]);
    }
    a
}

/// Findings 1 and 2: a copy of the committed results is refused (and left as it was), `--force` replaces it whole,
/// the README states the eval schedule that ran; a seed directory bsp did not make is refused, never deleted.
#[test]
fn experiment_results_are_never_clobbered_nor_mixed() {
    let root = tmp("clobber");
    let committed = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../results/ppo-walker-stand");
    let results = root.join("results");
    let target = results.join("ppo-walker-stand");
    copy_dir(&committed, &target);
    let before = names(&target);
    let summary = std::fs::read(target.join("summary.json")).unwrap();
    let runs = root.join("runs");
    let (r, u) = (results.to_str().unwrap(), runs.to_str().unwrap());
    let sets: Vec<&str> = SMALL
        .iter()
        .copied()
        .filter(|s| !s.starts_with("total_steps"))
        .collect();
    let base = vec![
        "experiment",
        "ppo-walker-stand",
        "--seeds",
        "1",
        "--steps",
        "512",
        "--results",
        r,
        "--runs",
        u,
    ];
    let o = bsp(&with_sets(base.clone(), &sets));
    refused(&o, &["another configuration", "--force"]);
    assert_eq!(names(&target), before);
    assert_eq!(std::fs::read(target.join("summary.json")).unwrap(), summary);
    let mut forced = base.clone();
    forced.push("--force");
    ok(&bsp(&with_sets(forced, &sets)));
    let after = names(&target);
    assert!(
        !after.contains(&"walker-stand-ppo-mlp-seed1.csv".to_string()),
        "{after:?}"
    );
    assert!(!after.contains(&"report.html".to_string()), "{after:?}");
    let readme = std::fs::read_to_string(target.join("README.md")).unwrap();
    assert!(
        !readme.contains("762.6"),
        "the old reading was kept:\n{readme}"
    );
    assert!(
        readme.contains("evaluated every 256 steps on 1 episodes"),
        "{readme}"
    );
    // The spec's per-cell blocks: the final IQM against its goal, the last-5 mean, the peak, the per-seed table.
    assert!(
        readme.contains("Final IQM over seeds: **")
            && readme.contains("; goal >= 600: not met.")
            && readme.contains(
                "last 5 evaluations (single evaluations swing by 100-200 between neighbours): IQM "
            )
            && readme.contains("Peak IQM over the run: ")
            && readme.contains("| step | IQM | 95% CI | per seed |"),
        "{readme}"
    );
    // The same command again regenerates in place (no --force needed).
    ok(&bsp(&with_sets(base.clone(), &sets)));
    // A seed directory of the user's (no marker) is refused and kept with its file.
    let other = root.join("runs2");
    let seed0 = other
        .join("ppo-walker-stand")
        .join("walker-stand-ppo-mlp-seed0");
    std::fs::create_dir_all(&seed0).unwrap();
    std::fs::write(seed0.join("notes.txt"), "mine").unwrap();
    // (Another results directory too: seed 0 of this configuration is in `results` now, and a committed seed is
    // carried without touching its run directory.)
    let results2 = root.join("results2");
    let mut b2 = base.clone();
    b2[7] = results2.to_str().unwrap();
    b2[9] = other.to_str().unwrap();
    let o = bsp(&with_sets(b2, &sets));
    refused(&o, &["not a bsp run directory"]);
    assert_eq!(
        std::fs::read_to_string(seed0.join("notes.txt")).unwrap(),
        "mine"
    );
    // An invalid --set is named before any seed starts.
    let o = bsp(&[
        "experiment",
        "ppo-walker-stand",
        "--seeds",
        "1",
        "--results",
        r,
        "--runs",
        u,
        "--set",
        "ppo.lrr=1",
    ]);
    refused(&o, &["lrr"]);
    let _ = std::fs::remove_dir_all(&root);
}

/// Finding 3 (the start that fails) and the used-directory check: a run that failed at start is retried in place;
/// a directory that is not bsp's is refused whatever it holds.
#[test]
fn a_run_that_failed_at_start_is_retried_in_place() {
    let root = tmp("retry");
    let out = root.join("run");
    let o = out.to_str().unwrap();
    let args = with_sets(vec!["train", "--task", "walker-stand", "--out", o], &SMALL);
    let failed = Command::new(env!("CARGO_BIN_EXE_bsp"))
        .args(&args)
        .env("BSP_MODEL_DIR", root.join("no-models"))
        .output()
        .unwrap();
    refused(&failed, &["setup.py"]);
    assert!(out.join("config.toml").exists());
    let again = bsp(&args);
    ok(&again);
    assert!(
        stderr(&again).contains("again in place"),
        "{}",
        stderr(&again)
    );
    let mine = root.join("mine");
    std::fs::create_dir_all(&mine).unwrap();
    std::fs::write(mine.join("data.csv"), "x").unwrap();
    let m = bsp(&with_sets(
        vec!["train", "--out", mine.to_str().unwrap()],
        &SMALL,
    ));
    refused(&m, &["not a bsp run directory"]);
    // A finished run's directory is refused, and --resume of a finished run says so.
    refused(&bsp(&args), &["finished run"]);
    refused(&bsp(&["train", "--resume", o]), &["finished run"]);
    // pretrain --resume on a train directory names what it holds; --body beside --resume is refused.
    refused(&bsp(&["pretrain", "--resume", o]), &["`bsp train` run"]);
    let o2 = bsp(&["pretrain", "--resume", o, "--body", "walker"]);
    assert!(
        !o2.status.success() && stderr(&o2).contains("--body"),
        "{}",
        stderr(&o2)
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// Finding 4: a size that cannot fit in memory is refused by name instead of aborting.
#[test]
fn sizes_past_memory_are_errors_not_aborts() {
    let root = tmp("mem");
    let o = bsp(&[
        "finetune",
        "--init",
        "random",
        "--set",
        "actor.history=100000",
        "--out",
        root.join("r").to_str().unwrap(),
    ]);
    refused(&o, &["GiB", "actor.history"]);
    let o = bsp(&[
        "pretrain",
        "--set",
        "buffer_capacity=100000000000",
        "--out",
        root.join("p").to_str().unwrap(),
    ]);
    refused(&o, &["GiB", "buffer_capacity"]);
    let _ = std::fs::remove_dir_all(&root);
}

/// Finding 5: traces with wrong-length steps, no steps, or a bad tolerance are refused.
#[test]
fn env_replay_refuses_malformed_traces_and_tolerances() {
    let root = tmp("trace");
    let trace =
        PathBuf::from(env!("BSP_DEFAULT_REFERENCE_DIR")).join("traces/walker-run-out.jsonl");
    let text = std::fs::read_to_string(&trace).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    for n in [3usize, 25] {
        let mut step: serde_json::Value = serde_json::from_str(lines[5]).unwrap();
        step["obs"] = serde_json::json!(vec![0.0; n]);
        let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
        l[5] = step.to_string();
        let p = root.join(format!("obs{n}.jsonl"));
        std::fs::write(&p, l.join("\n")).unwrap();
        refused(
            &bsp(&["env", "replay", p.to_str().unwrap()]),
            &["line 6", "obs values"],
        );
    }
    let header = root.join("header.jsonl");
    std::fs::write(&header, lines[0]).unwrap();
    refused(
        &bsp(&["env", "replay", header.to_str().unwrap()]),
        &["no steps"],
    );
    for tol in ["-1", "nan"] {
        let flag = format!("--tol={tol}");
        refused(
            &bsp(&["env", "replay", trace.to_str().unwrap(), &flag]),
            &["--tol"],
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// Finding 6: `bsp env record` and `bsp dpt train` do not overwrite an existing directory.
#[test]
fn record_and_dpt_train_refuse_an_existing_directory() {
    let root = tmp("overwrite");
    let data = root.join("data");
    ok(&bsp(&[
        "env",
        "record",
        "--task",
        "walker-stand",
        "--steps",
        "2100",
        "--out",
        data.to_str().unwrap(),
    ]));
    let before = std::fs::read(data.join("meta.json")).unwrap();
    refused(
        &bsp(&[
            "env",
            "record",
            "--task",
            "walker-walk",
            "--steps",
            "300",
            "--out",
            data.to_str().unwrap(),
        ]),
        &["not empty"],
    );
    assert_eq!(std::fs::read(data.join("meta.json")).unwrap(), before);
    let run = root.join("dpt");
    let d = data.to_str().unwrap();
    let args = [
        "dpt",
        "train",
        "--data",
        d,
        "--out",
        run.to_str().unwrap(),
        "--steps",
        "2",
        "--batch",
        "4",
    ];
    ok(&bsp(&args));
    refused(&bsp(&args), &["already holds"]);
    let _ = std::fs::remove_dir_all(&root);
}

/// Rewrites the first float of `path`'s first tensor (by name) to NaN.
fn poison(path: &Path) {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut names = st.names();
    names.sort();
    let t = st.tensor(names[0]).unwrap();
    // The data of the first tensor starts where its bytes sit in the file.
    let start = t.data().as_ptr() as usize - bytes.as_ptr() as usize;
    let mut out = bytes.clone();
    out[start..start + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(path, out).unwrap();
}

/// Findings 7 and 8 (finetune's flags) and the divergence guard.
#[test]
fn checkpoint_errors_name_the_problem_and_divergence_stops_the_run() {
    let root = tmp("ckpt");
    let small = [
        "collect.n_envs=2",
        "collect.n_steps=100",
        "ppo.minibatch_size=100",
        "ppo.epochs=1",
        "dpt_train.updates_per_round=1",
        "dpt_train.batch=4",
        "probe.episodes=1",
        "probe.windows=8",
        "probe.coverage_states=20",
        "rounds=1",
    ];
    let hum = root.join("humanoid");
    ok(&bsp(&with_sets(
        vec![
            "pretrain",
            "--body",
            "humanoid",
            "--out",
            hum.to_str().unwrap(),
        ],
        &small,
    )));
    let o = bsp(&[
        "finetune",
        "--init",
        hum.to_str().unwrap(),
        "--out",
        root.join("f1").to_str().unwrap(),
    ]);
    refused(
        &o,
        &["humanoid body", "walker body", "bsp pretrain --body walker"],
    );
    assert!(
        !stderr(&o).contains("DptConfig {"),
        "a debug dump: {}",
        stderr(&o)
    );
    let walker = root.join("walker");
    ok(&bsp(&with_sets(
        vec![
            "pretrain",
            "--body",
            "walker",
            "--out",
            walker.to_str().unwrap(),
        ],
        &small,
    )));
    poison(&walker.join("dpt/model.safetensors"));
    let o = bsp(&[
        "finetune",
        "--init",
        walker.to_str().unwrap(),
        "--out",
        root.join("f2").to_str().unwrap(),
    ]);
    refused(&o, &["NaN", "model.safetensors"]);
    let o = bsp(&[
        "finetune",
        "--init",
        "random",
        "--set",
        "finetune.init=\"elsewhere\"",
        "--out",
        root.join("f3").to_str().unwrap(),
    ]);
    refused(&o, &["--init"]);
    let o = bsp(&[
        "train",
        "--set",
        "seed=none",
        "--out",
        root.join("f4").to_str().unwrap(),
    ]);
    refused(&o, &["not optional"]);
    // Divergence: an absurd learning rate stops the run with a diagnostic file and a non-zero exit.
    let dv = root.join("diverge");
    let o = bsp(&with_sets(
        vec![
            "train",
            "--out",
            dv.to_str().unwrap(),
            "--set",
            "ppo.lr=1e30",
        ],
        &SMALL,
    ));
    refused(&o, &["diverged", "diverged.json"]);
    let d: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dv.join("diverged.json")).unwrap()).unwrap();
    assert!(d["what"].as_str().unwrap().contains("non-finite"), "{d}");
    assert!(!dv.join("final_eval.json").exists());
    // report --out onto a file names it.
    let f = root.join("file.txt");
    std::fs::write(&f, "x").unwrap();
    let res = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../results/ppo-walker-stand");
    refused(
        &bsp(&[
            "report",
            res.to_str().unwrap(),
            "--out",
            f.to_str().unwrap(),
        ]),
        &["file.txt", "is a file"],
    );
    let _ = std::fs::remove_dir_all(&root);
}
