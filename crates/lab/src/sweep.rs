//! `bsp sweep SPEC.toml` (issues 20, 41): an experiment spec (the format of `configs/experiments/`,
//! [`crate::experiment_spec`]) run here (the default: what `bsp experiment --spec SPEC` does) or as Slurm job
//! arrays (`--slurm`; `--dry-run` prints the scripts): one array of the pretraining runs, each task
//! `bsp sweep SPEC --pretrain-index J`, and, after it has succeeded, one of the runs, each `bsp sweep SPEC --index I`,
//! both writing under `--runs` (shared storage on a cluster). Runs are resumable: a finished run is kept, an
//! unfinished one continues from its checkpoint, so a preempted or failed array task is safe to resubmit.
//! `--collect` writes the results of whatever has finished into `RESULTS/NAME/` (marked partial if a run is not).
//!
//! The spec's optional `[slurm]` table sets the arrays' resources:
//!
//! ```toml
//! [slurm]
//! time = "04:00:00"
//! cpus_per_task = 1
//! mem = "4G"                 # optional
//! partition = "cpu"          # optional
//! max_parallel = 16          # optional: --array=0-N%16
//! extra = ["--account=rl"]   # optional: more #SBATCH lines
//! ```
use crate::experiment::{ExperimentArgs, last_step};
use crate::experiment_pretrain::rounds_done;
use crate::experiment_spec::{ExperimentSpec, Scheduled, prepare, schedule};
use crate::jobs::run_jobs;
use anyhow::{Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct SweepArgs {
    /// The experiment spec (TOML; the format: `bsp_lab::experiment_spec`, examples in configs/experiments/).
    pub spec: PathBuf,
    /// Runs at once when local.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Where the run directories go (RUNS/NAME/<task>-<variant>-seedS, RUNS/pretrain-explorers/...): storage every
    /// node mounts on a cluster.
    #[arg(long, default_value = "runs/experiments")]
    pub runs: PathBuf,
    /// Write the Slurm job-array scripts beside the runs and submit them with `sbatch`.
    #[arg(long)]
    pub slurm: bool,
    /// With --slurm: print the scripts, submit nothing.
    #[arg(long, requires = "slurm")]
    pub dry_run: bool,
    /// Make the run of this index only (what each task of the runs' array does); the indices are `--list`'s.
    #[arg(long, conflicts_with_all = ["slurm", "collect", "pretrain_index"])]
    pub index: Option<usize>,
    /// Make the pretraining run of this index only (what each task of the pretraining array does).
    #[arg(long, conflicts_with_all = ["slurm", "collect"])]
    pub pretrain_index: Option<usize>,
    /// Print the pretraining runs and the runs with their indices.
    #[arg(long, conflicts_with_all = ["slurm", "collect", "index", "pretrain_index"])]
    pub list: bool,
    /// Start no run: write the results of the runs finished so far into RESULTS/NAME/, marked partial if any is not.
    #[arg(long)]
    pub collect: bool,
    /// Where the results go (RESULTS/NAME).
    #[arg(long, default_value = "runs/results")]
    pub results: PathBuf,
}

/// The `[slurm]` table of a spec.
#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Slurm {
    pub time: String,
    #[serde(default = "one")]
    pub cpus_per_task: usize,
    #[serde(default)]
    pub mem: Option<String>,
    #[serde(default)]
    pub partition: Option<String>,
    #[serde(default)]
    pub max_parallel: Option<usize>,
    #[serde(default)]
    pub extra: Vec<String>,
}

fn one() -> usize {
    1
}

impl Default for Slurm {
    fn default() -> Self {
        Slurm {
            time: "04:00:00".into(),
            cpus_per_task: 1,
            mem: None,
            partition: None,
            max_parallel: None,
            extra: Vec::new(),
        }
    }
}

/// The spec's runs (every one, finished or not, so that an index means the same run to every array task) and its
/// distinct pretraining runs, each the first run that reads it.
fn indexed<'a>(
    spec: &'a ExperimentSpec,
    args: &'a ExperimentArgs,
    runs: &Path,
    steps: usize,
) -> Result<(Vec<Scheduled<'a>>, Vec<usize>)> {
    let all = schedule(spec, args, runs, steps)?;
    let mut seen = std::collections::BTreeSet::new();
    let pre = (0..all.len())
        .filter(|&i| {
            all[i]
                .pretraining()
                .is_some_and(|(_, d)| seen.insert(d.to_path_buf()))
        })
        .collect();
    Ok((all, pre))
}

pub fn run(args: SweepArgs) -> Result<()> {
    let spec = ExperimentSpec::read(&args.spec)?;
    let ea = ExperimentArgs {
        spec: Some(args.spec.clone()),
        jobs: args.jobs,
        runs: args.runs.clone(),
        results: args.results.clone(),
        collect_only: args.collect,
        ..Default::default()
    };
    if !(args.list || args.slurm || args.index.is_some() || args.pretrain_index.is_some()) {
        return crate::experiment_spec::run(&ea, &spec);
    }
    anyhow::ensure!(
        !spec.is_pretraining(),
        "{}: a spec whose variants only pretrain has no job arrays here; `bsp sweep {}` (or `bsp experiment --spec`) \
         runs it",
        spec.name,
        args.spec.display()
    );
    let (runs, steps) = prepare(&ea, &spec)?;
    let (all, pre) = indexed(&spec, &ea, &runs, steps)?;
    if args.list {
        for (j, &i) in pre.iter().enumerate() {
            let (label, dir) = all[i].pretraining().expect("a pretraining");
            println!("pretrain {j}\t{label}\t{}", dir.display());
        }
        for (i, s) in all.iter().enumerate() {
            println!("{i}\t{}\t{}", s.label, s.plan.dir.display());
        }
        return Ok(());
    }
    if let Some(j) = args.pretrain_index {
        let s = pre.get(j).map(|&i| &all[i]).with_context(|| {
            format!(
                "--pretrain-index {j}: the sweep has {} pretraining runs",
                pre.len()
            )
        })?;
        let jobs: Vec<_> = s.pretraining_job()?.into_iter().collect();
        return run_jobs(&spec.name, "rounds", jobs, 1, rounds_done);
    }
    if let Some(i) = args.index {
        let s = all.get(i).with_context(|| {
            format!(
                "--index {i}: the sweep has {} runs (0..{})",
                all.len(),
                all.len()
            )
        })?;
        if s.settled(&spec, &ea, steps) {
            return Ok(());
        }
        if let Some((_, d)) = s.pretraining() {
            anyhow::ensure!(
                d.join("buffer.json").exists(),
                "{}: its pretraining {} is not finished; run `bsp sweep {} --pretrain-index N` for it first \
                 (`--list` gives N; under --slurm the runs' array waits for the pretraining array)",
                s.label,
                d.display(),
                args.spec.display()
            );
        }
        let jobs: Vec<_> = s.job(steps)?.into_iter().collect();
        return run_jobs(&spec.name, "steps", jobs, 1, |d| last_step(d) as u64);
    }
    slurm(&spec, &args, &runs, pre.len(), all.len())
}

/// A job-array script of `n` tasks, each `bsp sweep SPEC --runs RUNS FLAG $SLURM_ARRAY_TASK_ID`.
pub fn slurm_script(spec: &ExperimentSpec, flag: &str, n: usize, paths: [&Path; 4]) -> String {
    let [spec_path, bsp, workdir, runs] = paths;
    let s = spec.slurm.clone().unwrap_or_default();
    let root = runs.join(&spec.name);
    let what = if flag == "--index" {
        "runs"
    } else {
        "pretraining runs"
    };
    let mut out = format!(
        "#!/bin/bash\n# bsp sweep {spec}: {n} {what}, one per array task (bsp sweep {spec} --list shows them).\n\
         # Resubmitting is safe: a finished run is kept, an unfinished one resumes from its checkpoint.\n\
         #SBATCH --job-name=bsp-{name}\n#SBATCH --array=0-{last}{par}\n#SBATCH --cpus-per-task={cpus}\n\
         #SBATCH --time={time}\n#SBATCH --output={root}/slurm-%A_%a.log\n",
        spec = spec_path.display(),
        name = spec.name,
        last = n.saturating_sub(1),
        par = s.max_parallel.map_or(String::new(), |m| format!("%{m}")),
        cpus = s.cpus_per_task,
        time = s.time,
        root = root.display(),
    );
    for (key, v) in [("mem", &s.mem), ("partition", &s.partition)] {
        if let Some(v) = v {
            out.push_str(&format!("#SBATCH --{key}={v}\n"));
        }
    }
    for e in &s.extra {
        out.push_str(&format!("#SBATCH {e}\n"));
    }
    let q = |p: &Path| shell_quote(&p.display().to_string());
    out.push_str(&format!(
        "set -euo pipefail\ncd {}\nexec {} sweep {} --runs {} {flag} \"$SLURM_ARRAY_TASK_ID\"\n",
        q(workdir),
        q(bsp),
        q(spec_path),
        q(runs),
    ));
    out
}

fn shell_quote(s: &str) -> String {
    if s.chars()
        .all(|c| c.is_ascii_alphanumeric() || "/._-+=:,".contains(c))
    {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

/// Writes the arrays' scripts (`RUNS/NAME/sweep-pretrain.sbatch` when the spec pretrains, `sweep.sbatch`) and
/// submits them, the runs' array held until the pretraining array has succeeded.
fn slurm(spec: &ExperimentSpec, args: &SweepArgs, runs: &Path, pre: usize, n: usize) -> Result<()> {
    let spec_path = std::path::absolute(&args.spec)?;
    let (bsp, cwd) = (std::env::current_exe()?, std::env::current_dir()?);
    let paths = [spec_path.as_path(), &bsp, &cwd, runs];
    let arrays = [
        ("sweep-pretrain", "--pretrain-index", pre),
        ("sweep", "--index", n),
    ];
    let mut held: Option<String> = None;
    for (file, flag, count) in arrays.into_iter().filter(|a| a.2 > 0) {
        let script = slurm_script(spec, flag, count, paths);
        if args.dry_run {
            print!("{script}");
            continue;
        }
        let path = runs.join(&spec.name).join(format!("{file}.sbatch"));
        bsp_core::write_atomic(&path, script.as_bytes())?;
        let mut cmd = std::process::Command::new("sbatch");
        cmd.arg("--parsable");
        if let Some(id) = &held {
            cmd.arg(format!("--dependency=afterok:{id}"));
        }
        let out = cmd
            .arg(&path)
            .output()
            .context("cannot run sbatch: is Slurm installed here (its client commands on PATH)?")?;
        anyhow::ensure!(
            out.status.success(),
            "sbatch {} failed: {}",
            path.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        let id = String::from_utf8_lossy(&out.stdout);
        let id = id.trim().split(';').next().unwrap_or_default().to_string();
        println!(
            "{}: job array {id}, {count} tasks ({})",
            spec.name,
            path.display()
        );
        held = Some(id);
    }
    if !args.dry_run {
        println!(
            "{}: `bsp sweep {} --runs {} --collect` writes the results of what has finished",
            spec.name,
            args.spec.display(),
            args.runs.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_job_array_script_runs_each_index_with_the_specs_resources() {
        let mut spec = ExperimentSpec::builtin("body-reuse").unwrap();
        spec.slurm = Some(Slurm {
            time: "01:00:00".into(),
            max_parallel: Some(3),
            extra: vec!["--account=rl".into()],
            mem: Some("4G".into()),
            ..Default::default()
        });
        let paths = [
            Path::new("/w/s.toml"),
            Path::new("/opt/bsp"),
            Path::new("/w"),
            Path::new("/r"),
        ];
        let s = slurm_script(&spec, "--pretrain-index", 8, paths);
        for line in [
            "#SBATCH --array=0-7%3",
            "#SBATCH --time=01:00:00",
            "#SBATCH --mem=4G",
            "#SBATCH --account=rl",
            "#SBATCH --output=/r/body-reuse/slurm-%A_%a.log",
            "exec /opt/bsp sweep /w/s.toml --runs /r --pretrain-index \"$SLURM_ARRAY_TASK_ID\"",
        ] {
            assert!(s.lines().any(|l| l == line), "{line} missing from\n{s}");
        }
        assert_eq!(shell_quote("/a b/it's"), "'/a b/it'\\''s'");
    }
}
