//! Planning one seed of one variant on one task: its pretraining run, its run directory, its configuration and the
//! command that makes it; where a committed seed's files are and whether it is carried.
use super::{ExperimentSpec, PRETRAIN_DIR, algo_of, logged, overrides, peer, selected};
use crate::experiment::{ExperimentArgs, any_job, bsp_args, recorded_any_is, recorded_pretrain_is};
use crate::experiment_pretrain::{body_run, pretrain_job};
use crate::jobs::Job;
use anyhow::{Context, Result};
use bsp_agents::AnyConfig;
use bsp_pipeline::pretrain::{Algo, PretrainConfig};
use bsp_results::seeds::complete;
use std::path::{Path, PathBuf};

/// A variant's pretraining run of one seed: directory, configuration, overrides, rounds and label.
pub(crate) struct PreRun {
    pub(super) body: &'static str,
    pub(super) dir: PathBuf,
    pub(super) want: PretrainConfig,
    pub(super) algo: Algo,
    pub(super) sets: Vec<String>,
    pub(super) rounds: usize,
    pub(super) label: String,
}

/// One seed of one variant on one task: its pretraining run (if it reads one), its run and how to start it.
pub(crate) struct Planned {
    pub(super) pre: Option<PreRun>,
    pub dir: PathBuf,
    /// The run's configuration (a peer's: the SAC preset's whose budget and evaluation schedule it takes).
    pub want: AnyConfig,
    pub args: Vec<String>,
    /// A `peer` variant's run (`want` and `args` are then its evaluation schedule's source and its script's).
    pub(super) peer: Option<peer::PeerRun>,
}

/// The runs of `variant` seed `seed` on `task` under `runs` (absolute), at `steps` environment steps.
pub(crate) fn plan(
    spec: &ExperimentSpec,
    args: &ExperimentArgs,
    runs: &Path,
    task: &str,
    variant: &str,
    seed: u64,
    steps: usize,
) -> Result<Planned> {
    let v = spec.variant(variant).with_context(|| {
        format!(
            "unknown variant {variant}; the variants: {}",
            spec.variant_names().join(", ")
        )
    })?;
    let dir = match v.runs_as.as_ref().and_then(|r| r.split_once('/')) {
        Some((exp, var)) => runs.join(exp).join(format!("{task}-{var}-seed{seed}")),
        None => runs
            .join(&spec.name)
            .join(format!("{task}-{variant}-seed{seed}")),
    };
    let pre = v
        .pretrain
        .as_ref()
        .map(|name| -> Result<PreRun> {
            let p = &spec.pretrain[name];
            let body = task
                .parse::<bsp_env::TaskId>()
                .map_err(|e| anyhow::anyhow!("{e}"))?
                .body()
                .name();
            let algo = algo_of(&p.algo)?;
            let pretrain_steps = args
                .pretrain_steps
                .or(spec.pretrain_steps)
                .expect("validated");
            let user = auto_sets(spec, runs, p.auto_config, "pretrain", &args.pretrain_sets)?;
            let (dir, want, sets, rounds) = body_run(
                &args.runs,
                body,
                algo,
                &p.variant,
                &overrides(&p.set, None),
                seed,
                pretrain_steps,
                &user,
            )?;
            Ok(PreRun {
                body,
                dir,
                want,
                algo,
                sets,
                rounds,
                label: format!("pretrain {body}-{} seed {seed}", p.variant),
            })
        })
        .transpose()?;
    let pdir = pre.as_ref().map(|p| p.dir.display().to_string());
    let mut sets = vec![format!("seed={seed}"), format!("total_steps={steps}")];
    sets.extend(overrides(&spec.set, pdir.as_deref()));
    sets.extend(overrides(&v.set, pdir.as_deref()));
    // --sac-set reaches the off-policy runs (and a peer's schedule, the SAC preset's), --ppo-set the PPO ones.
    match v.algo.as_str() {
        "sac" | "ddpg" | "sb3-sac" => sets.extend(args.sac_sets.iter().cloned()),
        "ppo" => sets.extend(args.ppo_sets.iter().cloned()),
        _ => {}
    }
    sets.extend(args.sets.iter().cloned());
    let sets = auto_sets(spec, runs, v.auto_config, "train-sac", &sets)?;
    if v.command == "peer" {
        let mut all = vec![format!("env.task={task:?}")];
        all.extend(sets.iter().cloned());
        let preset = bsp_agents::presets::preset("sac", task)
            .with_context(|| format!("task {task} has no sac preset (the peer's schedule)"))?;
        let want = AnyConfig::parse("sac", preset, &all)?;
        let e = want.eval();
        let run = peer::peer_run(task, seed, steps, (e.every, e.episodes), &dir)?;
        return Ok(Planned {
            pre: None,
            dir,
            want,
            args: run.args.clone(),
            peer: Some(run),
        });
    }
    let (want, a) = match &v.init {
        None => {
            let mut head = vec!["train", "--algo", &v.algo, "--task", task];
            let file = v.config.as_ref().map(|f| {
                bsp_core::repo_root()
                    .join(f.replace("{task}", task))
                    .display()
                    .to_string()
            });
            let text = match &file {
                Some(f) => {
                    head.extend(["--config", f]);
                    std::fs::read_to_string(f)
                        .with_context(|| format!("variants {variant}: cannot read config {f}"))?
                }
                None => bsp_agents::presets::preset(&v.algo, task)
                    .with_context(|| format!("task {task} has no {} preset", v.algo))?
                    .to_string(),
            };
            let mut all = vec![format!("env.task={task:?}")];
            all.extend(sets.iter().cloned());
            let want = AnyConfig::parse(&v.algo, &text, &all)?;
            (want, bsp_args(&head, &dir, sets))
        }
        Some(init) => {
            let init = match &pdir {
                Some(p) => init.replace(PRETRAIN_DIR, p),
                None => init.clone(),
            };
            let want = match v.algo.as_str() {
                "ppo" => AnyConfig::Ppo(bsp_pipeline::finetune::config(task, &init, None, &sets)?),
                "sac" => AnyConfig::Sac(bsp_pipeline::finetune::sac_config(
                    task, &init, None, &sets,
                )?),
                _ => AnyConfig::Sac(bsp_pipeline::finetune::ddpg_config(
                    task, &init, None, &sets,
                )?),
            };
            let head = [
                "finetune", "--algo", &v.algo, "--task", task, "--init", &init,
            ];
            (want, bsp_args(&head, &dir, sets))
        }
    };
    Ok(Planned {
        pre,
        dir,
        want,
        args: a,
        peer: None,
    })
}

/// The probe's preset file of a spec with a `[probe]`: RUNS/<name>/<task>-probe.toml.
pub(super) fn probe_path(spec: &ExperimentSpec, runs: &Path) -> Option<PathBuf> {
    let p = spec.probe.as_ref()?;
    Some(runs.join(&spec.name).join(format!("{}-probe.toml", p.task)))
}

/// Runs the spec's probe once (it is deterministic; an existing file is kept).
pub(super) fn write_probe(spec: &ExperimentSpec, runs: &Path) -> Result<()> {
    let (Some(p), Some(path)) = (&spec.probe, probe_path(spec, runs)) else {
        return Ok(());
    };
    if !path.exists() {
        std::fs::create_dir_all(path.parent().expect("a parent"))?;
        let probe = bsp_pipeline::autoconfig::measure(p.task.parse()?, p.episodes, p.seed)?;
        let text = bsp_pipeline::autoconfig::preset_toml(
            &probe,
            &format!(
                "bsp probe --task {} --episodes {} --seed {}",
                p.task, p.episodes, p.seed
            ),
        );
        bsp_core::write_atomic(&path, text.as_bytes())
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// `sets` with the probe preset's `table` in front when `auto` (as `--auto-config` applies it).
pub(super) fn auto_sets(
    spec: &ExperimentSpec,
    runs: &Path,
    auto: bool,
    table: &str,
    sets: &[String],
) -> Result<Vec<String>> {
    Ok(if auto {
        let probe = probe_path(spec, runs).expect("validated: auto_config has a probe");
        bsp_pipeline::autoconfig::with_auto_config(Some(&probe), table, sets)?
    } else {
        sets.to_vec()
    })
}

/// A seed's committed CSV and its cell's recorded configurations (fine-tuning, pretraining).
pub(super) fn committed(
    spec: &ExperimentSpec,
    args: &ExperimentArgs,
    task: &str,
    variant: &str,
    seed: u64,
) -> (PathBuf, PathBuf, PathBuf) {
    let old = args.results.join(&spec.name);
    (
        old.join(format!("{task}-{variant}-seed{seed}.csv")),
        old.join(config_name(spec, task, variant)),
        old.join(pretrain_config_name(spec, task, variant)),
    )
}

/// The file name of a cell's recorded configuration: `config-<task>-<variant>.toml` (`.json`: a peer's).
pub(super) fn config_name(spec: &ExperimentSpec, task: &str, variant: &str) -> String {
    let peer = spec.variant(variant).is_some_and(|v| v.command == "peer");
    format!(
        "config-{task}-{variant}.{}",
        if peer { "json" } else { "toml" }
    )
}

/// The file name of a cell's recorded pretraining configuration (`report.pretrain_configs`).
pub(super) fn pretrain_config_name(spec: &ExperimentSpec, task: &str, variant: &str) -> String {
    match spec.report.pretrain_configs.as_deref() {
        Some("per-variant") => format!("config-pretrain-{variant}.toml"),
        Some(_) => format!(
            "config-pretrain-{}.toml",
            task.split('-').next().unwrap_or(task)
        ),
        None => format!("config-pretrain-{task}-{variant}.toml"),
    }
}

/// Whether an earlier sitting committed this seed whole, with this invocation's configurations.
pub(super) fn carried(
    spec: &ExperimentSpec,
    args: &ExperimentArgs,
    task: &str,
    variant: &str,
    seed: u64,
    steps: usize,
    p: &Planned,
) -> bool {
    let (csv, ft, pt) = committed(spec, args, task, variant, seed);
    complete(&csv, steps)
        && recorded_are(&ft, &pt, p)
        && (spec.report.logged.is_none()
            || !logged::committed_logged(&args.results.join(&spec.name), task, variant, seed)
                .is_empty())
}

/// Whether a seed's committed configurations (`ft`: the run's, `pt`: its pretraining's) are `p`'s.
pub(super) fn recorded_are(ft: &Path, pt: &Path, p: &Planned) -> bool {
    let run = match &p.peer {
        Some(run) => peer::recorded_is(ft, &run.want),
        None => recorded_any_is(ft, &p.want),
    };
    run && p
        .pre
        .as_ref()
        .is_none_or(|pre| recorded_pretrain_is(pt, &pre.want))
}

/// The arguments a spec takes, checked against it.
fn check_args(args: &ExperimentArgs, spec: &ExperimentSpec) -> Result<()> {
    let name = spec.name.as_str();
    anyhow::ensure!(
        args.cells.is_empty(),
        "{name} takes --tasks, --variants, --seeds, --sitting-seeds, --steps, --set, --sac-set, --ppo-set, \
         --pretrain-set, --jobs and --collect-only"
    );
    let has = |algos: &[&str]| {
        spec.variants
            .iter()
            .any(|v| algos.contains(&v.algo.as_str()))
    };
    anyhow::ensure!(
        args.sac_sets.is_empty() || has(&["sac", "ddpg", "sb3-sac"]),
        "--sac-set: {name} has no SAC or DDPG variant (--set reaches every run)"
    );
    anyhow::ensure!(
        args.ppo_sets.is_empty() || has(&["ppo"]),
        "--ppo-set: {name} has no PPO variant (--set reaches every run)"
    );
    anyhow::ensure!(
        args.seeds != Some(0) && args.jobs >= 1 && args.sitting_seeds != Some(0),
        "need --seeds >= 1, --sitting-seeds >= 1 and --jobs >= 1"
    );
    Ok(())
}

/// One seed of one cell as this invocation schedules it.
pub(crate) struct Scheduled<'a> {
    pub task: &'a str,
    pub variant: &'a str,
    pub seed: u64,
    pub label: String,
    pub plan: Planned,
}

/// The spec's runs directory for this invocation (absolute, made, the probe's preset written) and its steps.
pub(crate) fn prepare(args: &ExperimentArgs, spec: &ExperimentSpec) -> Result<(PathBuf, usize)> {
    check_args(args, spec)?;
    std::fs::create_dir_all(args.runs.join(&spec.name))?;
    let runs = std::path::absolute(&args.runs)?;
    write_probe(spec, &runs)?;
    Ok((runs, args.steps.unwrap_or(spec.steps)))
}

/// The runs this invocation chooses (`--tasks`, `--variants`, `--sitting-seeds`), planned: seed 0 of every chosen
/// cell first, then seed 1, ...
pub(crate) fn schedule<'a>(
    spec: &'a ExperimentSpec,
    args: &'a ExperimentArgs,
    runs: &Path,
    steps: usize,
) -> Result<Vec<Scheduled<'a>>> {
    let all_tasks: Vec<&str> = spec.tasks.iter().map(String::as_str).collect();
    let tasks = selected(&args.tasks, &all_tasks, "tasks")?;
    let variants = selected(&args.variants, &spec.variant_names(), "variants")?;
    let most = spec
        .variants
        .iter()
        .flat_map(|v| tasks.iter().map(|t| spec.planned(args, v, t)))
        .max()
        .unwrap_or(0);
    let mut out = Vec::new();
    for seed in 0..most.min(args.sitting_seeds.unwrap_or(most)) {
        for &task in &tasks {
            for &variant in &variants {
                if seed >= spec.planned(args, spec.variant(variant).expect("selected"), task) {
                    continue;
                }
                out.push(Scheduled {
                    task,
                    variant,
                    seed,
                    label: format!("{task} {variant} seed {seed}"),
                    plan: plan(spec, args, runs, task, variant, seed, steps)?,
                });
            }
        }
    }
    Ok(out)
}

impl Scheduled<'_> {
    /// Whether the run needs no job, said so: finished in its directory, or carried from the committed results.
    pub(crate) fn settled(
        &self,
        spec: &ExperimentSpec,
        args: &ExperimentArgs,
        steps: usize,
    ) -> bool {
        let (p, label) = (&self.plan, &self.label);
        if p.dir.join("final_eval.json").exists() {
            println!("{label}: done earlier, kept");
            return true;
        }
        if carried(spec, args, self.task, self.variant, self.seed, steps, p) {
            println!("{label}: in the committed results, kept");
            return true;
        }
        false
    }

    /// The job that makes (or resumes) the run's pretraining: None without one or when it is finished.
    pub(crate) fn pretraining_job(&self) -> Result<Option<Job>> {
        let Some(pre) = &self.plan.pre else {
            return Ok(None);
        };
        pretrain_job(
            &pre.dir,
            &pre.want,
            pre.algo.name(),
            &pre.sets,
            pre.label.clone(),
            pre.rounds,
        )
    }

    /// The job that makes (or resumes) the run itself: None when it is finished.
    pub(crate) fn job(&self, steps: usize) -> Result<Option<Job>> {
        let (p, label) = (&self.plan, self.label.clone());
        match &p.peer {
            Some(run) => peer::peer_job(run, &p.dir, label, steps),
            None => any_job(&p.dir, &p.want, label, p.args.clone(), steps),
        }
    }

    /// The label and directory of the run's pretraining, if it reads one.
    pub(crate) fn pretraining(&self) -> Option<(&str, &Path)> {
        self.plan
            .pre
            .as_ref()
            .map(|p| (p.label.as_str(), p.dir.as_path()))
    }
}
