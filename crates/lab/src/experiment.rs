//! `bsp experiment NAME`: the committed experiments. Each seed is a `bsp train` run of its own (in
//! `runs/experiments/NAME/seedS`, at most `--jobs` at a time, one env thread each); finished seeds are kept and an
//! unfinished one continues from its checkpoint, so an interrupted experiment resumes where it stopped. Nothing
//! bsp did not create is deleted. The results land in `DIR/NAME/` (`--results`, default `runs/results`; the
//! committed ones: `--results results`) under the results contract, replacing that directory whole.
use crate::jobs::{Job, run_jobs};
use anyhow::{Context, Result};
use bsp_results::Entry;
use clap::Args;
use std::path::{Path, PathBuf};

/// `bsp experiment NAME`'s names with their help lines: the committed spec files
/// ([`crate::experiment_spec::BUILTIN`]) and linear-probes, a Rust module.
fn names() -> clap::builder::PossibleValuesParser {
    let modules = [(
        "linear-probes",
        "Issue 39: linear probes of the DPT's outputs (pretrained vs random-init, 3 backbone seeds) to the next \
             state, every walker task's reward and a trained SAC policy's return.",
    )];
    let specs = crate::experiment_spec::BUILTIN.map(|(name, help, _)| (name, help));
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

/// The rows of a CSV file with a header line (blank lines skipped), each parsed by `row`.
pub(crate) fn csv_rows<T>(path: &Path, row: impl Fn(&str) -> Result<T>) -> Result<Vec<T>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(row)
        .collect()
}

/// (step, mean eval return, per-episode returns) rows of a run's eval.csv.
pub(crate) fn read_evals(path: &Path) -> Result<Vec<(usize, f64, Vec<f64>)>> {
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

/// `x` as a committed per-seed CSV holds it ([`write_result_csv`]'s 3 decimals, read back): a seed read from its
/// run directory and the same seed carried from its committed CSV then give the same numbers, so that two arms
/// with equal runs compare as ties (a probability of improvement of exactly 0.5) however each was read.
pub(crate) fn committed_precision(x: f64) -> f64 {
    at_precision(x, 3)
}

/// `x` as a CSV written with `decimals` decimals holds it, read back (the committed files' precisions).
pub(crate) fn at_precision(x: f64, decimals: usize) -> f64 {
    format!("{x:.decimals$}")
        .parse()
        .expect("a formatted float parses")
}

/// The configuration recorded in `dir/config.toml`, read by `parse`. An unreadable or unparsable file is an error
/// that says so, not a configuration that differs.
pub(crate) fn recorded_config<T, E: std::fmt::Display>(
    dir: &Path,
    parse: impl Fn(&str) -> Result<T, E>,
) -> Result<T> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "cannot read {}; repair it or move the run directory away",
            path.display()
        )
    })?;
    parse(&text).map_err(|e| {
        anyhow::anyhow!(
            "{} is not a configuration this version reads ({e}); move the run directory away",
            path.display()
        )
    })
}

/// One seed's evaluations: (step, mean return, the episodes' returns).
pub(crate) type Evals = Vec<(usize, f64, Vec<f64>)>;

/// A per-seed results CSV, as the experiments write them: `step,eval_return,episode_returns` (returns
/// space-separated).
pub(crate) fn read_result_csv(path: &Path) -> Result<Evals> {
    csv_rows(path, |l| {
        let f: Vec<&str> = l.split(',').collect();
        anyhow::ensure!(f.len() == 3, "{}: malformed line {l:?}", path.display());
        let eps = f[2]
            .split_whitespace()
            .map(|x| x.parse::<f64>())
            .collect::<Result<Vec<_>, _>>()?;
        Ok((f[0].parse()?, f[1].parse()?, eps))
    })
}

/// Writes one seed's evaluations as a per-seed results CSV ([`read_result_csv`] reads it back).
pub(crate) fn write_result_csv(path: &Path, evals: &Evals) -> Result<()> {
    let mut csv = String::from("step,eval_return,episode_returns\n");
    for (s, m, eps) in evals {
        let e: Vec<String> = eps.iter().map(|x| format!("{x:.3}")).collect();
        csv.push_str(&format!("{s},{m:.3},{}\n", e.join(" ")));
    }
    std::fs::write(path, csv).with_context(|| format!("cannot write {}", path.display()))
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

/// `100k` for 100000 steps; the number itself when it is not a whole thousand.
pub(crate) fn steps_label(steps: usize) -> String {
    if steps % 1000 == 0 {
        format!("{}k", steps / 1000)
    } else {
        steps.to_string()
    }
}

/// Whether a committed per-seed CSV holds a whole run (an evaluation at or after `steps`).
pub(crate) fn complete(path: &Path, steps: usize) -> bool {
    read_result_csv(path).is_ok_and(|r| r.iter().any(|x| x.0 >= steps))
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

/// An off-policy run's configuration as a results directory records it (`config-<task>-<variant>.toml`): seed 0
/// and no run-directory paths ([`portable_finetune`]), so that a later sitting on another machine can compare it.
pub(crate) fn portable_sac(c: &bsp_agents::sac::SacRunConfig) -> bsp_agents::sac::SacRunConfig {
    let mut c = c.clone();
    c.seed = 0;
    portable_finetune(&mut c.finetune);
    c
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

/// Any run's configuration as a results directory records it: seed 0 and no run-directory paths.
pub(crate) fn portable_any(c: &bsp_agents::AnyConfig) -> bsp_agents::AnyConfig {
    use bsp_agents::AnyConfig as A;
    match c {
        A::Sac(c) => A::Sac(portable_sac(c)),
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

/// A digest (SHA-256, hex) of what a fine-tuning run loads from the pretraining run `run`: its DPT's configuration
/// (`dpt/model.json`), every tensor of `dpt/model.safetensors` (name, dtype, shape and bytes, in name order) and
/// the normaliser (`dpt/normalizer.json`). The safetensors header itself is not hashed: burn writes its
/// `__metadata__` entries in hash-map order, so two identical backbones can differ in those bytes.
pub(crate) fn backbone_digest(run: &Path) -> Result<String> {
    use sha2::{Digest, Sha256};
    let dir = run.join("dpt");
    let read = |name: &str| {
        std::fs::read(dir.join(name))
            .with_context(|| format!("cannot read {}", dir.join(name).display()))
    };
    let mut h = Sha256::new();
    let part = |h: &mut Sha256, bytes: &[u8]| {
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    };
    part(&mut h, &read("model.json")?);
    let st = read("model.safetensors")?;
    let file = dir.join("model.safetensors");
    let tensors = safetensors::SafeTensors::deserialize(&st).map_err(|e| {
        anyhow::anyhow!("{}: not a complete safetensors file ({e})", file.display())
    })?;
    let mut named = tensors.tensors();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, t) in named {
        part(&mut h, name.as_bytes());
        part(&mut h, format!("{:?}", t.dtype()).as_bytes());
        part(&mut h, format!("{:?}", t.shape()).as_bytes());
        part(&mut h, t.data());
    }
    part(&mut h, &read("normalizer.json")?);
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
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

/// The IQM entries of one task and variant from its seeds' evaluations, at the first seed's steps that every seed
/// has.
pub(crate) fn seed_entries(task: &str, variant: &str, seeds: &[Evals]) -> Vec<Entry> {
    let Some(first) = seeds.first() else {
        return Vec::new();
    };
    first
        .iter()
        .filter_map(|(s, _, _)| {
            let per: Option<Vec<f64>> = seeds
                .iter()
                .map(|e| e.iter().find(|x| x.0 == *s).map(|x| x.1))
                .collect();
            per.map(|p| Entry::new(task, variant, *s, p))
        })
        .collect()
}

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

/// The `bsp finetune` arguments of an off-policy (`algo` = sac or ddpg) run of `task` in `dir` on the backbone
/// `init`, with `sets` as `--set`s.
pub(crate) fn finetune_args(
    algo: &str,
    task: &str,
    init: &str,
    dir: &Path,
    sets: Vec<String>,
) -> Vec<String> {
    bsp_args(
        &["finetune", "--algo", algo, "--task", task, "--init", init],
        dir,
        sets,
    )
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

    /// Issue 41 item 6: a seed read from its run's eval.csv equals the same seed carried from its committed CSV, so
    /// two equal arms, one fresh and one carried, compare as ties (0.48 before: 855.409561 against 855.41).
    #[test]
    fn a_fresh_seed_reads_as_its_committed_csv_and_equal_arms_tie() {
        let tmp = std::env::temp_dir().join(format!("bsp-precision-{}", std::process::id()));
        std::fs::create_dir_all(&tmp).unwrap();
        let eval = tmp.join("eval.csv");
        std::fs::write(
            &eval,
            "step,mean,ep0,ep1\n0,855.409561,855.000001,855.819121\n10000,292.4805,292.4805,292.4805\n",
        )
        .unwrap();
        let fresh = read_evals(&eval).unwrap();
        let csv = tmp.join("seed.csv");
        write_result_csv(&csv, &fresh).unwrap();
        assert_eq!(read_result_csv(&csv).unwrap(), fresh);
        assert_eq!(fresh[0].1, 855.41);
        let x: Vec<f64> = [851.249, 915.635, 292.481, 689.176, fresh[0].1].to_vec();
        let carried: Vec<f64> = [851.249, 915.635, 292.481, 689.176, 855.41].to_vec();
        let (p, ci) = bsp_results::aggregate::probability_of_improvement(&x, &carried, 7);
        assert_eq!(p, 0.5);
        assert!(ci[0] <= 0.5 && ci[1] >= 0.5);
        std::fs::remove_dir_all(&tmp).unwrap();
    }

    /// A pretraining run's `dpt/` with two tensors written in the header order `order` and metadata `meta`.
    fn fake_run(root: &Path, order: [&str; 2], meta: &str, data: [u8; 8], norm: &str) -> PathBuf {
        let dpt = root.join("dpt");
        std::fs::create_dir_all(&dpt).unwrap();
        std::fs::write(dpt.join("model.json"), "{\"d_model\":2}").unwrap();
        std::fs::write(dpt.join("normalizer.json"), norm).unwrap();
        let entry = |name: &str| {
            let off = if name == "a" { "[0,4]" } else { "[4,8]" };
            format!("\"{name}\":{{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":{off}}}")
        };
        let header = format!(
            "{{\"__metadata__\":{meta},{},{}}}",
            entry(order[0]),
            entry(order[1])
        );
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend(header.as_bytes());
        bytes.extend(data);
        std::fs::write(dpt.join("model.safetensors"), bytes).unwrap();
        root.to_path_buf()
    }

    #[test]
    fn a_backbone_digest_ignores_the_header_order_and_sees_every_tensor_byte_and_the_normaliser() {
        let tmp = std::env::temp_dir().join(format!("bsp-digest-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        let data = [1, 2, 3, 4, 5, 6, 7, 8];
        let (m1, m2) = (
            "{\"format\":\"safetensors\",\"producer\":\"burn\"}",
            "{\"producer\":\"burn\",\"format\":\"safetensors\"}",
        );
        let d = |name: &str, order, meta, data, norm| {
            backbone_digest(&fake_run(&tmp.join(name), order, meta, data, norm)).unwrap()
        };
        let base = d("base", ["a", "b"], m1, data, "{\"count\":3}");
        assert_eq!(base.len(), 64);
        // burn's metadata in another order, tensors listed in another order: the same backbone.
        assert_eq!(d("reordered", ["b", "a"], m2, data, "{\"count\":3}"), base);
        // One byte of the second tensor, or the normaliser: another backbone.
        let mut other = data;
        other[7] ^= 1;
        assert_ne!(d("byte", ["a", "b"], m1, other, "{\"count\":3}"), base);
        assert_ne!(d("norm", ["a", "b"], m1, data, "{\"count\":4}"), base);
        // A truncated file is an error that names it, not a digest.
        let bad = fake_run(&tmp.join("bad"), ["a", "b"], m1, data, "{}");
        let f = bad.join("dpt/model.safetensors");
        let bytes = std::fs::read(&f).unwrap();
        std::fs::write(&f, &bytes[..bytes.len() - 3]).unwrap();
        let err = backbone_digest(&bad).unwrap_err().to_string();
        assert!(err.contains("model.safetensors"), "{err}");
        std::fs::remove_dir_all(&tmp).unwrap();
    }
}
