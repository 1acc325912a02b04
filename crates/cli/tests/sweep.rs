//! `bsp sweep` run as a user runs it: locally, resumed, collected, and its Slurm job array.
#[allow(dead_code)]
mod common;
use common::{bsp, bsp_ok};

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
    bsp_ok(&["sweep", s, "--index", "3"]);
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
