//! Experiments as data (issue 41): an experiment is a spec file, `bsp sweep`'s TOML grown with pretraining
//! dependencies, a variant list of typed overrides, evaluation steps, comparisons and the README's text, run by
//! [`run`], which plans the jobs, carries committed seeds, collects, aggregates and writes the results contract.
//! The committed ones live in `configs/experiments/` and are built into the binary (`bsp experiment NAME`); any
//! other file runs with `bsp experiment --spec FILE`.
//!
//! ```toml
//! name = "body-reuse"
//! tasks = ["walker-run", "cheetah-run"]
//! steps = 100000             # environment steps per run
//! seeds = 2                  # seeds per variant unless the variant says
//! pretrain_steps = 160000    # reward-free steps of every pretraining run
//! eval_at = [10000, 50000, 100000]   # the README table's columns
//! compare_at = [50000, 100000]       # where the comparisons are computed
//! set = { "sac.threads" = 1 }        # overrides of every run (typed; nested tables are dotted keys)
//!
//! [pretrain.curiosity]       # a pretraining dependency: seed S of the body of each task
//! algo = "ppo"               # ppo | ddpg | random
//! variant = "ppo"            # RUNS/pretrain-explorers/<body>-<variant>-seedS
//! set = {}                   # overrides of the body's preset
//!
//! [[variants]]               # in the tables' and plots' order
//! name = "data"
//! command = "train"          # train | finetune
//! algo = "sac"               # sac | ddpg
//! pretrain = "curiosity"     # optional: the pretraining this variant reads
//! init = "{pretrain}"        # finetune: the backbone, "{pretrain}" or "random"
//! seeds = 5                  # optional
//! set = { "sac.obs_norm" = true, "finetune.replay_init" = "{pretrain}" }
//!
//! [report]
//! compare = [["data", "sac-mlp"]]    # P(x > y) at compare_at
//! plot_title = "reusing stage 1"
//! intro = "..."              # {steps}, {pretrain_steps} and {plan} are filled in
//! plan = "..."               # the seeds per arm, in words
//! unbuilt = "..."            # optional: what the experiment asks for that is not built yet
//! ```
//!
//! `{pretrain}` in a string stands for the variant's pretraining run directory of the same seed.
use crate::aggregate::probability_of_improvement;
use crate::experiment::{
    ExperimentArgs, bsp_args, command_tail, commit_results, complete, finetune_args,
    portable_pretrain, portable_sac, read_evals, read_result_csv, reading_placeholder,
    recorded_pretrain_is, recorded_sac_is, run_phases, sac_job, seed_entries, write_result_csv,
};
use crate::experiment_pretrain::{body_run, pretrain_job};
use crate::results::{Curve, Entry, plot, stage, write_summary};
use anyhow::{Context, Result, bail};
use bsp_agents::sac::SacRunConfig;
use bsp_pipeline::pretrain::{Algo, PretrainConfig};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The committed experiments that are spec files: (name, the file's text).
const BUILTIN: [(&str, &str); 2] = [
    (
        "body-reuse",
        include_str!("../../../configs/experiments/body-reuse.toml"),
    ),
    (
        "playground-walker",
        include_str!("../../../configs/experiments/playground-walker.toml"),
    ),
];

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSpec {
    pub name: String,
    pub tasks: Vec<String>,
    pub steps: usize,
    pub seeds: u64,
    #[serde(default)]
    pub pretrain_steps: Option<usize>,
    pub eval_at: Vec<usize>,
    #[serde(default)]
    pub compare_at: Vec<usize>,
    #[serde(default)]
    pub set: toml::Table,
    #[serde(default)]
    pub pretrain: BTreeMap<String, Pretraining>,
    pub variants: Vec<Variant>,
    pub report: Report,
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pretraining {
    pub algo: String,
    pub variant: String,
    #[serde(default)]
    pub set: toml::Table,
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    pub name: String,
    pub command: String,
    pub algo: String,
    #[serde(default)]
    pub pretrain: Option<String>,
    #[serde(default)]
    pub init: Option<String>,
    #[serde(default)]
    pub seeds: Option<u64>,
    #[serde(default)]
    pub set: toml::Table,
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Report {
    #[serde(default)]
    pub compare: Vec<[String; 2]>,
    pub plot_title: String,
    pub intro: String,
    pub plan: String,
    #[serde(default)]
    pub unbuilt: Option<String>,
    /// Whether the README tabulates the pretraining runs' final held-out next-state error (`pretraining.csv`).
    #[serde(default)]
    pub pretraining: bool,
}

/// The placeholder for a variant's pretraining run directory.
const PRETRAIN_DIR: &str = "{pretrain}";

/// `key=value` overrides from a typed table, nested tables flattened into dotted keys (in key order), with
/// `{pretrain}` in strings replaced by `pretrain`.
fn overrides(table: &toml::Table, pretrain: Option<&str>) -> Vec<String> {
    fn walk(prefix: &str, t: &toml::Table, pretrain: Option<&str>, out: &mut Vec<String>) {
        for (k, v) in t {
            let key = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            match v {
                toml::Value::Table(inner) => walk(&key, inner, pretrain, out),
                v => out.push(format!("{key}={}", filled(v, pretrain))),
            }
        }
    }
    let mut out = Vec::new();
    walk("", table, pretrain, &mut out);
    out
}

/// `v` as TOML, `{pretrain}` in its strings replaced.
fn filled(v: &toml::Value, pretrain: Option<&str>) -> toml::Value {
    match (v, pretrain) {
        (toml::Value::String(s), Some(p)) => toml::Value::String(s.replace(PRETRAIN_DIR, p)),
        (toml::Value::Array(a), _) => {
            toml::Value::Array(a.iter().map(|x| filled(x, pretrain)).collect())
        }
        _ => v.clone(),
    }
}

/// Whether a typed table mentions `{pretrain}` anywhere.
fn mentions_pretrain(t: &toml::Table) -> bool {
    overrides(t, None).iter().any(|s| s.contains(PRETRAIN_DIR))
}

fn algo_of(name: &str) -> Result<Algo> {
    Ok(match name {
        "ppo" => Algo::Ppo,
        "ddpg" => Algo::Ddpg,
        "random" => Algo::Random,
        a => bail!("pretraining algo {a:?}: one of ppo, ddpg, random"),
    })
}

fn names_ok(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
}

impl ExperimentSpec {
    /// Parses and checks a spec; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self> {
        let spec: Self =
            toml::from_str(text).with_context(|| format!("{origin}: not an experiment spec"))?;
        spec.validate().with_context(|| origin.to_string())?;
        Ok(spec)
    }

    /// A spec file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the experiment spec {}", path.display()))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// A committed experiment's spec (built into the binary from `configs/experiments/NAME.toml`).
    pub fn builtin(name: &str) -> Result<Self> {
        let (_, text) = BUILTIN
            .iter()
            .find(|(n, _)| *n == name)
            .with_context(|| format!("no built-in experiment spec {name:?}"))?;
        Self::parse(text, &format!("configs/experiments/{name}.toml"))
    }

    fn validate(&self) -> Result<()> {
        anyhow::ensure!(
            names_ok(&self.name) && !self.name.contains('.'),
            "name {:?}: letters, digits, '-' and '_' only (it names directories)",
            self.name
        );
        anyhow::ensure!(!self.tasks.is_empty(), "tasks: give at least one");
        for t in &self.tasks {
            t.parse::<bsp_env::TaskId>()
                .map_err(|e| anyhow::anyhow!("tasks: {e}"))?;
        }
        anyhow::ensure!(self.steps > 0, "steps must be at least 1");
        anyhow::ensure!(self.seeds > 0, "seeds must be at least 1");
        anyhow::ensure!(
            !self.eval_at.is_empty(),
            "eval_at: give the steps the table shows"
        );
        anyhow::ensure!(!self.variants.is_empty(), "variants: give at least one");
        for (name, p) in &self.pretrain {
            algo_of(&p.algo).with_context(|| format!("pretrain.{name}"))?;
            anyhow::ensure!(
                names_ok(&p.variant),
                "pretrain.{name}.variant {:?}: letters, digits, '-', '_' and '.' only",
                p.variant
            );
        }
        anyhow::ensure!(
            self.pretrain.is_empty() || self.pretrain_steps.is_some_and(|s| s > 0),
            "pretrain_steps: the pretraining runs' reward-free steps (at least 1)"
        );
        for (i, v) in self.variants.iter().enumerate() {
            let n = &v.name;
            anyhow::ensure!(
                names_ok(n),
                "variants[{i}].name {n:?}: letters, digits, '-', '_' and '.' only (it names directories)"
            );
            anyhow::ensure!(
                self.variants[..i].iter().all(|w| &w.name != n),
                "variants: {n} twice"
            );
            match (v.command.as_str(), v.algo.as_str()) {
                ("train" | "finetune", "sac" | "ddpg") => {}
                (c, a) => bail!(
                    "variants {n}: command {c:?} with algo {a:?}; commands: train, finetune; algos: sac, ddpg \
                     (PPO experiments are not spec files yet)"
                ),
            }
            anyhow::ensure!(
                (v.command == "finetune") == v.init.is_some(),
                "variants {n}: `init` (\"{PRETRAIN_DIR}\" or \"random\") is what `finetune` needs and `train` \
                 refuses"
            );
            if let Some(i) = &v.init {
                anyhow::ensure!(
                    i == PRETRAIN_DIR || i == "random",
                    "variants {n}: init {i:?}: \"{PRETRAIN_DIR}\" (its pretraining run) or \"random\""
                );
            }
            if let Some(p) = &v.pretrain {
                anyhow::ensure!(
                    self.pretrain.contains_key(p),
                    "variants {n}: pretrain {p:?} is not one of the spec's [pretrain.*] ({})",
                    self.pretrain.keys().cloned().collect::<Vec<_>>().join(", ")
                );
            } else {
                anyhow::ensure!(
                    v.init.as_deref() != Some(PRETRAIN_DIR) && !mentions_pretrain(&v.set),
                    "variants {n}: \"{PRETRAIN_DIR}\" needs `pretrain` (which pretraining run it names)"
                );
            }
            anyhow::ensure!(v.seeds != Some(0), "variants {n}: seeds must be at least 1");
        }
        for [x, y] in &self.report.compare {
            for z in [x, y] {
                anyhow::ensure!(
                    self.variant(z).is_some(),
                    "report.compare: {z} is not a variant"
                );
            }
        }
        Ok(())
    }

    fn variant(&self, name: &str) -> Option<&Variant> {
        self.variants.iter().find(|v| v.name == name)
    }

    /// Seeds planned for `variant`: `--seeds` for every arm when given, else the variant's, else the spec's.
    fn planned(&self, args: &ExperimentArgs, variant: &Variant) -> u64 {
        args.seeds.unwrap_or(variant.seeds.unwrap_or(self.seeds))
    }

    fn variant_names(&self) -> Vec<&str> {
        self.variants.iter().map(|v| v.name.as_str()).collect()
    }
}

/// A variant's pretraining run of one seed: directory, configuration, overrides, rounds and label.
struct PreRun {
    body: &'static str,
    dir: PathBuf,
    want: PretrainConfig,
    algo: Algo,
    sets: Vec<String>,
    rounds: usize,
    label: String,
}

/// One seed of one variant on one task: its pretraining run (if it reads one), its run and how to start it.
pub(crate) struct Planned {
    pre: Option<PreRun>,
    pub dir: PathBuf,
    pub want: SacRunConfig,
    pub args: Vec<String>,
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
    let dir = runs
        .join(&spec.name)
        .join(format!("{task}-{variant}-seed{seed}"));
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
            let (dir, want, sets, rounds) = body_run(
                &args.runs,
                body,
                algo,
                &p.variant,
                &overrides(&p.set, None),
                seed,
                pretrain_steps,
                &args.pretrain_sets,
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
    sets.extend(args.sac_sets.iter().cloned());
    let (want, a) = match &v.init {
        None => {
            let preset = bsp_agents::presets::preset(&v.algo, task)
                .with_context(|| format!("task {task} has no {} preset", v.algo))?;
            let mut all = vec![format!("env.task={task:?}")];
            all.extend(sets.iter().cloned());
            let want = SacRunConfig::parse(preset, &all)?;
            let a = bsp_args(&["train", "--algo", &v.algo, "--task", task], &dir, sets);
            (want, a)
        }
        Some(init) => {
            let init = match &pdir {
                Some(p) => init.replace(PRETRAIN_DIR, p),
                None => init.clone(),
            };
            let want = match v.algo.as_str() {
                "sac" => bsp_pipeline::finetune::sac_config(task, &init, None, &sets)?,
                _ => bsp_pipeline::finetune::ddpg_config(task, &init, None, &sets)?,
            };
            (want, finetune_args(&v.algo, task, &init, &dir, sets))
        }
    };
    Ok(Planned {
        pre,
        dir,
        want,
        args: a,
    })
}

/// A seed's committed CSV and its cell's recorded configurations (fine-tuning, pretraining).
fn committed(
    spec: &ExperimentSpec,
    args: &ExperimentArgs,
    task: &str,
    variant: &str,
    seed: u64,
) -> (PathBuf, PathBuf, PathBuf) {
    let old = args.results.join(&spec.name);
    (
        old.join(format!("{task}-{variant}-seed{seed}.csv")),
        old.join(format!("config-{task}-{variant}.toml")),
        old.join(format!("config-pretrain-{task}-{variant}.toml")),
    )
}

/// Whether an earlier sitting committed this seed whole, with this invocation's configurations.
fn carried(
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
        && recorded_sac_is(&ft, &p.want)
        && p.pre
            .as_ref()
            .is_none_or(|pre| recorded_pretrain_is(&pt, &pre.want))
}

/// The names `list` picks from `all` (all of them when it is empty), in `all`'s order; an unknown one is an error.
fn selected<'a>(list: &'a [String], all: &[&'a str], what: &str) -> Result<Vec<&'a str>> {
    for x in list {
        anyhow::ensure!(
            all.contains(&x.as_str()),
            "--{what}: {x} is not one of {}",
            all.join(", ")
        );
    }
    Ok(all
        .iter()
        .copied()
        .filter(|x| list.is_empty() || list.iter().any(|y| y == x))
        .collect())
}

/// `bsp experiment` on a spec: the runs not finished and not carried (pretraining first), then the results.
pub fn run(args: &ExperimentArgs, spec: &ExperimentSpec) -> Result<()> {
    let name = spec.name.as_str();
    anyhow::ensure!(
        !args.no_baseline && args.sets.is_empty() && args.cells.is_empty(),
        "{name} takes --tasks, --variants, --seeds, --sitting-seeds, --steps, --sac-set, --pretrain-set, --jobs and \
         --collect-only"
    );
    anyhow::ensure!(
        args.seeds != Some(0) && args.jobs >= 1 && args.sitting_seeds != Some(0),
        "need --seeds >= 1, --sitting-seeds >= 1 and --jobs >= 1"
    );
    let all_tasks: Vec<&str> = spec.tasks.iter().map(String::as_str).collect();
    let tasks = selected(&args.tasks, &all_tasks, "tasks")?;
    let variants = selected(&args.variants, &spec.variant_names(), "variants")?;
    let steps = args.steps.unwrap_or(spec.steps);
    std::fs::create_dir_all(args.runs.join(name))?;
    let runs = std::path::absolute(&args.runs)?;
    if !args.collect_only {
        let (mut phase1, mut phase2) = (Vec::new(), Vec::new());
        let mut pretraining = std::collections::BTreeSet::new();
        let most = spec
            .variants
            .iter()
            .map(|v| spec.planned(args, v))
            .max()
            .unwrap_or(0);
        // Seed 0 of every chosen cell first, then seed 1, ...
        for seed in 0..most.min(args.sitting_seeds.unwrap_or(most)) {
            for &task in &tasks {
                for &variant in &variants {
                    if seed >= spec.planned(args, spec.variant(variant).expect("selected")) {
                        continue;
                    }
                    let p = plan(spec, args, &runs, task, variant, seed, steps)?;
                    if p.dir.join("final_eval.json").exists()
                        || carried(spec, args, task, variant, seed, steps, &p)
                    {
                        continue;
                    }
                    if let Some(pre) = &p.pre
                        && pretraining.insert(pre.dir.clone())
                    {
                        phase1.extend(pretrain_job(
                            &pre.dir,
                            &pre.want,
                            pre.algo.name(),
                            &pre.sets,
                            pre.label.clone(),
                            pre.rounds,
                        )?);
                    }
                    let label = format!("{task} {variant} seed {seed}");
                    phase2.extend(sac_job(&p.dir, &p.want, label, p.args.clone(), steps)?);
                }
            }
        }
        run_phases(name, phase1, phase2, args.jobs)?;
    }
    collect(spec, args, &runs, &tasks, &variants, steps)
}

/// One cell's seeds that are missing: (task, variant, seeds).
type Missing<'a> = Vec<(&'a str, &'a str, Vec<u64>)>;

fn collect(
    spec: &ExperimentSpec,
    args: &ExperimentArgs,
    runs: &Path,
    tasks: &[&str],
    variants: &[&str],
    steps: usize,
) -> Result<()> {
    let name = spec.name.as_str();
    let mut command = format!("bsp experiment {name}");
    if let Some(n) = args.seeds {
        command.push_str(&format!(" --seeds {n}"));
    }
    command.push_str(&format!(" --steps {steps}"));
    if !args.tasks.is_empty() {
        command.push_str(&format!(" --tasks {}", tasks.join(",")));
    }
    if !args.variants.is_empty() {
        command.push_str(&format!(" --variants {}", variants.join(",")));
    }
    command.push_str(&command_tail(args));
    let staged = stage(&args.results.join(name), name, &command, args.force)?;
    let out = staged.dir.clone();
    let mut entries: Vec<Entry> = Vec::new();
    let mut missing: Missing = Vec::new();
    let mut tables = String::new();
    let mut poi_rows = Vec::new();
    let mut poi_md = String::from(
        "| task | x | y | step | P(x > y) [95% CI] | IQM x | IQM y |\n|---|---|---|---:|---|---:|---:|\n",
    );
    let at = |es: &[Entry], s: usize| es.iter().find(|e| e.step == s).cloned();
    for &task in tasks {
        let mut curves = Vec::new();
        let mut by_variant: Vec<(&str, Vec<Entry>)> = Vec::new();
        for &variant in variants {
            let mut evals = Vec::new();
            for seed in 0..spec.planned(args, spec.variant(variant).expect("selected")) {
                let p = plan(spec, args, runs, task, variant, seed, steps)?;
                let (csv, ft, pt) = committed(spec, args, task, variant, seed);
                let config = out.join(format!("config-{task}-{variant}.toml"));
                let pconfig = out.join(format!("config-pretrain-{task}-{variant}.toml"));
                let ev = if p.dir.join("final_eval.json").exists() {
                    Some(read_evals(&p.dir.join("eval.csv"))?)
                } else if carried(spec, args, task, variant, seed, steps, &p) {
                    if !config.exists() {
                        std::fs::copy(&ft, &config)?;
                        if p.pre.is_some() {
                            std::fs::copy(&pt, &pconfig)?;
                        }
                    }
                    Some(read_result_csv(&csv)?)
                } else {
                    None
                };
                let Some(ev) = ev else {
                    match missing.last_mut() {
                        Some((t, v, list)) if *t == task && *v == variant => list.push(seed),
                        _ => missing.push((task, variant, vec![seed])),
                    }
                    continue;
                };
                std::fs::write(&config, portable_sac(&p.want).to_toml())?;
                if let Some(pre) = &p.pre {
                    std::fs::write(&pconfig, portable_pretrain(&pre.want).to_toml())?;
                }
                write_result_csv(&out.join(format!("{task}-{variant}-seed{seed}.csv")), &ev)?;
                evals.push(ev);
            }
            let es = seed_entries(task, variant, &evals);
            if !es.is_empty() {
                curves.push(Curve::from_entries(
                    variant,
                    &es.iter().collect::<Vec<_>>(),
                    true,
                ));
            }
            by_variant.push((variant, es));
        }
        if !curves.is_empty() {
            plot(
                &out.join(format!("learning_curve_{task}")),
                &format!("{task}: {} (IQM, 95% CI)", spec.report.plot_title),
                "eval return",
                &curves,
            )?;
        }
        tables.push_str(&format!(
            "\n### {task}\n\n| variant | {} |\n|---|{}\n",
            spec.eval_at
                .iter()
                .map(|s| format!("{}k", s / 1000))
                .collect::<Vec<_>>()
                .join(" | "),
            "---|".repeat(spec.eval_at.len())
        ));
        for (v, es) in &by_variant {
            let cells: Vec<String> = spec
                .eval_at
                .iter()
                .map(|&s| {
                    at(es, s).map_or("-".into(), |e| {
                        format!(
                            "{:.1} [{:.1}, {:.1}] ({})",
                            e.iqm, e.ci95[0], e.ci95[1], e.seeds
                        )
                    })
                })
                .collect();
            tables.push_str(&format!("| {v} | {} |\n", cells.join(" | ")));
        }
        for [x, y] in &spec.report.compare {
            let (Some(xs), Some(ys)) = (
                by_variant.iter().find(|v| v.0 == x),
                by_variant.iter().find(|v| v.0 == y),
            ) else {
                continue;
            };
            for &s in &spec.compare_at {
                let (Some(a), Some(b)) = (at(&xs.1, s), at(&ys.1, s)) else {
                    continue;
                };
                let (p, ci) = probability_of_improvement(&a.per_seed, &b.per_seed, s as u32);
                poi_md.push_str(&format!(
                    "| {task} | {x} | {y} | {}k | {p:.2} [{:.2}, {:.2}] | {:.1} | {:.1} |\n",
                    s / 1000,
                    ci[0],
                    ci[1],
                    a.iqm,
                    b.iqm
                ));
                poi_rows.push(serde_json::json!({
                    "task": task, "x": x, "y": y, "step": s, "probability_of_improvement": p,
                    "ci95": ci, "iqm_x": a.iqm, "iqm_y": b.iqm,
                }));
            }
        }
        entries.extend(by_variant.into_iter().flat_map(|v| v.1));
    }
    write_summary(&out, name, &command, &entries)?;
    std::fs::write(
        out.join("comparisons.json"),
        serde_json::to_string_pretty(
            &serde_json::json!({ "probability_of_improvement": poi_rows }),
        )?,
    )?;
    let stage1 = if spec.report.pretraining {
        pretraining_table(spec, args, &out, tasks, variants, steps)?
    } else {
        String::new()
    };
    let status = status(spec, &command, tasks, variants, &missing);
    let keep = reading_placeholder(&staged);
    let plan = match args.seeds {
        Some(n) => format!("{n} (`--seeds`)"),
        None => spec.report.plan.clone(),
    };
    let pretrain_steps = args
        .pretrain_steps
        .or(spec.pretrain_steps)
        .map_or("-".to_string(), |s| s.to_string());
    let intro = spec
        .report
        .intro
        .replace("{steps}", &steps.to_string())
        .replace("{pretrain_steps}", &pretrain_steps)
        .replace("{plan}", &plan);
    let pretrain_files = if spec.pretrain.is_empty() {
        ""
    } else {
        " and `config-pretrain-<task>-<variant>.toml`"
    };
    let readme = format!(
        "# {name}\n\n{intro}\n\nCommand: `{command}`\n\n{status}\n\n## Eval return, IQM [95% CI] (seeds)\n{tables}\n\
         ## Probability of improvement (rliable's, 95% bootstrap interval; also in `comparisons.json`)\n\n{poi_md}\n{stage1}\
         Files: `<task>-<variant>-seedS.csv` (step, mean return, the 10 episodes' returns), `summary.json`, \
         `comparisons.json`, `learning_curve_<task>.png`/`.svg`, `config-<task>-<variant>.toml`{pretrain_files} \
         (the recorded configurations, seed 0 and run paths left out: a later sitting carries a committed seed \
         only when they are its own).\n{keep}"
    );
    commit_results(staged, readme, name, missing.is_empty())
}

/// Stage 1's held-out next-state error at its final round, per pretraining run the chosen variants read: the run
/// directories' `metrics.jsonl`, else the rows an earlier sitting committed in `pretraining.csv` for a pretraining
/// of this configuration. Writes `pretraining.csv` and returns the README's section.
fn pretraining_table(
    spec: &ExperimentSpec,
    args: &ExperimentArgs,
    out: &Path,
    tasks: &[&str],
    variants: &[&str],
    steps: usize,
) -> Result<String> {
    let old = std::fs::read_to_string(args.results.join(&spec.name).join(PRETRAINING_CSV))
        .unwrap_or_default();
    let runs = std::path::absolute(&args.runs)?;
    // (pretraining, body, seed) -> (rounds, 1-step ratio, k-step ratio)
    let mut rows: BTreeMap<(String, String, u64), (usize, f64, f64)> = BTreeMap::new();
    for &task in tasks {
        for &variant in variants {
            let v = spec.variant(variant).expect("selected");
            let Some(name) = &v.pretrain else { continue };
            for seed in 0..spec.planned(args, v) {
                let p = plan(spec, args, &runs, task, variant, seed, steps)?;
                let pre = p.pre.as_ref().expect("a pretraining variant");
                let body = pre.body.to_string();
                let key = (name.clone(), body.clone(), seed);
                if rows.contains_key(&key) {
                    continue;
                }
                let metrics =
                    crate::experiment_pretrain::read_metrics(&pre.dir).unwrap_or_default();
                let row = if metrics.len() == pre.rounds && pre.dir.join("buffer.json").exists() {
                    let m = metrics.last().expect("rounds >= 1");
                    Some((
                        metrics.len(),
                        crate::experiment::committed_precision(
                            m.next_state_error_heldout / m.copy_last_error_heldout,
                        ),
                        crate::experiment::committed_precision(
                            m.next_state_k_heldout / m.copy_last_k_heldout,
                        ),
                    ))
                } else {
                    let (_, _, pt) = committed(spec, args, task, variant, seed);
                    let head = format!("{name},{body},{seed},");
                    old.lines()
                        .find_map(|l| l.strip_prefix(&head))
                        .filter(|_| recorded_pretrain_is(&pt, &pre.want))
                        .and_then(|r| {
                            let f: Vec<&str> = r.split(',').collect();
                            Some((
                                f.first()?.parse().ok()?,
                                f.get(1)?.parse().ok()?,
                                f.get(2)?.parse().ok()?,
                            ))
                        })
                };
                if let Some(r) = row {
                    rows.insert(key, r);
                }
            }
        }
    }
    let mut csv = String::from("pretraining,body,seed,rounds,next_state_ratio,k_step_ratio\n");
    for ((n, b, s), (r, one, k)) in &rows {
        csv.push_str(&format!("{n},{b},{s},{r},{one:.3},{k:.3}\n"));
    }
    std::fs::write(out.join(PRETRAINING_CSV), csv)?;
    let mut md = String::from(
        "## Stage 1: held-out next-state error at the final round, in units of copy-last (IQM [95% CI], seeds)\n\n\
         | pretraining | body | 1 step | k steps open loop | seeds |\n|---|---|---:|---:|---:|\n",
    );
    let mut groups: Vec<(&str, &str)> = rows
        .keys()
        .map(|(n, b, _)| (n.as_str(), b.as_str()))
        .collect();
    groups.dedup();
    for (n, b) in groups {
        let of = |i: usize| -> Vec<f64> {
            rows.iter()
                .filter(|((n2, b2, _), _)| n2 == n && b2 == b)
                .map(|(_, r)| if i == 0 { r.1 } else { r.2 })
                .collect()
        };
        let (one, k) = (Entry::new(b, n, 0, of(0)), Entry::new(b, n, 1, of(1)));
        md.push_str(&format!(
            "| {n} | {b} | {:.3} [{:.3}, {:.3}] | {:.3} [{:.3}, {:.3}] | {} |\n",
            one.iqm, one.ci95[0], one.ci95[1], k.iqm, k.ci95[0], k.ci95[1], one.seeds
        ));
    }
    md.push_str("\nPer run: `pretraining.csv`.\n\n");
    Ok(md)
}

/// The pretraining runs' final held-out errors ([`pretraining_table`]).
const PRETRAINING_CSV: &str = "pretraining.csv";

/// The README's line on what is complete, what is not run yet and what this collect left out.
fn status(
    spec: &ExperimentSpec,
    command: &str,
    tasks: &[&str],
    variants: &[&str],
    missing: &Missing,
) -> String {
    let unbuilt = spec
        .report
        .unbuilt
        .as_ref()
        .map_or(String::new(), |u| format!(" Not built yet: {u}."));
    let left_out: Vec<&str> = spec
        .tasks
        .iter()
        .map(String::as_str)
        .chain(spec.variant_names())
        .filter(|x| !tasks.contains(x) && !variants.contains(x))
        .collect();
    if missing.is_empty() && left_out.is_empty() {
        return format!("Complete for its arms.{unbuilt}");
    }
    let mut s = String::from("**Partial**");
    if !missing.is_empty() {
        s.push_str(&format!(
            ": `{}` without `--collect-only` runs the rest; not run yet: {}",
            command.replace(" --collect-only", ""),
            missing
                .iter()
                .map(|(t, v, list)| format!(
                    "{t} {v} seed{} {}",
                    if list.len() > 1 { "s" } else { "" },
                    list.iter()
                        .map(|x| x.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
                .collect::<Vec<_>>()
                .join("; ")
        ));
    }
    if !left_out.is_empty() {
        s.push_str(&format!(
            "; this collect leaves out (--tasks / --variants): {}",
            left_out.join(", ")
        ));
    }
    format!("{s}.{unbuilt}")
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
name = "x"
tasks = ["walker-run"]
steps = 1000
seeds = 2
pretrain_steps = 8000
eval_at = [1000]
[pretrain.c]
algo = "ppo"
variant = "ppo"
[[variants]]
name = "a"
command = "train"
algo = "sac"
set = { sac = { obs_norm = true }, "finetune.replay_init" = "{pretrain}" }
pretrain = "c"
[report]
plot_title = "t"
intro = "i"
plan = "p"
"#;

    #[test]
    fn every_builtin_spec_parses() {
        for (name, _) in BUILTIN {
            let s = ExperimentSpec::builtin(name).unwrap();
            assert_eq!(s.name, name);
        }
    }

    #[test]
    fn every_committed_spec_file_is_built_in() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/experiments");
        let mut files: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .map(|p| p.file_stem().unwrap().to_string_lossy().to_string())
            .collect();
        files.sort();
        let mut built: Vec<&str> = BUILTIN.iter().map(|b| b.0).collect();
        built.sort();
        assert_eq!(files, built);
    }

    #[test]
    fn typed_overrides_flatten_to_dotted_keys_with_the_pretraining_run_filled_in() {
        let s = ExperimentSpec::parse(MINIMAL, "test").unwrap();
        let got = overrides(&s.variants[0].set, Some("/r/p \"q\""));
        assert_eq!(got.len(), 2);
        assert_eq!(got[1], "sac.obs_norm=true");
        // A path with quotes stays one TOML string, whatever quoting TOML picks for it.
        let (key, value) = got[0].split_once('=').unwrap();
        assert_eq!(key, "finetune.replay_init");
        let back: toml::Table = toml::from_str(&format!("v = {value}")).unwrap();
        assert_eq!(back["v"].as_str(), Some("/r/p \"q\""));
        // Arrays and numbers keep their TOML form.
        let t: toml::Table =
            toml::from_str("\"sac.features\" = [\"state\", \"action\"]\nlr = 3e-4").unwrap();
        assert_eq!(
            overrides(&t, None),
            ["lr=0.0003", r#"sac.features=["state", "action"]"#]
        );
    }

    #[test]
    fn bad_specs_are_named() {
        let bad = |from: &str, to: &str, says: &str| {
            let text = MINIMAL.replacen(from, to, 1);
            let e = format!(
                "{:#}",
                ExperimentSpec::parse(&text, "spec.toml").unwrap_err()
            );
            assert!(
                e.contains(says) && e.contains("spec.toml"),
                "{from} -> {to}: {e}"
            );
        };
        bad("seeds = 2", "seeds = 2\nseedz = 3", "unknown field `seedz`");
        bad(
            "pretrain = \"c\"",
            "pretrain = \"d\"",
            "pretrain \"d\" is not one of",
        );
        bad("pretrain = \"c\"", "", "needs `pretrain`");
        bad(
            "algo = \"sac\"",
            "algo = \"ppo\"",
            "PPO experiments are not spec files yet",
        );
        bad("command = \"train\"", "command = \"finetune\"", "`init`");
        bad("walker-run", "walker-fly", "tasks:");
        bad("algo = \"ppo\"", "algo = \"sgd\"", "pretrain.c");
        bad(
            "plan = \"p\"",
            "plan = \"p\"\ncompare = [[\"a\", \"b\"]]",
            "b is not a variant",
        );
        bad("name = \"a\"", "name = \"a b\"", "names directories");
    }
}
