//! A spec variant that runs a peer implementation (`command = "peer"`): `algo = "sb3-sac"`, Stable-Baselines3's SAC
//! at its defaults through `scripts/sb3/sac.py train` in the SB3 venv (`bash scripts/sb3/setup_venv.sh`). Its run
//! directory holds `eval.csv` in bsp's format, `config.json` (what ran) and, at the end, `final_eval.json`; SB3
//! cannot resume bit for bit, so an unfinished run starts again. The budget, the seed and the evaluation schedule
//! are the experiment's (those of the task's SAC preset after the spec's overrides).
use crate::jobs::Job;
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};

/// One peer run: the configuration it records and the program that makes it.
pub(crate) struct PeerRun {
    pub want: serde_json::Value,
    pub python: PathBuf,
    pub args: Vec<String>,
}

/// The peer run of `task` seed `seed` in `dir`, `steps` environment steps, evaluated every `eval.0` steps on
/// `eval.1` episodes.
pub(crate) fn peer_run(
    task: &str,
    seed: u64,
    steps: usize,
    eval: (usize, usize),
    dir: &Path,
) -> Result<PeerRun> {
    // The venv is needed to run it (checked in `peer_job`), not to compare a recorded configuration.
    let python = bsp_core::sb3_python(None);
    let script = bsp_core::repo_root().join("scripts/sb3/sac.py");
    let mut args = vec![script.display().to_string(), "train".into()];
    for (k, v) in [
        ("--task", task.to_string()),
        ("--seed", seed.to_string()),
        ("--steps", steps.to_string()),
        ("--eval-every", eval.0.to_string()),
        ("--eval-episodes", eval.1.to_string()),
        ("--threads", "1".into()),
        ("--out", dir.display().to_string()),
    ] {
        args.extend([k.to_string(), v]);
    }
    Ok(PeerRun {
        want: peer_config(&python, task, seed, steps, eval)?,
        python,
        args,
    })
}

/// The peer's recorded configuration (what `scripts/sb3/sac.py train` writes to config.json).
fn peer_config(
    python: &Path,
    task: &str,
    seed: u64,
    steps: usize,
    eval: (usize, usize),
) -> Result<serde_json::Value> {
    // Without the venv (a session that only collects, or runs other variants) the versions are unknown: such a
    // configuration matches recorded ones only in its portable form, which leaves the versions out.
    if !python.exists() {
        return Ok(peer_json(
            task,
            seed,
            steps,
            eval,
            serde_json::json!([null, null]),
        ));
    }
    let versions = std::process::Command::new(python)
        .args([
            "-c",
            "import stable_baselines3, torch, json; print(json.dumps([stable_baselines3.__version__, torch.__version__]))",
        ])
        .output()
        .with_context(|| format!("cannot run {}", python.display()))?;
    let v: serde_json::Value = serde_json::from_slice(&versions.stdout).with_context(|| {
        format!(
            "{} cannot import stable_baselines3 and torch",
            python.display()
        )
    })?;
    Ok(peer_json(task, seed, steps, eval, v))
}

fn peer_json(
    task: &str,
    seed: u64,
    steps: usize,
    eval: (usize, usize),
    v: serde_json::Value,
) -> serde_json::Value {
    serde_json::json!({
        "peer": "stable-baselines3 SAC, MlpPolicy, defaults",
        "sb3": v[0],
        "torch": v[1],
        "task": task,
        "seed": seed,
        "steps": steps,
        "eval_every": eval.0,
        "eval_episodes": eval.1,
        "threads": 1,
    })
}

/// A peer configuration without the seed and the library versions (the venv's pins fix them, and a session without
/// the venv cannot read them): the form recorded and wanted configurations are compared in.
pub(crate) fn portable(v: &serde_json::Value) -> serde_json::Value {
    let mut v = v.clone();
    v["seed"] = 0.into();
    if let Some(m) = v.as_object_mut() {
        m.remove("sb3");
        m.remove("torch");
    }
    v
}

/// Whether the peer configuration recorded at `path` is `want` (in portable form).
pub(crate) fn recorded_is(path: &Path, want: &serde_json::Value) -> bool {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|got| portable(&got) == portable(want))
}

/// The job that (re)starts a peer run, or None when it finished with this configuration; a run directory of
/// another configuration is refused.
pub(crate) fn peer_job(
    p: &PeerRun,
    dir: &Path,
    label: String,
    steps: usize,
) -> Result<Option<Job>> {
    if !p.python.exists() {
        bail!(
            "{label} needs the Stable-Baselines3 venv ({} not found): run `bash scripts/sb3/setup_venv.sh`, or leave \
             the variant out (--variants)",
            p.python.display()
        );
    }
    let config = dir.join("config.json");
    if config.exists() && !recorded_is(&config, &p.want) {
        bail!(
            "{} was run with another configuration than this experiment's; move it away",
            dir.display()
        );
    }
    if dir.join("final_eval.json").exists() {
        println!("{label}: done earlier, kept ({})", dir.display());
        return Ok(None);
    }
    Ok(Some(Job {
        program: Some(p.python.clone()),
        label,
        log: crate::experiment::log_beside(dir),
        dir: dir.to_path_buf(),
        args: p.args.clone(),
        total: steps as u64,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A session without the SB3 venv still recognises the peer's committed results: its configuration, versions
    /// unknown, matches the recorded one (versions known) in portable form, and only there.
    #[test]
    fn peer_results_are_recognised_without_the_venv() {
        let missing = Path::new("/nonexistent/sb3-venv/bin/python");
        let here = peer_config(missing, "walker-stand", 2, 100_000, (10_000, 10)).unwrap();
        let mut recorded = peer_json(
            "walker-stand",
            0,
            100_000,
            (10_000, 10),
            serde_json::json!(["2.9.2", "2.15.0+cu132"]),
        );
        assert_ne!(recorded, here);
        assert_eq!(portable(&recorded), portable(&here));
        // Another budget or evaluation schedule is another configuration.
        recorded["steps"] = 50_000.into();
        assert_ne!(portable(&recorded), portable(&here));
        let other = peer_json(
            "walker-stand",
            0,
            100_000,
            (10_000, 5),
            serde_json::json!([null, null]),
        );
        assert_ne!(portable(&other), portable(&here));
    }
}
