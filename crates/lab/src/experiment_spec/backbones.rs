//! `report.backbones = true`: `backbones.csv` records the SHA-256 of the backbone (DPT tensors, configuration and
//! normaliser) each seed of a variant that reads a pretraining run was fine-tuned from, and a committed seed whose
//! pretraining run, made again here with the same configuration, gives another digest is not carried: the same
//! configuration made another backbone, so that seed's evaluations are not what this code gives.
use super::plan::PreRun;
use super::{ExperimentSpec, carried, plan};
use crate::experiment::{BACKBONES, ExperimentArgs, read_backbones, recorded_pretrain_is};
use anyhow::{Result, bail};
use std::collections::BTreeMap;
use std::path::Path;

/// (task, variant, seed) -> digest.
pub(super) type Rows = BTreeMap<(String, String, u64), String>;

/// The digest of a pretraining run finished in this sitting's run directories with its configuration, if any.
pub(super) fn finished_digest(pre: &PreRun) -> Result<Option<String>> {
    let done = pre.dir.join("buffer.json").exists()
        && pre.dir.join("dpt").join("model.json").exists()
        && recorded_pretrain_is(&pre.dir.join("config.toml"), &pre.want);
    Ok(if done {
        Some(bsp_pipeline::finetune::backbone_digest(&pre.dir)?)
    } else {
        None
    })
}

/// Refuses to carry a committed seed whose recorded backbone this sitting's pretraining run of the same seed and
/// configuration does not reproduce, naming the files to delete so that the next invocation runs it again.
pub(super) fn check(
    spec: &ExperimentSpec,
    args: &ExperimentArgs,
    runs: &Path,
    steps: usize,
) -> Result<()> {
    if !spec.report.backbones {
        return Ok(());
    }
    let old = args.results.join(&spec.name);
    let mut here: BTreeMap<std::path::PathBuf, Option<String>> = BTreeMap::new();
    let mut stale = Vec::new();
    for ((task, variant, seed), digest) in read_backbones(&old)? {
        if spec.variant(&variant).is_none() || !spec.tasks.contains(&task) {
            continue;
        }
        let p = plan(spec, args, runs, &task, &variant, seed, steps)?;
        let Some(pre) = &p.pre else { continue };
        if p.dir.join("final_eval.json").exists()
            || !carried(spec, args, &task, &variant, seed, steps, &p)
        {
            continue;
        }
        if !here.contains_key(&pre.dir) {
            here.insert(pre.dir.clone(), finished_digest(pre)?);
        }
        if here[&pre.dir].as_ref().is_some_and(|d| *d != digest) {
            stale.push(format!("{task}-{variant}-seed{seed}.csv"));
        }
    }
    if !stale.is_empty() {
        bail!(
            "the committed runs {} were fine-tuned from backbones that this sitting's pretraining runs of the same \
             seeds and configuration do not reproduce ({BACKBONES} in {}): delete those CSVs (and their rows of \
             {BACKBONES}) from {} to run them again with this code, or pass --force to run everything again",
            stale.join(", "),
            old.display(),
            old.display()
        );
    }
    Ok(())
}
