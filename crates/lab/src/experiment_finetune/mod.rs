//! `bsp experiment finetune-walker` (spec 5.4, Figure 6; issue 17): for each walker task, the DPT actor from a
//! pretrained backbone and from a random one, and a from-scratch baseline, with two algorithms:
//!
//! - `ppo-pretrained`, `ppo-random`, `ppo-mlp`: PPO, one configuration for all three (`configs/finetune/<task>.toml`;
//!   the MLP arm is that file with `actor.kind = "mlp"`);
//! - `sac-pretrained`, `sac-random`: SAC with the frozen DPT actor (`configs/finetune/sac/<task>.toml`), and
//!   `sac-mlp`: SAC from scratch at Stable-Baselines3's defaults (`configs/sac/<task>.toml`);
//! - `sb3-sac` (walker-stand): Stable-Baselines3's SAC itself, through `scripts/sb3/sac.py` in the SB3 venv;
//! - `ppo-pretrained-fresh-norm`, `ppo-random-pretrained-norm` (walker-stand): the other two cells of the 2x2
//!   {pretrained, random} backbone x {pretraining's, fresh} normaliser;
//! - `sac-mlp-norm` (walker-stand): `sac-mlp` with the DPT arms' observation normalisation, which separates what
//!   the frozen-DPT SAC arms gain from their normaliser from what they gain from the DPT's features, and
//!   `sac-pretrained-fresh-norm`: the pretrained backbone with a fresh normaliser (not the pretraining run's).
//!
//! Seed S of a pretrained arm loads the pretraining run of seed S, pretrain-explorers' `walker-ppo-seedS`. Seeds:
//! 5 per variant on walker-stand and 3 on walker-walk and walker-run (sb3-sac: 3), or `--seeds N` for all. Runs go
//! to `runs/experiments/finetune-walker/`; finished ones are kept (if their configuration is this invocation's),
//! unfinished ones resume from their checkpoint (the SB3 peer restarts). `--variants`, `--tasks` and
//! `--sitting-seeds N` (seeds below N) choose what this sitting runs; every other cell whose runs finished earlier
//! (or whose results an earlier sitting left) is carried into the results, and the cells still missing are listed
//! in the README as not run yet.
use crate::experiment::{ExperimentArgs, last_step, read_evals, read_result_csv};
use crate::experiment_pretrain::{WALKER_PPO, cell_run, pretrain_job, rounds_done};
use crate::jobs::{Job, run_args_of, run_jobs};
use anyhow::{Context, Result, bail};
use bsp_agents::RunConfig;
use bsp_agents::sac::SacRunConfig;
use bsp_core::RandomState;
use bsp_results::{Curve, Entry, plot, stage, write_summary};
use std::path::{Path, PathBuf};

mod collect;
use collect::aggregate;

pub const NAME: &str = "finetune-walker";
const STEPS: usize = 100_000;
/// pretrain-explorers' budget, so its walker-ppo runs are these backbones.
const PRETRAIN_STEPS: usize = 160_000;
const TASKS: [&str; 3] = ["walker-stand", "walker-walk", "walker-run"];
/// Variants in plotting order.
pub const VARIANTS: [&str; 11] = [
    "ppo-random",
    "ppo-pretrained",
    "ppo-mlp",
    "sac-random",
    "sac-pretrained",
    "sac-mlp",
    "sb3-sac",
    "ppo-pretrained-fresh-norm",
    "ppo-random-pretrained-norm",
    "sac-mlp-norm",
    "sac-pretrained-fresh-norm",
];
/// The comparisons of the probability-of-improvement table: (X, Y) reads P(X > Y).
const COMPARE: [(&str, &str); 10] = [
    ("ppo-pretrained", "ppo-random"),
    ("sac-pretrained", "sac-random"),
    ("sac-pretrained", "sac-mlp"),
    ("ppo-pretrained", "ppo-mlp"),
    ("sac-mlp", "sb3-sac"),
    ("ppo-pretrained", "ppo-pretrained-fresh-norm"),
    ("sac-random", "sac-mlp-norm"),
    ("sac-mlp-norm", "sac-mlp"),
    ("sac-pretrained-fresh-norm", "sac-random"),
    ("sac-pretrained", "sac-pretrained-fresh-norm"),
];

/// Return thresholds per task for the steps-to-threshold table (fixed in issue 6, before any of these runs).
fn thresholds(task: &str) -> [f64; 3] {
    match task {
        "walker-stand" => [500.0, 700.0, 900.0],
        "walker-walk" => [300.0, 500.0, 700.0],
        _ => [150.0, 250.0, 350.0],
    }
}

/// Variants run on walker-stand only.
fn stand_only(variant: &str) -> bool {
    variant == "sb3-sac" || variant.ends_with("-norm")
}

/// The from-scratch baselines `--no-baseline` leaves out.
fn baseline(variant: &str) -> bool {
    matches!(variant, "ppo-mlp" | "sac-mlp" | "sb3-sac" | "sac-mlp-norm")
}

fn applies(task: &str, variant: &str) -> bool {
    task == "walker-stand" || !stand_only(variant)
}

/// Seeds of a cell.
fn seeds_of(args: &ExperimentArgs, task: &str, variant: &str) -> u64 {
    args.seeds
        .unwrap_or(if variant == "sb3-sac" || task != "walker-stand" {
            3
        } else {
            5
        })
}

/// Whether a variant's seeds load the pretraining run of their seed (for the backbone or the normaliser).
fn uses_pretraining(variant: &str) -> bool {
    variant.contains("pretrained")
}

/// The pretraining run seed `seed` of a pretrained arm loads: its directory and configuration.
fn pretrain_run(
    args: &ExperimentArgs,
    seed: u64,
) -> Result<(PathBuf, bsp_pipeline::pretrain::PretrainConfig)> {
    let steps = args.pretrain_steps.unwrap_or(PRETRAIN_STEPS);
    let (dir, want, _, _) = cell_run(&args.runs, WALKER_PPO, seed, steps, &args.pretrain_sets)?;
    Ok((dir, want))
}

/// The directory of [`pretrain_run`].
fn pretrain_dir(args: &ExperimentArgs, seed: u64) -> Result<PathBuf> {
    Ok(pretrain_run(args, seed)?.0)
}

/// Whether the pretraining run of `seed` is finished in this sitting's run directories with this invocation's
/// configuration (a directory of another configuration, or one cut short, is not the backbone a cell wants).
fn pretraining_done(args: &ExperimentArgs, seed: u64) -> Result<bool> {
    let (dir, want) = pretrain_run(args, seed)?;
    Ok(dir.join("buffer.json").exists()
        && dir.join("dpt").join("model.json").exists()
        && crate::experiment::recorded_config(&dir, |t| {
            bsp_pipeline::pretrain::PretrainConfig::parse(t, &[])
        })? == want)
}

/// Refuses to carry a committed seed of a pretrained cell whose recorded backbone (`backbones.csv`) this sitting's
/// pretraining run of the same seed does not reproduce: the same configuration made another backbone, so that seed's
/// committed evaluations are not what this code gives, and mixing them with this sitting's runs would compare two
/// programs. The message names the files to delete so that the next invocation runs those seeds again.
fn check_backbones(args: &ExperimentArgs, runs: &Path, old: &Path, steps: usize) -> Result<()> {
    let recorded = crate::experiment::read_backbones(old)?;
    let mut here: std::collections::BTreeMap<u64, String> = Default::default();
    let mut stale = Vec::new();
    for ((task, variant, seed), digest) in &recorded {
        let carried = sources(args, runs, old, task, variant, steps)?
            .get(*seed as usize)
            .is_some_and(|s| *s == Some(Source::Carried));
        if !carried || !pretraining_done(args, *seed)? {
            continue;
        }
        if !here.contains_key(seed) {
            let d = crate::experiment::backbone_digest(&pretrain_dir(args, *seed)?)?;
            here.insert(*seed, d);
        }
        if &here[seed] != digest {
            stale.push(format!("{task}-{variant}-seed{seed}.csv"));
        }
    }
    if !stale.is_empty() {
        bail!(
            "the committed runs {} were fine-tuned from backbones that this sitting's pretraining runs of the same \
             seeds and configuration do not reproduce ({} in {}): delete those CSVs (and their rows of {}) from {} \
             to run them again with this code, or pass --force to run everything again",
            stale.join(", "),
            crate::experiment::BACKBONES,
            old.display(),
            crate::experiment::BACKBONES,
            old.display()
        );
    }
    Ok(())
}

/// The run directory of one seed of a cell.
fn run_dir(runs: &Path, task: &str, variant: &str, seed: u64) -> PathBuf {
    runs.join(format!("{task}-{variant}-seed{seed}"))
}

fn args_with_sets(mut a: Vec<String>, sets: &[String]) -> Vec<String> {
    for s in sets {
        a.push("--set".into());
        a.push(s.clone());
    }
    a
}

/// What a run of a variant is: its resolved configuration (bsp's PPO or SAC, or the peer's JSON).
#[derive(Clone, Debug, PartialEq)]
enum Want {
    Ppo(RunConfig),
    Sac(SacRunConfig),
    Peer(serde_json::Value),
}

impl Want {
    /// The configuration with the run-directory paths of this machine (`finetune.init`, `finetune.normalizer`),
    /// the seed and the peer's library versions taken out, for comparing a carried cell's recorded configuration.
    fn portable(&self) -> Self {
        match self {
            Want::Ppo(c) => {
                let mut c = c.clone();
                c.seed = 0;
                crate::experiment::portable_finetune(&mut c.finetune);
                Want::Ppo(c)
            }
            Want::Sac(c) => Want::Sac(crate::experiment::portable_sac(c)),
            Want::Peer(v) => {
                // The versions too: the venv's pins (scripts/sb3/setup_venv.sh) fix them, and a session without
                // the venv cannot read them.
                let mut v = v.clone();
                v["seed"] = 0.into();
                if let Some(m) = v.as_object_mut() {
                    m.remove("sb3");
                    m.remove("torch");
                }
                Want::Peer(v)
            }
        }
    }

    /// `config-<task>-<variant>.<ext>`.
    fn ext(&self) -> &'static str {
        match self {
            Want::Peer(_) => "json",
            _ => "toml",
        }
    }

    /// The configuration file a run directory of this kind records.
    fn run_config(&self) -> &'static str {
        match self {
            Want::Peer(_) => "config.json",
            _ => "config.toml",
        }
    }

    /// Reads a recorded configuration of this kind.
    fn parse_like(&self, text: &str) -> Option<Want> {
        match self {
            Want::Ppo(_) => RunConfig::parse(text, &[]).ok().map(Want::Ppo),
            Want::Sac(_) => SacRunConfig::parse(text, &[]).ok().map(Want::Sac),
            Want::Peer(_) => serde_json::from_str(text).ok().map(Want::Peer),
        }
    }

    fn eval(&self) -> (usize, usize) {
        match self {
            Want::Ppo(c) => (c.eval.every, c.eval.episodes),
            Want::Sac(c) => (c.eval.every, c.eval.episodes),
            Want::Peer(v) => (
                v["eval_every"].as_u64().unwrap_or(0) as usize,
                v["eval_episodes"].as_u64().unwrap_or(0) as usize,
            ),
        }
    }
}

/// One run of the experiment: what it must be and the command that makes it.
struct RunSpec {
    want: Want,
    program: Option<PathBuf>,
    args: Vec<String>,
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

/// The configuration of one run of this experiment and the command that makes it.
fn run_spec(
    args: &ExperimentArgs,
    runs: &Path,
    task: &str,
    variant: &str,
    seed: u64,
    steps: usize,
) -> Result<RunSpec> {
    let out = run_dir(runs, task, variant, seed).display().to_string();
    let mut ppo_sets = vec![
        format!("seed={seed}"),
        format!("total_steps={steps}"),
        "ppo.threads=1".into(),
    ];
    ppo_sets.extend(args.sets.iter().cloned());
    let mut sac_sets = vec![
        format!("seed={seed}"),
        format!("total_steps={steps}"),
        "sac.threads=1".into(),
    ];
    sac_sets.extend(args.sac_sets.iter().cloned());
    let cmd = |a: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = a.iter().map(|s| s.to_string()).collect();
        v.extend(["--log".into(), "--out".into(), out.clone()]);
        v
    };
    let pretrained = || -> Result<String> { Ok(pretrain_dir(args, seed)?.display().to_string()) };
    // SAC from scratch: the task's SAC preset with the experiment's overrides.
    let sac_mlp = |sets: &[String]| -> Result<SacRunConfig> {
        let preset = bsp_agents::presets::preset("sac", task).context("task has no SAC preset")?;
        let mut all = vec![format!("env.task={task:?}")];
        all.extend(sets.iter().cloned());
        Ok(SacRunConfig::parse(preset, &all)?)
    };
    Ok(match variant {
        "ppo-mlp" => {
            // The fine-tuning preset's PPO with the MLP actor (the same PPO configuration as the DPT arms).
            let file = bsp_core::repo_root().join(format!("configs/finetune/{task}.toml"));
            let mut sets = vec![
                "actor.kind=\"mlp\"".to_string(),
                "ppo.engine=\"host\"".into(),
                "finetune.init=none".into(),
            ];
            sets.extend(ppo_sets);
            let preset = bsp_agents::presets::preset("finetune", task)
                .context("task has no fine-tuning preset")?;
            let mut all = vec![format!("env.task={task:?}")];
            all.extend(sets.iter().cloned());
            let file_s = file.display().to_string();
            RunSpec {
                want: Want::Ppo(RunConfig::parse(preset, &all)?),
                program: None,
                args: args_with_sets(
                    cmd(&[
                        "train", "--algo", "ppo", "--task", task, "--config", &file_s,
                    ]),
                    &sets,
                ),
            }
        }
        "ppo-random"
        | "ppo-pretrained"
        | "ppo-pretrained-fresh-norm"
        | "ppo-random-pretrained-norm" => {
            let init = if variant.starts_with("ppo-random") {
                "random".to_string()
            } else {
                pretrained()?
            };
            let mut sets = ppo_sets;
            match variant {
                "ppo-pretrained-fresh-norm" => sets.push("finetune.normalizer=\"fresh\"".into()),
                "ppo-random-pretrained-norm" => {
                    sets.push(format!("finetune.normalizer={:?}", pretrained()?))
                }
                _ => {}
            }
            RunSpec {
                want: Want::Ppo(bsp_pipeline::finetune::config(task, &init, None, &sets)?),
                program: None,
                args: args_with_sets(
                    cmd(&["finetune", "--algo", "ppo", "--task", task, "--init", &init]),
                    &sets,
                ),
            }
        }
        "sac-mlp" => RunSpec {
            want: Want::Sac(sac_mlp(&sac_sets)?),
            program: None,
            args: args_with_sets(cmd(&["train", "--algo", "sac", "--task", task]), &sac_sets),
        },
        "sac-mlp-norm" => {
            // sac-mlp with the DPT arms' Welford observation normalisation (actor and critics read normalised
            // states): what the frozen-DPT arms gain from the normaliser alone.
            let mut sets = sac_sets.clone();
            sets.push("sac.obs_norm=true".into());
            RunSpec {
                want: Want::Sac(sac_mlp(&sets)?),
                program: None,
                args: args_with_sets(cmd(&["train", "--algo", "sac", "--task", task]), &sets),
            }
        }
        "sac-random" | "sac-pretrained" | "sac-pretrained-fresh-norm" => {
            let init = if variant == "sac-random" {
                "random".to_string()
            } else {
                pretrained()?
            };
            let mut sets = sac_sets.clone();
            if variant == "sac-pretrained-fresh-norm" {
                sets.push("finetune.normalizer=\"fresh\"".into());
            }
            RunSpec {
                want: Want::Sac(bsp_pipeline::finetune::sac_config(
                    task, &init, None, &sets,
                )?),
                program: None,
                args: args_with_sets(
                    cmd(&["finetune", "--algo", "sac", "--task", task, "--init", &init]),
                    &sets,
                ),
            }
        }
        "sb3-sac" => {
            // SB3 at its defaults; only the budget, the seed and the evaluation schedule are the experiment's (those
            // of the SAC preset after --sac-set).
            let c = sac_mlp(&sac_sets)?;
            let eval = (c.eval.every, c.eval.episodes);
            // The venv is needed to run it (checked in `job_for`), not to compare a recorded configuration.
            let python = bsp_core::sb3_python(None);
            let script = bsp_core::repo_root().join("scripts/sb3/sac.py");
            let a: Vec<String> = vec![
                script.display().to_string(),
                "train".into(),
                "--task".into(),
                task.into(),
                "--seed".into(),
                seed.to_string(),
                "--steps".into(),
                steps.to_string(),
                "--eval-every".into(),
                eval.0.to_string(),
                "--eval-episodes".into(),
                eval.1.to_string(),
                "--threads".into(),
                "1".into(),
                "--out".into(),
                out,
            ];
            RunSpec {
                want: Want::Peer(peer_config(&python, task, seed, steps, eval)?),
                program: Some(python),
                args: a,
            }
        }
        v => bail!("unknown variant {v}"),
    })
}

/// The job that (continues to) make one run, or None when it is finished with this configuration.
fn job_for(
    spec: RunSpec,
    dir: &Path,
    label: &str,
    log: PathBuf,
    steps: usize,
) -> Result<Option<Job>> {
    let args = match &spec.want {
        Want::Ppo(c) => run_args_of(dir, c, |t| RunConfig::parse(t, &[]), label, spec.args)?,
        Want::Sac(c) => run_args_of(dir, c, |t| SacRunConfig::parse(t, &[]), label, spec.args)?,
        Want::Peer(want) => {
            if let Some(python) = spec.program.as_ref().filter(|p| !p.exists()) {
                bail!(
                    "sb3-sac needs the Stable-Baselines3 venv ({} not found): run `bash scripts/sb3/setup_venv.sh`, \
                     or leave the variant out (--variants, --no-baseline)",
                    python.display()
                );
            }
            let cpath = dir.join("config.json");
            if cpath.exists() {
                let got: serde_json::Value =
                    serde_json::from_str(&std::fs::read_to_string(&cpath)?).with_context(|| {
                        format!(
                            "{} is not JSON; move the run directory away",
                            cpath.display()
                        )
                    })?;
                if &got != want {
                    bail!(
                        "{} was run with another configuration than this experiment's; move it away",
                        dir.display()
                    );
                }
            }
            if dir.join("final_eval.json").exists() {
                println!("{label}: done earlier, kept ({})", dir.display());
                None
            } else {
                Some(spec.args)
            }
        }
    };
    Ok(args.map(|a| Job {
        program: spec.program,
        label: label.to_string(),
        log,
        dir: dir.to_path_buf(),
        args: a,
        total: steps as u64,
    }))
}

/// The (task, variant) cells of this sitting.
fn selected(args: &ExperimentArgs) -> Result<Vec<(String, String)>> {
    for t in &args.tasks {
        anyhow::ensure!(
            TASKS.contains(&t.as_str()),
            "--tasks: {t} is not a walker task ({})",
            TASKS.join(", ")
        );
    }
    for v in &args.variants {
        anyhow::ensure!(
            VARIANTS.contains(&v.as_str()),
            "--variants: {v} is not a variant ({})",
            VARIANTS.join(", ")
        );
        anyhow::ensure!(
            !(args.no_baseline && baseline(v)),
            "--variants {v} and --no-baseline: {v} is a baseline"
        );
    }
    let mut cells = Vec::new();
    for t in TASKS {
        if !(args.tasks.is_empty() || args.tasks.iter().any(|x| x == t)) {
            continue;
        }
        for v in VARIANTS {
            let chosen = if args.variants.is_empty() {
                !(args.no_baseline && baseline(v))
            } else {
                args.variants.iter().any(|x| x == v)
            };
            if chosen && applies(t, v) {
                cells.push((t.to_string(), v.to_string()));
            }
        }
    }
    anyhow::ensure!(
        !cells.is_empty(),
        "no cell to run: --variants and --tasks select nothing (the stand-only variants run on walker-stand)"
    );
    Ok(cells)
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    anyhow::ensure!(
        args.seeds != Some(0) && args.sitting_seeds != Some(0) && args.jobs >= 1,
        "need --seeds >= 1, --sitting-seeds >= 1 and --jobs >= 1"
    );
    let steps = args.steps.unwrap_or(STEPS);
    let pretrain_steps = args.pretrain_steps.unwrap_or(PRETRAIN_STEPS);
    let cells = selected(args)?;
    let runs = args.runs.join(NAME);
    std::fs::create_dir_all(&runs)?;
    let runs = runs.canonicalize()?;
    if args.collect_only {
        check_backbones(args, &runs, &args.results.join(NAME), steps)?;
        return aggregate(args, &runs, &[], steps, pretrain_steps);
    }
    // Seeds an earlier sitting finished are in the committed results (`--results`): they are not run again.
    let old = args.results.join(NAME);
    let mut srcs = Vec::new();
    for (task, variant) in &cells {
        srcs.push(sources(args, &runs, &old, task, variant, steps)?);
    }
    let to_run = |i: usize, seed: u64| -> bool {
        seed < args.sitting_seeds.unwrap_or(u64::MAX)
            && srcs[i]
                .get(seed as usize)
                .is_some_and(|s| *s != Some(Source::Carried))
    };
    // Phase 1: one pretraining run per seed that a pretrained arm still has to run, pretrain-explorers' walker-ppo
    // run of that seed (shared: a run one experiment finished is kept by the other).
    let most = cells
        .iter()
        .map(|(t, v)| seeds_of(args, t, v))
        .max()
        .unwrap_or(0);
    let mut phase1 = Vec::new();
    for seed in 0..most {
        if !(0..cells.len()).any(|i| uses_pretraining(&cells[i].1) && to_run(i, seed)) {
            continue;
        }
        let (dir, want, sets, rounds) = cell_run(
            &args.runs,
            WALKER_PPO,
            seed,
            pretrain_steps,
            &args.pretrain_sets,
        )?;
        phase1.extend(pretrain_job(
            &dir,
            &want,
            "ppo",
            &sets,
            format!("pretrain seed {seed}"),
            rounds,
        )?);
    }
    run_jobs(
        &format!("{NAME} pretraining"),
        "rounds",
        phase1,
        args.jobs,
        rounds_done,
    )?;
    check_backbones(args, &runs, &old, steps)?;
    // Phase 2: the cells' runs, seed-major (every cell's seed 0 first), so that a sitting cut short leaves whole
    // comparisons rather than one variant's seeds.
    let mut phase2 = Vec::new();
    for seed in 0..most {
        for (i, (task, variant)) in cells.iter().enumerate() {
            if !to_run(i, seed) {
                if srcs[i].get(seed as usize) == Some(&Some(Source::Carried)) {
                    println!("{task} {variant} seed {seed}: in the committed results, kept");
                }
                continue;
            }
            let dir = run_dir(&runs, task, variant, seed);
            let label = format!("{task} {variant} seed {seed}");
            let spec = run_spec(args, &runs, task, variant, seed, steps)?;
            let log = runs.join(format!("{task}-{variant}-seed{seed}.log"));
            phase2.extend(job_for(spec, &dir, &label, log, steps)?);
        }
    }
    run_jobs(
        &format!("{NAME} fine-tuning"),
        "steps",
        phase2,
        args.jobs,
        |d| last_step(d) as u64,
    )?;
    aggregate(args, &runs, &cells, steps, pretrain_steps)
}

/// Where one seed's evaluations come from: its finished run directory (this sitting's or an earlier one's), or the
/// CSV an earlier sitting left in the results directory (the cell's recorded configuration this invocation's).
#[derive(Clone, Copy, PartialEq)]
enum Source {
    Runs,
    Carried,
}

/// A cell's configuration with this machine's paths and the seed taken out ([`Want::portable`]), the form an earlier
/// sitting's `config-<task>-<variant>` is compared in. Building it reads no pretraining run (the fine-tuning
/// configuration of a pretrained arm only names its run directory), so a session that has none can compare.
fn portable_want(
    args: &ExperimentArgs,
    runs: &Path,
    task: &str,
    variant: &str,
    steps: usize,
) -> Result<Want> {
    Ok(run_spec(args, runs, task, variant, 0, steps)?
        .want
        .portable())
}

/// Each seed's source, None for a seed not finished (or of another configuration).
fn sources(
    args: &ExperimentArgs,
    runs: &Path,
    old: &Path,
    task: &str,
    variant: &str,
    steps: usize,
) -> Result<Vec<Option<Source>>> {
    // The per-seed CSVs an earlier sitting left in `old` (the committed results directory) count when the cell's
    // recorded configuration is this invocation's (paths of that machine's run directories and the seed aside)
    // and, for the pretrained arms, so is the recorded pretraining's. Run directories do not outlive a session, so
    // these CSVs are what an experiment run across sittings accumulates: a carried seed is not run again.
    let carried = !args.force && {
        let want = portable_want(args, runs, task, variant, steps)?;
        let recorded =
            std::fs::read_to_string(old.join(format!("config-{task}-{variant}.{}", want.ext())))
                .ok()
                .and_then(|t| want.parse_like(&t))
                .map(|g| g.portable());
        recorded == Some(want)
            && (!uses_pretraining(variant) || {
                let pre = pretrain_run(args, 0)?.1;
                std::fs::read_to_string(old.join("config-pretrain.toml"))
                    .ok()
                    .and_then(|t| bsp_pipeline::pretrain::PretrainConfig::parse(&t, &[]).ok())
                    == Some(pre)
            })
    };
    // Finished in this sitting's run directories with this invocation's configuration (a pretrained arm whose
    // pretraining run is gone cannot be checked against it).
    let finished = |seed: u64| -> Result<bool> {
        let dir = run_dir(runs, task, variant, seed);
        if !dir.join("final_eval.json").exists()
            || (uses_pretraining(variant) && !pretraining_done(args, seed)?)
        {
            return Ok(false);
        }
        let want = run_spec(args, runs, task, variant, seed, steps)?.want;
        Ok(std::fs::read_to_string(dir.join(want.run_config()))
            .ok()
            .and_then(|t| want.parse_like(&t))
            == Some(want))
    };
    let mut out = Vec::new();
    for seed in 0..seeds_of(args, task, variant) {
        out.push(if finished(seed)? {
            Some(Source::Runs)
        } else if carried
            && old
                .join(format!("{task}-{variant}-seed{seed}.csv"))
                .exists()
        {
            Some(Source::Carried)
        } else {
            None
        });
    }
    Ok(out)
}

/// Per seed: (step, mean eval return) of every evaluation.
type SeedCurves = Vec<Vec<(usize, f64)>>;

#[cfg(test)]
mod tests {
    use super::*;

    /// A session without the SB3 venv still recognises the peer's committed results: its configuration, versions
    /// unknown, matches the recorded one (versions known) in portable form, and only there.
    #[test]
    fn peer_results_are_recognised_without_the_venv() {
        let missing = Path::new("/nonexistent/sb3-venv/bin/python");
        let here =
            Want::Peer(peer_config(missing, "walker-stand", 2, 100_000, (10_000, 10)).unwrap());
        let mut recorded = peer_json(
            "walker-stand",
            0,
            100_000,
            (10_000, 10),
            serde_json::json!(["2.9.2", "2.15.0+cu132"]),
        );
        assert_ne!(Want::Peer(recorded.clone()), here);
        assert!(Want::Peer(recorded.clone()).portable() == here.portable());
        // Another budget or evaluation schedule is another configuration.
        recorded["steps"] = 50_000.into();
        assert!(Want::Peer(recorded).portable() != here.portable());
        let other = peer_json(
            "walker-stand",
            0,
            100_000,
            (10_000, 5),
            serde_json::json!([null, null]),
        );
        assert!(Want::Peer(other).portable() != here.portable());
    }
}
