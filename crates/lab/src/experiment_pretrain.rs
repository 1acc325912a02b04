//! Stage 1's runs as every experiment makes them: `bsp pretrain` runs of a body's explorer in
//! `RUNS/pretrain-explorers/<body>-<variant>-seedS`, shared by the experiments that read them (pretrain-explorers
//! itself is a spec, `configs/experiments/pretrain-explorers.toml`, run by `experiment_spec::explorers`).
use crate::jobs::Job;
use anyhow::{Context, Result};
use bsp_pipeline::pretrain::{Algo, PretrainConfig, RoundMetrics, resolve};
use std::path::{Path, PathBuf};

/// The directory (under the runs root) of every pretraining run.
pub(crate) const NAME: &str = "pretrain-explorers";

/// The `bsp pretrain` run of the explorer `algo` named `variant` (`extra`: its overrides of the body's preset) on
/// `body`, seed `seed`, at `steps` environment steps with the user's `user_sets`: its directory
/// (`root/pretrain-explorers/<body>-<variant>-seedS`, absolute), configuration, overrides and rounds. Every
/// experiment's pretraining runs live there, shared (finetune-walker's backbones are pretrain-explorers' walker-ppo
/// runs).
#[allow(clippy::too_many_arguments)]
pub(crate) fn body_run(
    root: &Path,
    body: &str,
    algo: Algo,
    variant: &str,
    extra: &[String],
    seed: u64,
    steps: usize,
    user_sets: &[String],
) -> Result<(PathBuf, PretrainConfig, Vec<String>, usize)> {
    // One thread per run for everything: runs go two at a time on this machine's two cores, and a run's numbers
    // depend on its thread count, so it is fixed whatever --jobs says.
    let mut sets = vec![
        format!("seed={seed}"),
        "collect.threads=1".to_string(),
        "dpt_train.threads=1".to_string(),
    ];
    sets.extend(extra.iter().cloned());
    let rounds = steps.div_ceil(resolve(body, algo, None, &sets)?.steps_per_round());
    sets.push(format!("rounds={rounds}"));
    sets.extend(user_sets.iter().cloned());
    let want = resolve(body, algo, None, &sets)?;
    let dir = root.join(NAME).join(format!("{body}-{variant}-seed{seed}"));
    Ok((std::path::absolute(&dir)?, want, sets, rounds))
}

/// The `bsp pretrain` job of `dir` for configuration `want` (`sets` applied to the `variant` explorer's preset):
/// None when a finished run with that configuration is there; a resume when an unfinished one has a checkpoint;
/// a fresh run otherwise. A run of another configuration is an error.
pub(crate) fn pretrain_job(
    dir: &Path,
    want: &PretrainConfig,
    variant: &str,
    sets: &[String],
    label: String,
    rounds: usize,
) -> Result<Option<Job>> {
    let mut a: Vec<String> = vec!["pretrain".into(), "--log".into()];
    if dir.join("config.toml").exists() {
        crate::jobs::check_recorded(dir, want, |t| PretrainConfig::parse(t, &[]))?;
        if dir.join("buffer.json").exists() {
            println!("{label}: done earlier, kept");
            return Ok(None);
        }
        if dir.join("checkpoints").join("latest").exists() {
            println!("{label}: unfinished, resuming from its checkpoint");
            a.extend(["--resume".into(), dir.display().to_string()]);
        }
        // Else it ended before its first checkpoint: `bsp pretrain --out` starts it again in place (it refuses a
        // directory bsp did not make).
    } else {
        bsp_core::rundir::check_ours(dir, "pretrain")?;
    }
    if a.len() == 2 {
        a.extend([
            "--body".into(),
            want.env.task.clone(),
            "--algo".into(),
            variant.into(),
        ]);
        a.extend(["--out".into(), dir.display().to_string()]);
        for s in sets {
            a.extend(["--set".into(), s.clone()]);
        }
    }
    let log = crate::experiment::log_beside(dir);
    Ok(Some(Job {
        program: None,
        label,
        log,
        dir: dir.to_path_buf(),
        args: a,
        total: rounds as u64,
    }))
}

pub(crate) fn read_metrics(dir: &Path) -> Result<Vec<RoundMetrics>> {
    let p = dir.join("metrics.jsonl");
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            serde_json::from_str(l).with_context(|| format!("corrupt line in {}", p.display()))
        })
        .collect()
}

pub(crate) fn rounds_done(dir: &Path) -> u64 {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .map(|t| t.lines().count() as u64)
        .unwrap_or(0)
}
