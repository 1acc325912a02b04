//! `bsp experiment NAME`: the committed experiments. Each seed is a `bsp train` run of its own (in
//! `runs/experiments/NAME/seedS`, at most `--jobs` at a time, one env thread each); finished seeds are kept and an
//! unfinished one continues from its checkpoint, so an interrupted experiment resumes where it stopped. Nothing
//! bsp did not create is deleted. The results land in `DIR/NAME/` (`--results`, default `runs/results`; the
//! committed ones: `--results results`) under the results contract, replacing that directory whole.
use crate::jobs::{Job, run_jobs};
use anyhow::{Context, Result};
use bsp_results::seeds::{Evals, committed_precision, csv_rows};
use clap::Args;
use std::path::{Path, PathBuf};

/// `bsp experiment NAME`'s names with their help lines: the committed spec files
/// ([`crate::experiment_spec::BUILTIN`], each file's `help`) and linear-probes, a Rust module.
fn names() -> clap::builder::PossibleValuesParser {
    let help = |text: &str| {
        let table: toml::Table = toml::from_str(text).unwrap_or_default();
        table
            .get("help")
            .and_then(|h| h.as_str())
            .unwrap_or_default()
            .to_string()
    };
    let specs = crate::experiment_spec::BUILTIN.map(|(name, text)| (name, help(text)));
    let modules = [(
        "linear-probes",
        "Issue 39: linear probes of the DPT's outputs (pretrained vs random-init, 3 backbone seeds) to the next \
         state, every walker task's reward and a trained SAC policy's return."
            .to_string(),
    )];
    clap::builder::PossibleValuesParser::new(
        specs
            .into_iter()
            .chain(modules)
            .map(|(name, help)| clap::builder::PossibleValue::new(name).help(help)),
    )
}

#[derive(Args, Default)]
pub struct ExperimentArgs {
    #[arg(value_parser = names(), required_unless_present = "spec")]
    pub name: Option<String>,
    /// Run the experiment a spec file describes (the format: `bsp_lab::experiment_spec`, the committed ones in
    /// configs/experiments/) instead of a named one.
    #[arg(long, value_name = "FILE", conflicts_with = "name")]
    pub spec: Option<PathBuf>,
    /// Seeds per cell (default: the experiment's).
    #[arg(long)]
    pub seeds: Option<u64>,
    /// Environment steps per seed (default: the experiment's budget).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Seeds trained at once (each on one env thread).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Where the seeds' run directories go.
    #[arg(long, default_value = "runs/experiments")]
    pub runs: PathBuf,
    /// Where the results go (DIR/NAME). The default keeps ad-hoc runs under runs/; regenerating the committed
    /// results is `--results results`.
    #[arg(long, default_value = "runs/results")]
    pub results: PathBuf,
    /// Replace a results directory that holds another configuration's (or anything else's) files, whole.
    #[arg(long)]
    pub force: bool,
    /// pretrain-explorers: only these cells (`<body>-<variant>`, e.g. walker-ppo,walker-random-gaussian; default
    /// all).
    #[arg(long, value_delimiter = ',')]
    pub cells: Vec<String>,
    /// Extra configuration overrides for every seed (key=value): the spec files (every run, after the variant's
    /// own) and pretrain-explorers (its pretraining runs).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Only these tasks this sitting (default: the experiment's; the others' finished results are kept): the spec
    /// files (every experiment but pretrain-explorers and linear-probes, and --spec).
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Environment steps of each pretraining run (default: the experiment's, 160000 for most): the experiments
    /// that pretrain.
    #[arg(long)]
    pub pretrain_steps: Option<usize>,
    /// Overrides for the pretraining runs (key=value, repeatable): the experiments that pretrain.
    #[arg(long = "pretrain-set", value_name = "KEY=VALUE")]
    pub pretrain_sets: Vec<String>,
    /// Only these variants this sitting (default all; the others' finished results are kept): the spec files.
    #[arg(long, value_delimiter = ',')]
    pub variants: Vec<String>,
    /// This sitting runs only seeds below N of each chosen cell (a sitting's choice, like --tasks and --variants:
    /// the experiment keeps its seed count, and the results list the rest as not run yet): the spec files.
    #[arg(long, value_name = "N")]
    pub sitting_seeds: Option<u64>,
    /// Overrides for the SAC and DDPG runs only (key=value, repeatable; a peer's evaluation schedule too): the spec
    /// files.
    #[arg(long = "sac-set", value_name = "KEY=VALUE")]
    pub sac_sets: Vec<String>,
    /// Overrides for the PPO runs only (key=value, repeatable): the spec files.
    #[arg(long = "ppo-set", value_name = "KEY=VALUE")]
    pub ppo_sets: Vec<String>,
    /// Start no run; write the results from the runs so far (marked partial where runs are missing): every
    /// experiment (a seed from its run directory or, where the committed results hold it with this
    /// configuration, from them).
    #[arg(long)]
    pub collect_only: bool,
}

/// A run's eval.csv (step, mean eval return, per-episode returns) at the per-seed CSVs' precision.
pub(crate) fn read_evals(path: &Path) -> Result<Evals> {
    csv_rows(path, |l| {
        let f: Vec<&str> = l.split(',').collect();
        let step = f[0].parse().context("eval.csv step")?;
        let mean = committed_precision(f[1].parse().context("eval.csv mean")?);
        let eps = f[2..]
            .iter()
            .map(|x| x.parse::<f64>().map(committed_precision))
            .collect::<Result<Vec<_>, _>>()?;
        Ok((step, mean, eps))
    })
}

/// The end of an experiment's recorded command: `--pretrain-steps`, each `--pretrain-set`, `--sac-set`,
/// `--ppo-set` and `--set`, and `--results`, in that order.
pub(crate) fn command_tail(args: &ExperimentArgs) -> String {
    let mut command = String::new();
    if let Some(p) = args.pretrain_steps {
        command.push_str(&format!(" --pretrain-steps {p}"));
    }
    for x in &args.pretrain_sets {
        command.push_str(&format!(" --pretrain-set {x}"));
    }
    for x in &args.sac_sets {
        command.push_str(&format!(" --sac-set {x}"));
    }
    for x in &args.ppo_sets {
        command.push_str(&format!(" --ppo-set {x}"));
    }
    for x in &args.sets {
        command.push_str(&format!(" --set {x}"));
    }
    command.push_str(&format!(" --results {}", args.results.display()));
    command
}

/// `[finetune]` without the paths of this machine's pretraining runs (`init` and `normalizer` name run
/// directories unless they are `random` / `fresh`).
pub(crate) fn portable_finetune(f: &mut bsp_agents::config::FinetuneConfig) {
    f.init = f.init.take().filter(|i| i == "random");
    f.normalizer = f.normalizer.take().filter(|n| n == "fresh");
    // A replay filled from a run directory is recorded as filled from "a pretraining run" (the variant says which).
    let portable = |r: String| {
        if r == "pretraining" {
            r
        } else {
            "<pretraining run>".to_string()
        }
    };
    f.replay_init = f.replay_init.take().map(portable);
    // The body model likewise (`finetune.model_init` says whether its weights are the run's).
    f.model = f.model.take().map(portable);
}

/// A pretraining run's configuration as a results directory records it (`config-pretrain*.toml`): seed 0.
pub(crate) fn portable_pretrain(
    c: &bsp_pipeline::pretrain::PretrainConfig,
) -> bsp_pipeline::pretrain::PretrainConfig {
    let mut c = c.clone();
    c.seed = 0;
    c
}

/// Whether the configuration a results directory recorded at `path` is `want` (both portable). A missing or
/// unreadable file, or one this version does not parse, is not: its cell's committed seeds are then run again
/// rather than mixed with runs of another configuration.
pub(crate) fn recorded_is<T: PartialEq>(
    path: &Path,
    want: &T,
    parse: impl Fn(&str) -> Option<T>,
) -> bool {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| parse(&t))
        .is_some_and(|got| got == *want)
}

/// Any run's configuration as a results directory records it (`config-<task>-<variant>.toml`): seed 0 and no
/// run-directory paths ([`portable_finetune`]), so that a later sitting on another machine can compare it.
pub(crate) fn portable_any(c: &bsp_agents::AnyConfig) -> bsp_agents::AnyConfig {
    use bsp_agents::AnyConfig as A;
    match c {
        A::Sac(c) => {
            let mut c = c.clone();
            c.seed = 0;
            portable_finetune(&mut c.finetune);
            A::Sac(c)
        }
        A::Ppo(c) => {
            let mut c = c.clone();
            c.seed = 0;
            portable_finetune(&mut c.finetune);
            A::Ppo(c)
        }
        A::Tdmpc2(c) => {
            let mut c = c.clone();
            c.seed = 0;
            A::Tdmpc2(c)
        }
    }
}

/// [`recorded_is`] for any run's recorded configuration (its `algo` key says which; PPO's files have none).
pub(crate) fn recorded_any_is(path: &Path, want: &bsp_agents::AnyConfig) -> bool {
    recorded_is(path, &portable_any(want), |t| {
        bsp_agents::AnyConfig::parse_recorded(t)
            .ok()
            .map(|c| portable_any(&c))
    })
}

/// [`recorded_is`] for a pretraining run's recorded configuration.
pub(crate) fn recorded_pretrain_is(
    path: &Path,
    want: &bsp_pipeline::pretrain::PretrainConfig,
) -> bool {
    recorded_is(path, &portable_pretrain(want), |t| {
        bsp_pipeline::pretrain::PretrainConfig::parse(t, &[])
            .ok()
            .map(|c| portable_pretrain(&c))
    })
}

/// The backbones the committed pretrained cells were fine-tuned from: `backbones.csv` of a results directory,
/// `task,variant,seed,digest` rows ([`backbone_digest`] of the pretraining run seed `seed` loaded). Empty when the
/// file is not there (results from before it was written).
pub(crate) fn read_backbones(
    dir: &Path,
) -> Result<std::collections::BTreeMap<(String, String, u64), String>> {
    let path = dir.join(BACKBONES);
    if !path.exists() {
        return Ok(Default::default());
    }
    Ok(csv_rows(&path, |l| {
        let f: Vec<&str> = l.split(',').collect();
        anyhow::ensure!(f.len() == 4, "{}: malformed line {l:?}", path.display());
        Ok((
            (f[0].to_string(), f[1].to_string(), f[2].parse()?),
            f[3].to_string(),
        ))
    })?
    .into_iter()
    .collect())
}

/// Writes [`read_backbones`]' file.
pub(crate) fn write_backbones(
    dir: &Path,
    rows: &std::collections::BTreeMap<(String, String, u64), String>,
) -> Result<()> {
    let mut csv = String::from("task,variant,seed,digest\n");
    for ((t, v, s), d) in rows {
        csv.push_str(&format!("{t},{v},{s},{d}\n"));
    }
    let path = dir.join(BACKBONES);
    std::fs::write(&path, csv).with_context(|| format!("cannot write {}", path.display()))
}

/// The file name of [`read_backbones`].
pub(crate) const BACKBONES: &str = "backbones.csv";

/// The README's `## Reading` placeholder for results no one has read yet; empty when `staged` carries the section
/// written into the old README ([`bsp_results::Staged::commit`] appends it after the text).
pub(crate) fn reading_placeholder(staged: &bsp_results::Staged) -> &'static str {
    if staged.has_reading() {
        ""
    } else {
        "\n## Reading\n\n(Not written yet: the runs are not finished.)\n"
    }
}

/// `DIR.log` beside a run directory (not `Path::with_extension`: a name such as `ddpg-noise-0.3-seed0` has a dot).
pub(crate) fn log_beside(dir: &Path) -> PathBuf {
    let mut name = dir.file_name().unwrap_or_default().to_os_string();
    name.push(".log");
    dir.with_file_name(name)
}

/// The job of a training run (any algorithm) in `dir` with configuration `want`: None when a finished run of
/// that configuration is there, a resume when an unfinished one has a checkpoint, else `fresh`
/// ([`crate::jobs::run_args_of`]).
pub(crate) fn any_job(
    dir: &Path,
    want: &bsp_agents::AnyConfig,
    label: String,
    fresh: Vec<String>,
    steps: usize,
) -> Result<Option<Job>> {
    Ok(crate::jobs::run_args_of(
        dir,
        want,
        bsp_agents::AnyConfig::parse_recorded,
        &label,
        fresh,
    )?
    .map(|args| Job {
        program: None,
        label,
        log: log_beside(dir),
        dir: dir.to_path_buf(),
        args,
        total: steps as u64,
    }))
}

/// The arguments of a `bsp` run writing `dir`: `head` (the command and its options), `--log --out DIR`, then each
/// of `sets` as a `--set`.
pub(crate) fn bsp_args(head: &[&str], dir: &Path, sets: Vec<String>) -> Vec<String> {
    let mut a: Vec<String> = head.iter().map(|s| s.to_string()).collect();
    a.extend(["--log".into(), "--out".into(), dir.display().to_string()]);
    for s in sets {
        a.extend(["--set".into(), s]);
    }
    a
}

/// Runs an experiment's pretraining jobs, then its fine-tuning jobs, `parallel` at a time.
pub(crate) fn run_phases(
    name: &str,
    pretraining: Vec<Job>,
    finetuning: Vec<Job>,
    parallel: usize,
) -> Result<()> {
    run_jobs(
        &format!("{name} pretraining"),
        "rounds",
        pretraining,
        parallel,
        crate::experiment_pretrain::rounds_done,
    )?;
    run_jobs(
        &format!("{name} fine-tuning"),
        "steps",
        finetuning,
        parallel,
        |d| last_step(d) as u64,
    )
}

/// Puts staged results in place with their README and says where they are.
pub(crate) fn commit_results(
    staged: bsp_results::Staged,
    readme: String,
    name: &str,
    complete: bool,
) -> Result<()> {
    let out = staged.commit(readme)?;
    println!(
        "{name}: results in {} ({})",
        out.display(),
        if complete { "complete" } else { "partial" }
    );
    Ok(())
}

pub(crate) fn last_step(run: &Path) -> usize {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .ok()
        .and_then(|t| t.lines().last().map(String::from))
        .and_then(|l| serde_json::from_str::<serde_json::Value>(&l).ok())
        .and_then(|v| v["step"].as_u64())
        .unwrap_or(0) as usize
}

pub fn run(args: ExperimentArgs) -> Result<()> {
    use crate::experiment_spec::{ExperimentSpec, run};
    match (&args.spec, args.name.as_deref()) {
        (Some(path), _) => run(&args, &ExperimentSpec::read(path)?),
        (None, Some("linear-probes")) => crate::experiment_linear_probes::run(&args),
        (None, Some(name)) => run(&args, &ExperimentSpec::builtin(name)?),
        (None, None) => unreachable!("clap requires a name or --spec"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_runs_log_sits_beside_it_whatever_dots_its_name_has() {
        let log = log_beside(Path::new("/r/walker-stand-ddpg-noise-0.3-seed1"));
        assert_eq!(log, Path::new("/r/walker-stand-ddpg-noise-0.3-seed1.log"));
    }
}
