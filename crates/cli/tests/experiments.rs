//! The `bsp` command line run as a user runs it: pretraining, the experiments' results contract, sweeps.
#[allow(dead_code)]
mod common;
use common::{
    SMALL_PRETRAIN, bsp, bsp_ok, experiment_ok, has_files, readme_with, tiny_experiment,
    tiny_pretrain,
};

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
    has_files(
        &run_dir,
        &[
            "config.toml",
            "metrics.jsonl",
            "dpt/model.safetensors",
            "dpt/normalizer.json",
            "buffer.json",
        ],
    );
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
    bsp_ok(&["pretrain", "--resume", run_dir.to_str().unwrap(), "--log"]);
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
        args.extend(["--ppo-set", s]);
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
    let run_config = |v: &str| {
        let dir = runs
            .join("finetune-walker")
            .join(format!("walker-stand-{v}-seed0"));
        std::fs::read_to_string(dir.join("config.toml")).unwrap()
    };
    let (pre, rnd) = (run_config("ppo-pretrained"), run_config("ppo-random"));
    // SAC's pretrained arm reads the same pretraining run through its frozen DPT actor.
    let sac = run_config("sac-pretrained");
    assert!(sac.contains("algo = \"sac\"") && sac.contains("pretrain-explorers/walker-ppo-seed0"));
    // The results record the configurations without this machine's run paths.
    let recorded =
        std::fs::read_to_string(res.join("config-walker-stand-sac-pretrained.toml")).unwrap();
    assert!(recorded.contains("algo = \"sac\"") && !recorded.contains("pretrain-explorers"));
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
    let pre_cfg = std::fs::read_to_string(res.join("config-pretrain-walker.toml")).unwrap();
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
        std::fs::read_to_string(res.join("config-pretrain-walker.toml")).unwrap(),
        pre_cfg
    );
    assert_eq!(
        std::fs::read_to_string(res.join("config-walker-stand-sac-pretrained.toml")).unwrap(),
        recorded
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
        readme2.contains("walker-stand ppo-random seed 1;"),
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

/// `bsp experiment tdmpc2-walker` (a spec with `partial_seeds` and the authors' anchors) with a small model: the
/// seeds run as jobs, the results follow the contract (per-seed CSVs, summary.json with one entry per eval step,
/// plots, the README with the task left out listed as not run), and `--collect-only` counts an unfinished seed at
/// the evaluations it reached, from its run directory and, once that is gone, from its committed CSV.
#[test]
fn tdmpc2_experiment_writes_the_results_contract() {
    let (tmp, runs, results) = common::fresh("bsp-tdmpc2-exp");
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
    let small = [
        "tdmpc2.seed_steps=100",
        "tdmpc2.log_every=50",
        "eval.episodes=1",
        "eval.every=300",
    ];
    for s in bsp_agents::tdmpc2::TINY.into_iter().chain(small) {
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
    readme_with(
        &dir,
        &[
            "walker-stand-tdmpc2-seed0.csv",
            "walker-stand-tdmpc2-seed1.csv",
            "learning_curve_walker-stand.png",
            "learning_curve_walker-stand.svg",
            "config-walker-stand-tdmpc2.toml",
        ],
        &["**Partial**", "not run yet: walker-walk tdmpc2 seeds 0, 1."],
    );
    let config = std::fs::read_to_string(dir.join("config-walker-stand-tdmpc2.toml")).unwrap();
    assert!(
        config.contains("iterations = 2") && config.contains("num_samples = 32"),
        "{config}"
    );
    // Seed 1 cut short after its first evaluation (and not in the results, where it was whole): counted at step 0
    // only, and listed as not finished.
    std::fs::remove_file(dir.join("walker-stand-tdmpc2-seed1.csv")).unwrap();
    let seed1 = runs.join("tdmpc2-walker").join("walker-stand-tdmpc2-seed1");
    std::fs::remove_file(seed1.join("final_eval.json")).unwrap();
    let eval = std::fs::read_to_string(seed1.join("eval.csv")).unwrap();
    let first_two: Vec<&str> = eval.lines().take(2).collect();
    std::fs::write(seed1.join("eval.csv"), first_two.join("\n") + "\n").unwrap();
    args.push("--collect-only".into());
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let seeds_at = || -> Vec<(u64, u64)> {
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        s["entries"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| (e["step"].as_u64().unwrap(), e["seeds"].as_u64().unwrap()))
            .collect()
    };
    let said = "not finished (counted at the evaluations they reached): walker-stand tdmpc2 seed 1";
    for sitting in ["the run directory", "the committed CSV"] {
        bsp_ok(&refs);
        assert_eq!(seeds_at(), [(0, 2), (300, 1), (600, 1)], "from {sitting}");
        readme_with(&dir, &[], &[said]);
        let csv = std::fs::read_to_string(dir.join("walker-stand-tdmpc2-seed1.csv")).unwrap();
        assert_eq!(csv.lines().count(), 2, "{csv}");
        let _ = std::fs::remove_dir_all(&seed1);
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

/// ddpg-divergence, ablations-walker and cheetah-autoconfig at a tiny scale (one 400-step pretraining round, 300
/// fine-tuning steps): all write the results contract, the DDPG runs log saturation, ablations-walker's BSP arm is
/// finetune-walker's `sac-pretrained` run (shared) and its full-observation arm fine-tunes with the reward feature;
/// a second sitting without the run directories carries the committed seeds, and not one whose recorded
/// configuration differs.
#[test]
fn ddpg_and_ablation_experiments_write_the_results_contract() {
    let (tmp, runs, results) = common::fresh("bsp-issue19-exp");
    let pre = SMALL_PRETRAIN;
    let small = common::SMALL_SAC;
    let go = |name: &str, extra: &[&str], set_flag: &str| {
        let mut a = tiny_experiment(name, &runs, &results);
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
        experiment_ok(name, &a, &results)
    };
    let ddpg_args: [&str; 2] = ["--variants", "ddpg,sac-soft"];
    let (dir, summary, _) = go("ddpg-divergence", &ddpg_args, "--sac-set");
    let variants = common::summary_variants(&summary);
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
    has_files(
        &dir,
        &[
            "saturation_walker-stand.png",
            "saturation_walker-stand.svg",
            "README.md",
        ],
    );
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
    let (_, _, out) = go("ddpg-divergence", &ddpg_args, "--sac-set");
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
    let (_, _, _) = go("ddpg-divergence", &again, "--sac-set");
    let readme = std::fs::read_to_string(results.join("ddpg-divergence/README.md")).unwrap();
    assert!(
        readme.contains("walker-stand ddpg seed 0")
            && !readme.contains("walker-stand sac-soft seed 0"),
        "{readme}"
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}

/// Issue 39's two experiments at a tiny budget: body-reuse's arms (from scratch, critic features, stage 1's data
/// relabelled, the random-data twin, the body model and its random-init twin) and the linear probes of the backbones over the trained policy's episodes,
/// each writing the results contract; and the commands' bad input named.
#[test]
fn body_reuse_and_linear_probes_write_the_results_contract() {
    let (tmp, runs, results) = common::fresh("bsp-issue39-exp");
    let pre = tiny_pretrain();
    let mut small = common::SMALL_SAC.to_vec();
    small.push("actor.dpt={ d_model = 16, layers = 2, heads = 2 }");
    let go = |name: &str, extra: &[&str]| {
        let mut a = tiny_experiment(name, &runs, &results);
        a.extend(extra.iter().map(|s| s.to_string()));
        for s in &pre {
            a.extend(["--pretrain-set".into(), (*s).into()]);
        }
        for s in &small {
            // The MLP arms have no DPT to size.
            if name == "linear-probes" && s.starts_with("actor.dpt") {
                continue;
            }
            a.extend(["--sac-set".into(), (*s).into()]);
        }
        let (dir, summary, _) = experiment_ok(name, &a, &results);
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
    let variants = common::summary_variants(&summary);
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
    let run_file = |run: &str, file: &str| {
        std::fs::read_to_string(runs.join("body-reuse").join(run).join(file)).unwrap()
    };
    let metrics = run_file("walker-run-model-seed0", "metrics.jsonl");
    assert!(metrics.contains("\"model_error_ratio\""), "{metrics}");
    let readme = readme_with(
        &dir,
        &[
            "comparisons.json",
            "learning_curve_walker-run.png",
            "learning_curve_walker-run.svg",
        ],
        &["**Partial**", "cheetah-run"],
    );
    // The sitting's --tasks and --variants chose runs, not results: the command is the whole experiment's and the
    // cells not run are listed as missing.
    let command = summary["command"].as_str().unwrap();
    assert!(
        !command.contains("--tasks") && !command.contains("--variants"),
        "{command}"
    );
    assert!(readme.contains("walker-run sac-mlp-norm seed"), "{readme}");
    // The data arm's run started from the relabelled transitions: its replay holds them beside its own.
    let log = run_file("walker-run-data-seed0", "config.toml");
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
    has_files(
        &dir,
        &[
            "sac-pretrained-seed0.csv",
            "random-random-init-seed0.csv",
            "r2_sac.png",
            "r2_random.svg",
            "README.md",
        ],
    );
    let data = runs.join("linear-probes").join("data-sac");
    let probe = bsp_ok(&[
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

/// `--collect-only` never starts a run: with neither a run directory nor a committed seed, pretrain-explorers says
/// which seed is missing and writes no results, and a spec experiment (ppo-walker-stand) lists the seeds not run.
#[test]
fn collect_only_refuses_where_it_would_start_runs() {
    let (_, runs, results) = common::fresh("bsp-collect-only");
    // The experiment's collect with `head` in front: whether it succeeded, and its stderr.
    let collect = |head: &[&str]| -> (bool, String) {
        let mut a = vec!["experiment"];
        a.extend(head);
        a.extend(["--collect-only", "--runs", runs.to_str().unwrap()]);
        a.extend(["--results", results.to_str().unwrap()]);
        let out = bsp(&a);
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        (out.status.success(), err)
    };
    let (ok, err) = collect(&["pretrain-explorers"]);
    assert!(
        !ok && err.contains("seed 0: no finished run directory")
            && err.contains("no committed seed"),
        "{err}"
    );
    assert!(!results.join("pretrain-explorers").exists());
    // A spec experiment (ppo-walker-stand) collects from its run directories or its committed seeds; with
    // neither it starts nothing and writes partial results that name every seed as not run yet.
    let (ok, err) = collect(&["ppo-walker-stand", "--seeds", "2"]);
    assert!(ok, "{err}");
    let readme = std::fs::read_to_string(results.join("ppo-walker-stand/README.md")).unwrap();
    assert!(
        readme.contains("not run yet: walker-stand ppo-mlp seeds 0, 1"),
        "{readme}"
    );
    let started = std::fs::read_dir(runs.join("ppo-walker-stand"))
        .map(|d| d.flatten().filter(|e| e.path().is_dir()).count())
        .unwrap_or(0);
    assert_eq!(started, 0, "a run directory was made");
}

/// Stopping an experiment by its process group (`kill -TERM -- -PGID`, as a terminal's Ctrl-C does) stops every
/// running seed at a checkpoint: each seed sits in a group of its own and gets the runner's one SIGTERM (before,
/// the group's and the runner's, two, and bsp exits at once on a second signal: the seeds died without their stop
/// checkpoint). Iterations are made longer than the runner's 2 s poll, so that a second signal would land inside one.
#[test]
fn stopping_an_experiment_by_its_group_checkpoints_its_seeds() {
    use std::os::unix::process::CommandExt;
    let tmp = std::env::temp_dir().join(format!("bsp-exp-stop-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let (runs, results) = (tmp.join("runs"), tmp.join("results"));
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_bsp"))
        .args([
            "experiment",
            "ppo-walker-stand",
            "--seeds",
            "2",
            "--jobs",
            "2",
        ])
        .args(["--steps", "1000000", "--runs", runs.to_str().unwrap()])
        .args(["--results", results.to_str().unwrap()])
        .args(["--set", "ppo.n_steps=8192", "--set", "ppo.epochs=10"])
        .args(["--set", "eval.every=0"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .process_group(0)
        .spawn()
        .unwrap();
    // The seeds' run directories, once both have logged an iteration.
    let seed_dirs = || -> Vec<std::path::PathBuf> {
        let Ok(d) = std::fs::read_dir(runs.join("ppo-walker-stand")) else {
            return Vec::new();
        };
        d.flatten()
            .map(|e| e.path())
            .filter(|p| p.is_dir())
            .filter(|p| {
                std::fs::read_to_string(p.join("metrics.jsonl"))
                    .is_ok_and(|m| m.lines().count() >= 1)
            })
            .collect()
    };
    let start = std::time::Instant::now();
    while seed_dirs().len() < 2 {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the experiment ended early"
        );
        assert!(
            start.elapsed().as_secs() < 600,
            "no iteration logged in 10 min"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    common::sigterm(&format!("-{}", child.id()));
    let status = child.wait().unwrap();
    let mut err = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
    assert!(
        !status.success() && err.contains("stopped by a signal"),
        "{err}"
    );
    for dir in seed_dirs() {
        let names: Vec<String> = std::fs::read_dir(dir.join("checkpoints"))
            .map(|d| {
                d.flatten()
                    .map(|e| e.file_name().to_string_lossy().to_string())
                    .collect()
            })
            .unwrap_or_default();
        assert!(
            names.iter().any(|n| n.starts_with("step-"))
                && !names.iter().any(|n| n.starts_with(".partial")),
            "{}: {names:?}",
            dir.display()
        );
    }
    let _ = std::fs::remove_dir_all(&tmp);
}
