//! Experiments as spec files (issue 41) run as a user runs them: `bsp experiment --spec FILE`.
#[allow(dead_code)]
mod common;
use common::{bsp, bsp_ok, tiny_experiment, tiny_pretrain};

/// Issue 41: an experiment as a spec file (`--spec`, here the committed playground-walker's, issue 40's re-run)
/// writes the results contract with stage 1's table, and `--collect-only` without its run directories reproduces
/// the directory byte for byte (a file another tool wrote beside the results is kept); a bad spec is named.
#[test]
fn an_experiment_spec_runs_and_its_collect_reproduces_it_byte_for_byte() {
    let tmp = std::env::temp_dir().join(format!("bsp-spec-exp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let (runs, results) = (tmp.join("runs"), tmp.join("results"));
    let spec = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs/experiments/playground-walker.toml");
    let args = |runs: &std::path::Path, extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = tiny_experiment("x", runs, &results);
        a[1] = "--spec".into();
        a.insert(2, spec.to_str().unwrap().into());
        a.extend(["--tasks", "playground-walker-run"].map(String::from));
        for s in tiny_pretrain() {
            a.extend(["--pretrain-set".into(), s.into()]);
        }
        for s in [
            "sac.learning_starts=100",
            "sac.batch_size=32",
            "eval.episodes=1",
            "eval.every=300",
        ] {
            a.extend(["--sac-set".into(), s.into()]);
        }
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let go = |a: Vec<String>| {
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        bsp_ok(&refs)
    };
    go(args(&runs, &[]));
    let dir = results.join("playground-walker");
    let readme = std::fs::read_to_string(dir.join("README.md")).unwrap();
    assert!(
        readme.contains("## Stage 1: held-out next-state error")
            && readme.contains("| curiosity | playground-walker |"),
        "{readme}"
    );
    for f in [
        "playground-walker-run-sac-mlp-norm-seed0.csv",
        "playground-walker-run-data-seed0.csv",
        "config-pretrain-playground-walker-run-data.toml",
        "pretraining.csv",
        "summary.json",
        "comparisons.json",
        "learning_curve_playground-walker-run.svg",
    ] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    std::fs::write(dir.join("notes.json"), "{}").unwrap();
    let snapshot = |d: &std::path::Path| -> Vec<(String, Vec<u8>)> {
        let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(d)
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
    };
    let before = snapshot(&dir);
    std::fs::remove_dir_all(&runs).unwrap();
    go(args(&runs, &["--collect-only"]));
    let after = snapshot(&dir);
    assert_eq!(
        before.iter().map(|f| &f.0).collect::<Vec<_>>(),
        after.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    for (b, a) in before.iter().zip(&after) {
        assert!(b.1 == a.1, "{} differs after --collect-only", b.0);
    }
    // A bad spec is named with the file and the key.
    let bad = tmp.join("bad.toml");
    std::fs::write(
        &bad,
        std::fs::read_to_string(&spec)
            .unwrap()
            .replace("pretrain = \"curiosity\"", "pretrain = \"curiousity\""),
    )
    .unwrap();
    let o = bsp(&["experiment", "--spec", bad.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("bad.toml") && e.contains("\"curiousity\" is not one of"),
        "{e}"
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}
