//! Experiments as spec files (issue 41) run as a user runs them: `bsp experiment --spec FILE`.
#[allow(dead_code)]
mod common;
use common::{argv, bsp, bsp_line, bsp_ok, has_files, tiny_experiment, tiny_pretrain};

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
    has_files(
        &dir,
        &[
            "playground-walker-run-sac-mlp-norm-seed0.csv",
            "playground-walker-run-data-seed0.csv",
            "config-pretrain-playground-walker-run-data.toml",
            "pretraining.csv",
            "summary.json",
            "comparisons.json",
            "learning_curve_playground-walker-run.svg",
        ],
    );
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

/// Issue 41 item 2 through the spec runner: a spec's variants may train with any algorithm (`algo = "ppo"`,
/// `"tdmpc2"` beside the off-policy ones), each run's configuration recorded as its algorithm's, and a second
/// sitting without the run directories carries both.
#[test]
fn a_spec_trains_ppo_and_tdmpc2_variants_and_carries_them() {
    let tmp = std::env::temp_dir().join(format!("bsp-spec-algos-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let (runs, results) = (tmp.join("runs"), tmp.join("results"));
    let spec = tmp.join("algos.toml");
    std::fs::write(
        &spec,
        r#"
name = "algos"
tasks = ["walker-stand"]
steps = 512
seeds = 1
eval_at = [512]
[[variants]]
name = "ppo-mlp"
command = "train"
algo = "ppo"
set = { "ppo.n_envs" = 2, "ppo.n_steps" = 128, "ppo.minibatch_size" = 64, "ppo.epochs" = 1, "ppo.threads" = 1, "eval.episodes" = 1, "eval.every" = 256 }
[[variants]]
name = "tdmpc2"
command = "train"
algo = "tdmpc2"
set = { "tdmpc2.seed_steps" = 200, "tdmpc2.enc_dim" = 16, "tdmpc2.mlp_dim" = 16, "tdmpc2.latent_dim" = 8, "tdmpc2.num_q" = 2, "tdmpc2.batch_size" = 8, "tdmpc2.num_samples" = 16, "tdmpc2.num_elites" = 4, "tdmpc2.num_pi_trajs" = 2, "tdmpc2.iterations" = 1, "tdmpc2.log_every" = 100, "eval.episodes" = 1, "eval.every" = 256 }
[report]
plot_title = "any algorithm"
intro = "A PPO and a TD-MPC2 variant."
plan = "1 each"
"#,
    )
    .unwrap();
    let go = |extra: &[&str]| {
        let mut a = argv(&format!(
            "experiment --spec {} --runs {} --results {}",
            spec.display(),
            runs.display(),
            results.display()
        ));
        a.extend(extra.iter().map(|s| s.to_string()));
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        String::from_utf8_lossy(&bsp_ok(&refs).stdout).to_string()
    };
    go(&[]);
    let dir = results.join("algos");
    let summary = std::fs::read_to_string(dir.join("summary.json")).unwrap();
    for v in ["ppo-mlp", "tdmpc2"] {
        assert!(
            summary.contains(&format!("\"variant\": \"{v}\"")),
            "{summary}"
        );
        assert!(dir.join(format!("walker-stand-{v}-seed0.csv")).exists());
    }
    let td = std::fs::read_to_string(dir.join("config-walker-stand-tdmpc2.toml")).unwrap();
    assert!(
        td.contains("algo = \"tdmpc2\"") && td.contains("seed = 0"),
        "{td}"
    );
    let ppo = std::fs::read_to_string(dir.join("config-walker-stand-ppo-mlp.toml")).unwrap();
    assert!(
        ppo.contains("[ppo]") && ppo.contains("n_steps = 128"),
        "{ppo}"
    );
    let before = std::fs::read_to_string(dir.join("summary.json")).unwrap();
    std::fs::remove_dir_all(&runs).unwrap();
    let out = go(&[]);
    for v in ["ppo-mlp", "tdmpc2"] {
        assert!(
            out.contains(&format!(
                "walker-stand {v} seed 0: in the committed results, kept"
            )),
            "{out}"
        );
    }
    assert_eq!(
        std::fs::read_to_string(dir.join("summary.json")).unwrap(),
        before
    );
    // An algorithm `finetune` does not take is named.
    let text = std::fs::read_to_string(&spec).unwrap();
    std::fs::write(
        &spec,
        text.replacen(
            "command = \"train\"",
            "command = \"finetune\"\ninit = \"random\"",
            1,
        ),
    )
    .unwrap();
    let o = bsp_line(&format!(
        "experiment --spec {} --collect-only",
        spec.display()
    ));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("`finetune` sac and ddpg"),
        "{err}"
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}
