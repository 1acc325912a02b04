//! `bsp sweep` run as a user runs it: an experiment spec locally, by index as array tasks do, resumed, collected,
//! and its Slurm job arrays.
#[allow(dead_code)]
mod common;
use common::{SMALL_SAC, bsp, fresh, tiny_pretrain};

/// `key=value` overrides as a spec's typed table (`{ "key" = value, ... }`).
fn table(sets: &[&str]) -> String {
    let kv: Vec<String> = sets
        .iter()
        .map(|s| {
            let (k, v) = s.split_once('=').unwrap();
            format!("{k:?} = {v}")
        })
        .collect();
    format!("{{ {} }}", kv.join(", "))
}

/// `bsp sweep` on an experiment spec with a pretraining dependency: `--list` gives the pretraining runs and the runs
/// their indices; a run whose pretraining is not finished is refused naming `--pretrain-index`; one pretraining
/// index, then one run index alone (what the arrays' tasks do); the whole sweep here keeps what finished and
/// writes the results; `--collect` writes them again from the runs; `--slurm --dry-run` prints both arrays
/// without submitting; an index past the end and a spec in the old sweep format are named.
#[test]
fn a_sweep_runs_by_index_and_locally_and_collects_and_writes_its_job_arrays() {
    let (tmp, runs, results) = fresh("bsp-sweep");
    std::fs::create_dir_all(&tmp).unwrap();
    let spec = tmp.join("sweep.toml");
    let mut sac = SMALL_SAC.to_vec();
    sac.retain(|s| !s.starts_with("eval.every"));
    sac.push("eval.every=200");
    let mut ddpg = sac.clone();
    ddpg.extend([
        "actor.history=4",
        "actor.dpt.d_model=16",
        "actor.dpt.heads=2",
    ]);
    std::fs::write(
        &spec,
        format!(
            "name = \"smoke\"\ntasks = [\"walker-stand\"]\nsteps = 400\nseeds = 2\npretrain_steps = 400\n\
             eval_at = [400]\n[pretrain.curiosity]\nalgo = \"ppo\"\nvariant = \"ppo\"\nset = {}\n\
             [[variants]]\nname = \"sac-mlp\"\ncommand = \"train\"\nalgo = \"sac\"\nset = {}\n\
             [[variants]]\nname = \"ddpg-pretrained\"\ncommand = \"finetune\"\nalgo = \"ddpg\"\n\
             pretrain = \"curiosity\"\ninit = \"{{pretrain}}\"\nset = {}\n\
             [report]\nplot_title = \"smoke\"\nintro = \"A smoke sweep.\"\nplan = \"2 seeds\"\n\
             [slurm]\ntime = \"00:10:00\"\nmax_parallel = 2\n",
            table(&tiny_pretrain()),
            table(&sac),
            table(&ddpg),
        ),
    )
    .unwrap();
    let (s, r) = (spec.to_str().unwrap(), runs.to_str().unwrap());
    let res = results.to_str().unwrap();
    let sweep = |extra: &[&str]| {
        let mut a = vec!["sweep", s, "--runs", r, "--results", res];
        a.extend(extra);
        bsp(&a)
    };
    let text = |o: &std::process::Output| {
        format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        )
    };
    let list = text(&sweep(&["--list"]));
    let lines: Vec<&str> = list.lines().collect();
    assert_eq!(lines.len(), 6, "{list}");
    assert!(
        lines[0].starts_with("pretrain 0\tpretrain walker-ppo seed 0\t")
            && lines[2].starts_with("0\twalker-stand sac-mlp seed 0\t")
            && lines[3].starts_with("1\twalker-stand ddpg-pretrained seed 0\t"),
        "{list}"
    );
    let early = sweep(&["--index", "1"]);
    assert!(
        !early.status.success() && text(&early).contains("--pretrain-index"),
        "{}",
        text(&early)
    );
    for i in [["--pretrain-index", "0"], ["--index", "1"]] {
        let o = sweep(&i);
        assert!(o.status.success(), "{i:?}: {}", text(&o));
    }
    assert!(
        runs.join("smoke/walker-stand-ddpg-pretrained-seed0/final_eval.json")
            .exists()
    );
    let all = sweep(&["--jobs", "2"]);
    let out = text(&all);
    assert!(all.status.success(), "{out}");
    assert!(
        out.contains("walker-stand ddpg-pretrained seed 0: done earlier, kept"),
        "{out}"
    );
    let c = sweep(&["--collect"]);
    assert!(c.status.success(), "{}", text(&c));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("smoke/summary.json")).unwrap())
            .unwrap();
    let entries = summary["entries"].as_array().unwrap();
    for v in ["sac-mlp", "ddpg-pretrained"] {
        assert!(
            entries
                .iter()
                .any(|e| e["variant"] == v && e["step"] == 400 && e["seeds"] == 2),
            "{v}: {summary}"
        );
    }
    let readme = std::fs::read_to_string(results.join("smoke/README.md")).unwrap();
    assert!(
        readme.contains("A smoke sweep.") && readme.contains("Complete"),
        "{readme}"
    );
    let dry = text(&sweep(&["--slurm", "--dry-run"]));
    for line in [
        "#SBATCH --array=0-1%2",
        "#SBATCH --array=0-3%2",
        &format!("--runs {r} --pretrain-index \"$SLURM_ARRAY_TASK_ID\""),
        &format!("--runs {r} --index \"$SLURM_ARRAY_TASK_ID\""),
    ] {
        assert!(dry.contains(line), "{line} missing from\n{dry}");
    }
    assert!(
        !runs.join("smoke/sweep.sbatch").exists(),
        "a dry run writes nothing"
    );
    assert!(text(&sweep(&["--index", "9"])).contains("the sweep has 4 runs"));
    std::fs::write(
        &spec,
        "name = \"old\"\ntasks = [\"walker-stand\"]\nseeds = 2\nsteps = 400\n[variants.sac]\ncommand = \"train\"\n",
    )
    .unwrap();
    let old = text(&sweep(&["--list"]));
    assert!(old.contains("not an experiment spec"), "{old}");
    std::fs::remove_dir_all(&tmp).unwrap();
}
