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
mod collect;

use crate::experiment::{
    ExperimentArgs, bsp_args, complete, finetune_args, recorded_pretrain_is, recorded_sac_is,
    run_phases, sac_job,
};
use crate::experiment_pretrain::{body_run, pretrain_job};
use anyhow::{Context, Result, bail};
use bsp_agents::sac::SacRunConfig;
use bsp_pipeline::pretrain::{Algo, PretrainConfig};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The committed experiments that are spec files: (name, the file's text).
const BUILTIN: [(&str, &str); 2] = [
    (
        "body-reuse",
        include_str!("../../../../configs/experiments/body-reuse.toml"),
    ),
    (
        "playground-walker",
        include_str!("../../../../configs/experiments/playground-walker.toml"),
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
        old.join(format!("config-{task}-{variant}.toml")),
        old.join(format!("config-pretrain-{task}-{variant}.toml")),
    )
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
        && recorded_sac_is(&ft, &p.want)
        && p.pre
            .as_ref()
            .is_none_or(|pre| recorded_pretrain_is(&pt, &pre.want))
}

/// The names `list` picks from `all` (all of them when it is empty), in `all`'s order; an unknown one is an error.
pub(crate) fn selected<'a>(
    list: &'a [String],
    all: &[&'a str],
    what: &str,
) -> Result<Vec<&'a str>> {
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
    collect::collect(spec, args, &runs, &tasks, &variants, steps)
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
