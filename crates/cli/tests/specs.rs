//! Experiments as spec files (issue 41) run as a user runs them: `bsp experiment --spec FILE`.
#[allow(dead_code)]
mod common;
use common::{argv, bsp, bsp_line, bsp_ok, dir_files, has_files, tiny_experiment, tiny_pretrain};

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
    let before = dir_files(&dir);
    std::fs::remove_dir_all(&runs).unwrap();
    go(args(&runs, &["--collect-only"]));
    let after = dir_files(&dir);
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
    let (tmp, runs, results) = common::fresh("bsp-spec-algos");
    std::fs::create_dir_all(&tmp).unwrap();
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
            "name = \"tdmpc2\"\ncommand = \"train\"",
            "name = \"tdmpc2\"\ncommand = \"finetune\"\ninit = \"random\"",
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
        !o.status.success() && err.contains("`finetune` ppo, sac and ddpg"),
        "{err}"
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}

/// A spec fine-tunes with PPO (`command = "finetune"`, `algo = "ppo"`), trains from a configuration file of the
/// repository (`config`), runs a variant on some of its tasks only (`tasks`) and plans seeds per task
/// (`task_seeds`): the runs, the summary's seeds and the README's tables follow.
#[test]
fn a_spec_fine_tunes_with_ppo_and_plans_seeds_per_task() {
    let (tmp, runs, results) = common::fresh("bsp-spec-ppo-ft");
    std::fs::create_dir_all(&tmp).unwrap();
    let spec = tmp.join("ppo-ft.toml");
    std::fs::write(
        &spec,
        r#"
name = "ppo-ft"
tasks = ["walker-stand", "walker-walk"]
steps = 256
seeds = 1
task_seeds = { "walker-stand" = 2 }
eval_at = [256]
set = { "ppo.n_envs" = 2, "ppo.n_steps" = 128, "ppo.minibatch_size" = 64, "ppo.epochs" = 1, "ppo.threads" = 1, "eval.episodes" = 1, "eval.every" = 256 }
[[variants]]
name = "ppo-random"
command = "finetune"
algo = "ppo"
init = "random"
set = { "actor.history" = 4 }
[[variants]]
name = "ppo-mlp"
command = "train"
algo = "ppo"
config = "configs/finetune/{task}.toml"
tasks = ["walker-stand"]
set = { "actor.kind" = "mlp", "finetune.init" = "none" }
[report]
plot_title = "PPO fine-tuning"
intro = "PPO on a random DPT and the MLP from the same file."
plan = "2 on walker-stand, 1 on walker-walk"
"#,
    )
    .unwrap();
    let o = bsp_ok(
        &argv(&format!(
            "experiment --spec {} --runs {} --results {}",
            spec.display(),
            runs.display(),
            results.display()
        ))
        .iter()
        .map(String::as_str)
        .collect::<Vec<_>>(),
    );
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("ppo-ft: results in") && out.contains("(complete)"),
        "{out}"
    );
    let dir = results.join("ppo-ft");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let cells: Vec<(String, String, u64)> = summary["entries"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["step"] == 256)
        .map(|e| {
            (
                e["task"].as_str().unwrap().to_string(),
                e["variant"].as_str().unwrap().to_string(),
                e["seeds"].as_u64().unwrap(),
            )
        })
        .collect();
    let cell = |t: &str, v: &str, n: u64| (t.to_string(), v.to_string(), n);
    assert_eq!(
        cells,
        [
            cell("walker-stand", "ppo-random", 2),
            cell("walker-stand", "ppo-mlp", 2),
            cell("walker-walk", "ppo-random", 1),
        ]
    );
    let ft = std::fs::read_to_string(dir.join("config-walker-stand-ppo-random.toml")).unwrap();
    assert!(
        ft.contains("kind = \"dpt\"") && ft.contains("init = \"random\""),
        "{ft}"
    );
    // The MLP arm starts from configs/finetune/walker-stand.toml (its PPO: ent_coef 0.005, log_std_init -0.5).
    let mlp = std::fs::read_to_string(dir.join("config-walker-stand-ppo-mlp.toml")).unwrap();
    assert!(
        mlp.contains("kind = \"mlp\"")
            && mlp.contains("ent_coef = 0.005")
            && mlp.contains("log_std_init = -0.5"),
        "{mlp}"
    );
    assert!(
        !runs
            .join("ppo-ft")
            .join("walker-walk-ppo-mlp-seed0")
            .exists()
    );
    let readme = std::fs::read_to_string(dir.join("README.md")).unwrap();
    let walk = &readme[readme.find("### walker-walk").expect("walker-walk's table")..];
    assert!(
        walk.contains("| ppo-random |") && !walk.contains("| ppo-mlp |"),
        "{readme}"
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}

/// A `peer` variant (Stable-Baselines3's SAC through `scripts/sb3/sac.py`) runs as a job of the venv's Python, here
/// a stand-in (`BSP_SB3_PYTHON`) that writes what the script writes: its evaluations become the per-seed CSVs, its
/// `config.json` (library versions included) the recorded configuration, and a later sitting without the run
/// directories carries the committed seeds; without the venv a seed still to run is refused by name.
#[test]
fn a_peer_variant_runs_through_the_venv_python_and_is_carried() {
    use std::os::unix::fs::PermissionsExt;
    let (tmp, runs, results) = common::fresh("bsp-spec-peer");
    std::fs::create_dir_all(&tmp).unwrap();
    let python = tmp.join("python");
    std::fs::write(
        &python,
        r#"#!/usr/bin/env bash
set -e
if [ "$1" = "-c" ]; then echo '["2.9.2", "2.15.0"]'; exit 0; fi
[ "$2" = "train" ] || exit 3
shift 2
while [ $# -gt 0 ]; do
  case $1 in --task) task=$2;; --seed) seed=$2;; --steps) steps=$2;; --eval-every) every=$2;;
             --eval-episodes) eps=$2;; --threads) threads=$2;; --out) out=$2;; esac
  shift 2
done
mkdir -p "$out"
printf '{"peer": "stable-baselines3 SAC, MlpPolicy, defaults", "sb3": "2.9.2", "torch": "2.15.0", "task": "%s", "seed": %s, "steps": %s, "eval_every": %s, "eval_episodes": %s, "threads": %s}\n' \
  "$task" "$seed" "$steps" "$every" "$eps" "$threads" > "$out/config.json"
echo "step,mean,return_0" > "$out/eval.csv"
for s in $(seq 0 "$every" "$steps"); do echo "$s,$((s + seed)).000000,$((s + seed)).000000" >> "$out/eval.csv"; done
echo "{\"step\": $steps}" > "$out/final_eval.json"
"#,
    )
    .unwrap();
    std::fs::set_permissions(&python, std::fs::Permissions::from_mode(0o755)).unwrap();
    let spec = tmp.join("peer.toml");
    std::fs::write(
        &spec,
        r#"
name = "peer"
tasks = ["walker-stand"]
steps = 200
seeds = 2
eval_at = [200]
[[variants]]
name = "sb3-sac"
command = "peer"
algo = "sb3-sac"
set = { "eval.episodes" = 1, "eval.every" = 100 }
[report]
plot_title = "the peer"
intro = "SB3's SAC."
plan = "2"
"#,
    )
    .unwrap();
    let go = |python: &std::path::Path| {
        let line = format!(
            "experiment --spec {} --runs {} --results {}",
            spec.display(),
            runs.display(),
            results.display()
        );
        std::process::Command::new(env!("CARGO_BIN_EXE_bsp"))
            .args(argv(&line))
            .env("BSP_SB3_PYTHON", python)
            .output()
            .unwrap()
    };
    let o = go(&python);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dir = results.join("peer");
    let csv = std::fs::read_to_string(dir.join("walker-stand-sb3-sac-seed1.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4, "{csv}");
    assert!(csv.ends_with("200,201.000,201.000\n"), "{csv}");
    let recorded = std::fs::read_to_string(dir.join("config-walker-stand-sb3-sac.json")).unwrap();
    assert!(
        recorded.contains("\"sb3\": \"2.9.2\"") && recorded.contains("\"eval_every\": 100"),
        "{recorded}"
    );
    let summary = std::fs::read_to_string(dir.join("summary.json")).unwrap();
    // A later sitting on a machine without the run directories, the venv or the stand-in carries both seeds.
    std::fs::remove_dir_all(&runs).unwrap();
    let o = go(&tmp.join("no-such-python"));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        out.contains("walker-stand sb3-sac seed 1: in the committed results, kept"),
        "{out}"
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("summary.json")).unwrap(),
        summary
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("config-walker-stand-sb3-sac.json")).unwrap(),
        recorded
    );
    // A seed still to run needs the venv, and says how to make it.
    std::fs::remove_file(dir.join("walker-stand-sb3-sac-seed1.csv")).unwrap();
    let o = go(&tmp.join("no-such-python"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("setup_venv.sh") && err.contains("sb3-sac seed 1"),
        "{err}"
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}

/// pretrain-explorers as a spec whose variants pretrain (issue 41 item 1): two cells (`--cells`, in that order) x
/// 2 seeds of tiny pretraining runs write every round's measures, `summary.json` per cell and round, a plot per
/// metric of the body and the README's table; `--collect-only` without the run directories reproduces the
/// directory byte for byte from the committed CSVs; an unknown cell and a pretraining spec with `tasks` are named.
#[test]
fn pretrain_explorers_runs_as_a_pretraining_spec_and_its_collect_reproduces_it() {
    let (tmp, runs, results) = common::fresh("bsp-spec-explorers");
    let go = |runs: &std::path::Path, extra: &str| {
        let mut line = format!(
            "experiment pretrain-explorers --seeds 2 --steps 400 --runs {} --results {} {extra}",
            runs.display(),
            results.display()
        );
        for s in tiny_pretrain() {
            line.push_str(&format!(" --set {s}"));
        }
        bsp_line(&line)
    };
    let cells = "--cells walker-random-gaussian,walker-ppo";
    let o = go(&runs, cells);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dir = results.join("pretrain-explorers");
    has_files(
        &dir,
        &[
            "walker-random-gaussian-seed0.csv",
            "walker-ppo-seed1.csv",
            "config-walker-ppo.toml",
            "rounds.csv",
            "summary.json",
            "heldout_next_state_walker.svg",
            "explained_variance_walker.png",
        ],
    );
    let readme = std::fs::read_to_string(dir.join("README.md")).unwrap();
    let rows: Vec<&str> = readme
        .lines()
        .filter(|l| l.starts_with("| walker |"))
        .collect();
    assert!(
        rows.len() == 2 && rows[0].starts_with("| walker | random-gaussian |"),
        "{readme}"
    );
    assert!(
        readme.contains("2 seeds each, 1 rounds = 400 environment steps"),
        "{readme}"
    );
    let before = dir_files(&dir);
    std::fs::remove_dir_all(&runs).unwrap();
    let again = go(&runs, &format!("{cells} --collect-only"));
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    assert!(
        before == dir_files(&dir),
        "--collect-only changed the results"
    );
    let bad = go(&runs, "--cells walker-dqn --collect-only");
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown cell \"walker-dqn\""));
    let spec = tmp.join("bad.toml");
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../configs/experiments/pretrain-explorers.toml"),
    )
    .unwrap()
    .replace(
        "bodies = [\"walker\", \"humanoid\"]",
        "tasks = [\"walker-stand\"]",
    );
    std::fs::write(&spec, text).unwrap();
    let o = bsp(&["experiment", "--spec", spec.to_str().unwrap()]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("names `bodies`, not `tasks`"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}
