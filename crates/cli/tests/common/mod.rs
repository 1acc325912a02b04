//! What the `bsp` command-line tests share: running the binary, and the reference traces' paths.
use std::path::PathBuf;
use std::process::{Command, Output};

/// Runs the built `bsp` with `args`.
pub fn bsp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bsp"))
        .args(args)
        .output()
        .expect("run bsp")
}

/// A file of the reference traces (`scripts/test.sh` makes them), which must exist.
pub fn reference(rel: &str) -> PathBuf {
    let p = PathBuf::from(env!("BSP_DEFAULT_REFERENCE_DIR")).join(rel);
    assert!(
        p.exists(),
        "{} missing: run `bash scripts/test.sh`",
        p.display()
    );
    p
}

/// Runs the built `bsp` with `args` and requires it to succeed (a failure shows its stderr).
pub fn bsp_ok(args: &[&str]) -> Output {
    let out = bsp(args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `bsp experiment NAME` at the tests' tiny budget (1 seed, 300 fine-tuning and 400 pretraining steps) into `runs`
/// and `results`.
pub fn tiny_experiment(
    name: &str,
    runs: &std::path::Path,
    results: &std::path::Path,
) -> Vec<String> {
    argv(&format!(
        "experiment {name} --seeds 1 --steps 300 --pretrain-steps 400 --runs {} --results {}",
        runs.display(),
        results.display()
    ))
}

/// Each of `files` exists in `dir` (the first missing one named).
pub fn has_files(dir: &std::path::Path, files: &[&str]) {
    for f in files {
        assert!(dir.join(f).exists(), "{f} missing in {}", dir.display());
    }
}

/// Every file of `dir` as (file name, bytes), sorted by name: a results directory to compare before and after.
pub fn dir_files(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().to_string(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

/// The variants of a results summary's entries (one per entry).
#[allow(dead_code)]
pub fn summary_variants(summary: &serde_json::Value) -> Vec<&str> {
    let entries = summary["entries"]
        .as_array()
        .expect("summary.json's entries");
    entries
        .iter()
        .map(|e| e["variant"].as_str().unwrap())
        .collect()
}

/// A results directory's README, after [`has_files`] checked `files` are there beside it and the README says each
/// of `says`.
#[allow(dead_code)]
pub fn readme_with(dir: &std::path::Path, files: &[&str], says: &[&str]) -> String {
    has_files(dir, files);
    let readme = std::fs::read_to_string(dir.join("README.md")).expect("the results' README.md");
    for s in says {
        assert!(
            readme.contains(s),
            "{s:?} missing from {}:\n{readme}",
            dir.display()
        );
    }
    readme
}

/// A fresh temporary directory `NAME-<pid>` (an earlier one removed) and its `runs/` and `results/` paths.
pub fn fresh(name: &str) -> (PathBuf, PathBuf, PathBuf) {
    let tmp = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let (runs, results) = (tmp.join("runs"), tmp.join("results"));
    (tmp, runs, results)
}

/// Runs the built `bsp` with a command line's words ([`argv`]).
pub fn bsp_line(line: &str) -> Output {
    let words = argv(line);
    bsp(&words.iter().map(String::as_str).collect::<Vec<_>>())
}

/// [`bsp_line`], required to succeed (a failure shows its stderr).
pub fn bsp_ok_line(line: &str) -> Output {
    let words = argv(line);
    bsp_ok(&words.iter().map(String::as_str).collect::<Vec<_>>())
}

/// A command line's words (split at whitespace; the tests' paths have none).
pub fn argv(line: &str) -> Vec<String> {
    line.split_whitespace().map(str::to_string).collect()
}

/// Runs `bsp` with the `bsp experiment NAME ...` arguments `a`, requires it to succeed and its
/// `results/NAME/summary.json` to name the experiment: (the results directory, the summary, stdout).
pub fn experiment_ok(
    name: &str,
    a: &[String],
    results: &std::path::Path,
) -> (PathBuf, serde_json::Value, String) {
    let refs: Vec<&str> = a.iter().map(String::as_str).collect();
    let o = bsp(&refs);
    assert!(
        o.status.success(),
        "{name}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let dir = results.join(name);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["experiment"], name);
    (dir, summary, String::from_utf8_lossy(&o.stdout).to_string())
}

/// The sets of a pretraining at the tests' small budget (rounds of 2 x 200 steps, few DPT updates, a short probe).
pub const SMALL_PRETRAIN: [&str; 9] = [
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

/// The sets of an off-policy run at the tests' small budget (a short warm-up, small batches, one-episode
/// evaluations every 300 steps).
pub const SMALL_SAC: [&str; 5] = [
    "sac.learning_starts=100",
    "sac.batch_size=32",
    "sac.log_every=100",
    "eval.episodes=1",
    "eval.every=300",
];

/// [`SMALL_PRETRAIN`] with a small DPT: the tests' tiny pretraining.
pub fn tiny_pretrain() -> Vec<&'static str> {
    let mut v = SMALL_PRETRAIN.to_vec();
    v.extend(["dpt.d_model=16", "dpt.heads=2"]);
    v
}

/// Sends SIGTERM to `target` (a pid, or `-PGID` for a process group) and checks that `kill` did.
pub fn sigterm(target: &str) {
    assert!(
        Command::new("kill")
            .args(["-TERM", "--", target])
            .status()
            .unwrap()
            .success(),
        "kill -TERM {target}"
    );
}
