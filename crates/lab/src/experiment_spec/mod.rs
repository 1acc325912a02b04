//! Experiments as data (issue 41): an experiment is a spec file (issue 20's sweep TOML grown with pretraining
//! dependencies, a variant list of typed overrides, evaluation steps, comparisons and the README's text) run by
//! [`run`] (`bsp sweep` runs the same files as Slurm job arrays), which plans the jobs, carries committed seeds, collects, aggregates and writes the results contract.
//! The committed ones live in `configs/experiments/` and are built into the binary (`bsp experiment NAME`); any
//! other file runs with `bsp experiment --spec FILE`.
//!
//! ```toml
//! name = "body-reuse"
//! help = "..."               # optional: its line in `bsp experiment --help`
//! tasks = ["walker-run", "cheetah-run"]
//! steps = 100000             # environment steps per run
//! seeds = 2                  # seeds per variant unless the variant says
//! task_seeds = { "walker-walk" = 3 }   # optional: seeds per variant on a task, where not `seeds`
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
//! command = "train"          # train | finetune | peer
//! algo = "sac"               # train: ppo | sac | ddpg | tdmpc2; finetune: ppo | sac | ddpg; peer: sb3-sac
//! pretrain = "curiosity"     # optional: the pretraining this variant reads
//! init = "{pretrain}"        # finetune: the backbone, "{pretrain}" or "random"
//! seeds = 5                  # optional
//! tasks = ["walker-run"]     # optional: the spec's tasks it runs on (default all)
//! config = "configs/finetune/{task}.toml"   # optional, train: a file instead of the algo's preset
//! set = { "sac.obs_norm" = true, "finetune.replay_init" = "{pretrain}" }
//! about = "..."              # optional: its line in the README's {variants} list
//! runs_as = "finetune-walker/sac-pretrained"   # optional: another experiment's runs of this configuration
//!
//! [report]
//! compare = [["data", "sac-mlp"]]    # P(x > y) at compare_at (also comparisons.json)
//! plot_title = "reusing stage 1"
//! intro = "..."              # {steps}, {pretrain_steps} and {plan} are filled in
//! plan = "..."               # the seeds per arm, in words
//! unbuilt = "..."            # optional: what the experiment asks for that is not built yet
//! pretraining = "held-out"   # optional: stage 1's table, "held-out", "yardsticks" or "stability"
//! versus = "bsp"             # optional: {versus}, the tables with P(variant > bsp) in a last column
//! pretrain_configs = "per-variant"   # optional: config-pretrain-<variant>.toml (one body)
//! complete = "Complete."     # optional: the status line of complete results
//! readme = "..."             # optional: the README as a template of README_BLOCKS ({command}, {status}, ...)
//! goal = 600.0               # optional: {final} says whether each cell's final IQM reaches it
//! partial_seeds = true       # optional: a seed counts at each evaluation it reached, finished or not
//! anchors = "tdmpc2"         # optional: the TD-MPC2 authors' results of that agent, markers and {anchors}
//! thresholds = { "walker-stand" = [500.0, 900.0] }   # optional: the {thresholds} table's returns
//! backbones = true           # optional: backbones.csv, each pretrained seed's backbone digest
//! plots = [{ name = "normaliser", variants = ["a", "b"], tasks = ["walker-stand"] }]   # optional
//!
//! [slurm]                    # optional: `bsp sweep --slurm`'s job arrays (see `bsp_lab::sweep`)
//! time = "04:00:00"
//! ```
//!
//! Besides the tables at `eval_at` a template may name each cell's (task x variant) `{final}` IQM with its
//! interval and step, `{tail}` (each seed's mean over its last 5 evaluations, IQM over seeds), `{peak}` (the
//! highest IQM over the run and its step) and `{per_seed}` (a table of every seed's return at `eval_at`).
//!
//! `{pretrain}` in a string stands for the variant's pretraining run directory of the same seed.
mod backbones;
mod collect;
mod explorers;
mod logged;
mod peer;
mod plan;
mod pretraining;

pub(crate) use plan::{Planned, Scheduled, plan, prepare, schedule};
use plan::{carried, committed, config_name, pretrain_config_name, probe_path};

use crate::experiment::{ExperimentArgs, run_phases};
use anyhow::{Context, Result, bail};
use bsp_pipeline::pretrain::Algo;
use std::collections::BTreeMap;
use std::path::Path;

/// The committed experiments that are spec files: (name, the text of `configs/experiments/NAME.toml`), in
/// `bsp experiment --help`'s order (each file's `help` is its line there).
pub(crate) const BUILTIN: [(&str, &str); 10] = builtin![
    "pretrain-explorers",
    "ppo-walker-stand",
    "ddpg-divergence",
    "ablations-walker",
    "cheetah-autoconfig",
    "body-reuse",
    "playground-walker",
    "humanoid-stretch",
    "finetune-walker",
    "tdmpc2-walker",
];

/// `[(NAME, the text of configs/experiments/NAME.toml), ...]`.
macro_rules! builtin {
    ($($name:literal),* $(,)?) => {
        [$(($name, include_str!(concat!("../../../../configs/experiments/", $name, ".toml")))),*]
    };
}
use builtin;

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSpec {
    pub name: String,
    /// Its line in `bsp experiment --help` (a committed spec's).
    #[serde(default)]
    pub help: Option<String>,
    /// The tasks (every spec but a pretraining-only one).
    #[serde(default)]
    pub tasks: Vec<String>,
    /// A pretraining-only spec's bodies (every variant `command = "pretrain"`).
    #[serde(default)]
    pub bodies: Vec<String>,
    pub steps: usize,
    pub seeds: u64,
    #[serde(default)]
    pub pretrain_steps: Option<usize>,
    #[serde(default)]
    pub eval_at: Vec<usize>,
    #[serde(default)]
    pub compare_at: Vec<usize>,
    /// Seeds per variant on the tasks named, where they differ from `seeds` (a variant's own `seeds` wins).
    #[serde(default)]
    pub task_seeds: BTreeMap<String, u64>,
    #[serde(default)]
    pub set: toml::Table,
    #[serde(default)]
    pub pretrain: BTreeMap<String, Pretraining>,
    /// The auto-config probe (`bsp probe`) whose preset the `auto_config` pretrainings and variants apply.
    #[serde(default)]
    pub probe: Option<ProbeSpec>,
    pub variants: Vec<Variant>,
    pub report: Report,
    /// `bsp sweep --slurm`: the job arrays' resources.
    #[serde(default)]
    pub slurm: Option<crate::sweep::Slurm>,
    /// The spec file this was read from when its text is not a built-in experiment's (the results' command is then
    /// `bsp experiment --spec FILE`, not `bsp experiment NAME`).
    #[serde(skip)]
    pub file: Option<String>,
}

/// `bsp probe --task TASK --episodes N --seed S`, run once into RUNS/<name>/<task>-probe.toml.
#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeSpec {
    pub task: String,
    pub episodes: usize,
    pub seed: u32,
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pretraining {
    pub algo: String,
    pub variant: String,
    #[serde(default)]
    pub set: toml::Table,
    /// The probe's `[pretrain]` table applied under the overrides (`--auto-config`).
    #[serde(default)]
    pub auto_config: bool,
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
    /// The spec's tasks this variant runs on (default: all of them).
    #[serde(default)]
    pub tasks: Option<Vec<String>>,
    /// A `pretrain` variant: the spec's bodies it runs on (default: all of them).
    #[serde(default)]
    pub bodies: Option<Vec<String>>,
    /// `train`: a configuration file in the repository (`{task}` stands for the task) instead of the algorithm's
    /// preset, passed as `--config`.
    #[serde(default)]
    pub config: Option<String>,
    #[serde(default)]
    pub set: toml::Table,
    /// What the README's `{variants}` list says of the variant.
    #[serde(default)]
    pub about: Option<String>,
    /// `EXPERIMENT/VARIANT`: the variant's runs are that experiment's (RUNS/EXPERIMENT/<task>-VARIANT-seedS,
    /// shared), when the configurations are the same.
    #[serde(default)]
    pub runs_as: Option<String>,
    /// The probe's `[train-sac]` table applied under the overrides (`--auto-config`).
    #[serde(default)]
    pub auto_config: bool,
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Report {
    #[serde(default)]
    pub compare: Vec<[String; 2]>,
    #[serde(default)]
    pub plot_title: String,
    #[serde(default)]
    pub intro: String,
    #[serde(default)]
    pub plan: String,
    #[serde(default)]
    pub unbuilt: Option<String>,
    /// Stage 1's table: `held-out` (the final held-out next-state error per pretraining run, `pretraining.csv`) or
    /// `yardsticks` (spec 6.3's six last-round measures per variant, `pretrain.csv`; one body).
    #[serde(default)]
    pub pretraining: Option<String>,
    /// A variant every other is compared with in the fine-tuning tables' last column (`{versus}`).
    #[serde(default)]
    pub versus: Option<String>,
    /// `per-variant`: the pretraining configurations are recorded as `config-pretrain-<variant>.toml` (one body);
    /// by default `config-pretrain-<task>-<variant>.toml`.
    #[serde(default)]
    pub pretrain_configs: Option<String>,
    /// `saturation`: every run's logged action saturation, Q scale and actor gradient norm (`metrics.csv`, their
    /// plots, the `{logged}` table with each seed's divergence step).
    #[serde(default)]
    pub logged: Option<String>,
    /// The status line of complete results (default "Complete for its arms.").
    #[serde(default)]
    pub complete: Option<String>,
    /// The README as a template of the blocks in [`README_BLOCKS`] (default: intro, command, status, the tables,
    /// the comparisons, stage 1's table, the files).
    #[serde(default)]
    pub readme: Option<String>,
    /// A goal for the final IQM of every cell: the `{final}` block says whether it is met.
    #[serde(default)]
    pub goal: Option<f64>,
    /// A seed counts at every evaluation it has reached (an unfinished run's `eval.csv`, a committed CSV short of
    /// `steps`, either with this cell's configuration), each step's entry over the seeds evaluated there; the
    /// status line lists such seeds as not finished.
    #[serde(default)]
    pub partial_seeds: bool,
    /// `tdmpc2` or `sac`: that agent's per-seed results published by the TD-MPC2 authors
    /// (`anchors/tdmpc2-results/NAME/<task>.csv`), drawn as markers at the steps they were measured, and the
    /// `{anchors}` block (their returns at `steps`, per task).
    #[serde(default)]
    pub anchors: Option<String>,
    /// Return thresholds per task for the `{thresholds}` table: each cell's steps to reach each, per seed and their
    /// median with a 95% bootstrap interval.
    #[serde(default)]
    pub thresholds: BTreeMap<String, Vec<f64>>,
    /// `backbones.csv`: the digest of the backbone each seed of a variant with `pretrain` was fine-tuned from, and
    /// the refusal to carry a committed seed whose pretraining, made again, gives another.
    #[serde(default)]
    pub backbones: bool,
    /// Plots of some variants per task, `NAME_<task>.png/.svg`; one named `learning_curve` chooses the default
    /// plot's variants instead.
    #[serde(default)]
    pub plots: Vec<PlotSpec>,
}

/// One `[[report.plots]]`: the variants drawn, on the tasks named (default all).
#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlotSpec {
    pub name: String,
    pub variants: Vec<String>,
    #[serde(default)]
    pub tasks: Option<Vec<String>>,
}

/// The blocks a `report.readme` template may name, `{block}`.
pub const README_BLOCKS: [&str; 26] = [
    "name",
    "thresholds",
    "anchors",
    "final",
    "tail",
    "peak",
    "per_seed",
    "logged",
    "tables_bare",
    "comparisons_line",
    "probe",
    "intro",
    "command",
    "status",
    "tables",
    "comparisons",
    "pretraining",
    "versus",
    "variants",
    "tasks",
    "seeds",
    "steps",
    "pretrain_steps",
    "evaluated",
    "files",
    "reading",
];

/// The `{word}` placeholders of a template, in order.
fn placeholders(template: &str) -> Vec<&str> {
    let mut out = Vec::new();
    let mut rest = template;
    while let Some(i) = rest.find('{') {
        rest = &rest[i + 1..];
        if let Some(j) = rest.find('}') {
            let w = &rest[..j];
            if !w.is_empty() && w.chars().all(|c| c.is_ascii_lowercase() || c == '_') {
                out.push(w);
            }
        }
    }
    out
}

/// `template` with each `{block}` replaced by its text (one pass: a block's text is not searched again).
fn fill(template: &str, blocks: &BTreeMap<&str, String>) -> String {
    let mut out = String::new();
    let mut rest = template;
    while let Some(i) = rest.find('{') {
        out.push_str(&rest[..i]);
        let after = &rest[i + 1..];
        match after
            .find('}')
            .and_then(|j| blocks.get(&after[..j]).map(|b| (j, b)))
        {
            Some((j, b)) => {
                out.push_str(b);
                rest = &after[j + 1..];
            }
            None => {
                out.push('{');
                rest = after;
            }
        }
    }
    out.push_str(rest);
    out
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
        let mut spec = Self::parse(&text, &path.display().to_string())?;
        let builtin = BUILTIN.iter().any(|&(n, t)| n == spec.name && t == text);
        spec.file = (!builtin).then(|| path.display().to_string());
        Ok(spec)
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
        // What both kinds of spec (fine-tuning, pretraining-only) need.
        anyhow::ensure!(self.steps > 0, "steps must be at least 1");
        anyhow::ensure!(self.seeds > 0, "seeds must be at least 1");
        anyhow::ensure!(!self.variants.is_empty(), "variants: give at least one");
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
        }
        if self.variants.iter().any(|v| v.command == "pretrain") {
            return explorers::validate(self);
        }
        anyhow::ensure!(!self.tasks.is_empty(), "tasks: give at least one");
        anyhow::ensure!(
            self.bodies.is_empty(),
            "bodies: for a spec whose variants all pretrain (`command = \"pretrain\"`)"
        );
        let r = &self.report;
        anyhow::ensure!(
            !r.plot_title.is_empty() && !r.plan.is_empty(),
            "report: give plot_title and plan"
        );
        anyhow::ensure!(
            !r.intro.is_empty() || r.readme.is_some(),
            "report: give intro (or a readme template)"
        );
        for t in &self.tasks {
            t.parse::<bsp_env::TaskId>()
                .map_err(|e| anyhow::anyhow!("tasks: {e}"))?;
        }
        for (t, &n) in &self.task_seeds {
            anyhow::ensure!(
                self.tasks.contains(t) && n > 0,
                "task_seeds: {t} = {n}: a task of the spec's and at least 1 seed"
            );
        }
        anyhow::ensure!(
            !self.eval_at.is_empty(),
            "eval_at: give the steps the table shows"
        );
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
        for v in &self.variants {
            let n = &v.name;
            match (v.command.as_str(), v.algo.as_str()) {
                ("train", "ppo" | "sac" | "ddpg" | "tdmpc2")
                | ("finetune", "ppo" | "sac" | "ddpg")
                | ("peer", "sb3-sac") => {}
                (c, a) => bail!(
                    "variants {n}: command {c:?} with algo {a:?}; `train` takes ppo, sac, ddpg and tdmpc2, \
                     `finetune` ppo, sac and ddpg, `peer` sb3-sac"
                ),
            }
            anyhow::ensure!(
                v.command != "peer"
                    || (v.pretrain.is_none() && v.config.is_none() && !v.auto_config),
                "variants {n}: a `peer` runs from scratch at its own defaults (no pretrain, config or auto_config)"
            );
            for t in v.tasks.iter().flatten() {
                anyhow::ensure!(
                    self.tasks.contains(t),
                    "variants {n}: task {t} is not one of the spec's tasks ({})",
                    self.tasks.join(", ")
                );
            }
            anyhow::ensure!(
                v.config.is_none() || v.command == "train",
                "variants {n}: `config` is for `train` variants (`finetune` starts from its own preset)"
            );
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
            anyhow::ensure!(
                v.bodies.is_none(),
                "variants {n}: `bodies` is for `pretrain` variants (`tasks` chooses a variant's tasks)"
            );
        }
        let r = &self.report;
        anyhow::ensure!(
            matches!(
                r.pretrain_configs.as_deref(),
                None | Some("per-variant" | "per-body")
            ),
            "report.pretrain_configs {:?}: \"per-variant\", \"per-body\" or left out",
            r.pretrain_configs.as_deref().unwrap_or_default()
        );
        anyhow::ensure!(
            matches!(r.logged.as_deref(), None | Some("saturation")),
            "report.logged {:?}: \"saturation\" or left out",
            r.logged.as_deref().unwrap_or_default()
        );
        if matches!(r.pretraining.as_deref(), Some("yardsticks" | "stability"))
            || r.pretrain_configs.as_deref() == Some("per-variant")
        {
            let body = |t: &String| t.parse::<bsp_env::TaskId>().map(|t| t.body().name()).ok();
            anyhow::ensure!(
                self.tasks.iter().all(|t| body(t) == body(&self.tasks[0])),
                "report: `pretraining = \"yardsticks\"` or \"stability\" and `pretrain_configs` need tasks of one body"
            );
        }
        if let Some(v) = &r.versus {
            anyhow::ensure!(
                self.variant(v).is_some(),
                "report.versus: {v} is not a variant"
            );
        }
        if let Some(t) = &r.readme {
            for w in placeholders(t) {
                anyhow::ensure!(
                    README_BLOCKS.contains(&w),
                    "report.readme: no block {{{w}}}; the blocks: {}",
                    README_BLOCKS.join(", ")
                );
            }
        }
        if let Some(p) = &self.probe {
            p.task
                .parse::<bsp_env::TaskId>()
                .map_err(|e| anyhow::anyhow!("probe.task: {e}"))?;
            anyhow::ensure!(p.episodes >= 1, "probe.episodes must be at least 1");
        }
        let auto = self.variants.iter().any(|v| v.auto_config)
            || self.pretrain.values().any(|p| p.auto_config);
        anyhow::ensure!(
            !auto || self.probe.is_some(),
            "auto_config needs a [probe] table (the task, episodes and seed of `bsp probe`)"
        );
        anyhow::ensure!(
            matches!(
                r.pretraining.as_deref(),
                None | Some("held-out" | "yardsticks" | "stability")
            ),
            "report.pretraining {:?}: \"held-out\", \"yardsticks\" or \"stability\"",
            r.pretraining.as_deref().unwrap_or_default()
        );
        for v in &self.variants {
            if let Some(r) = &v.runs_as {
                anyhow::ensure!(
                    r.split_once('/')
                        .is_some_and(|(e, w)| names_ok(e) && names_ok(w) && !w.contains('/')),
                    "variants {}: runs_as {r:?}: EXPERIMENT/VARIANT",
                    v.name
                );
            }
        }
        anyhow::ensure!(
            matches!(r.anchors.as_deref(), None | Some("tdmpc2" | "sac")),
            "report.anchors {:?}: \"tdmpc2\" or \"sac\" (anchors/tdmpc2-results/NAME), or left out",
            r.anchors.as_deref().unwrap_or_default()
        );
        for t in r.thresholds.keys() {
            anyhow::ensure!(
                self.tasks.contains(t),
                "report.thresholds: {t} is not one of the spec's tasks"
            );
        }
        for p in &r.plots {
            anyhow::ensure!(
                names_ok(&p.name),
                "report.plots: name {:?}: letters, digits, '-', '_' and '.' only (it names files)",
                p.name
            );
            for v in &p.variants {
                anyhow::ensure!(
                    self.variant(v).is_some(),
                    "report.plots {}: {v} is not a variant",
                    p.name
                );
            }
        }
        if let Some(s) = &self.slurm {
            anyhow::ensure!(
                s.cpus_per_task > 0 && s.max_parallel != Some(0),
                "slurm.cpus_per_task and slurm.max_parallel must be at least 1"
            );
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

    /// Whether every variant pretrains (and nothing fine-tunes).
    pub(crate) fn is_pretraining(&self) -> bool {
        self.variants.iter().all(|v| v.command == "pretrain")
    }

    fn variant(&self, name: &str) -> Option<&Variant> {
        self.variants.iter().find(|v| v.name == name)
    }

    /// Seeds planned for `variant` on `task`: none where it does not run, else `--seeds` for every arm when given,
    /// else the variant's, else the task's (`task_seeds`), else the spec's.
    fn planned(&self, args: &ExperimentArgs, variant: &Variant, task: &str) -> u64 {
        if variant
            .tasks
            .as_ref()
            .is_some_and(|ts| !ts.iter().any(|t| t == task))
        {
            return 0;
        }
        args.seeds.unwrap_or(
            variant
                .seeds
                .or(self.task_seeds.get(task).copied())
                .unwrap_or(self.seeds),
        )
    }

    fn variant_names(&self) -> Vec<&str> {
        self.variants.iter().map(|v| v.name.as_str()).collect()
    }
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
    if spec.is_pretraining() {
        return explorers::run(args, spec);
    }
    let (runs, steps) = prepare(args, spec)?;
    if !args.collect_only {
        let (mut phase1, mut phase2) = (Vec::new(), Vec::new());
        let mut pretraining = std::collections::BTreeSet::new();
        for s in schedule(spec, args, &runs, steps)? {
            if s.settled(spec, args, steps) {
                continue;
            }
            if let Some((_, dir)) = s.pretraining()
                && pretraining.insert(dir.to_path_buf())
            {
                phase1.extend(s.pretraining_job()?);
            }
            phase2.extend(s.job(steps)?);
        }
        backbones::check(spec, args, &runs, steps)?;
        run_phases(&spec.name, phase1, phase2, args.jobs)?;
    }
    // The results are the whole experiment's whatever this sitting ran (--tasks, --variants and --sitting-seeds
    // choose runs, not results): the other cells' seeds come from their run directories or the committed results.
    collect::collect(spec, args, &runs, steps)
}

#[cfg(test)]
mod tests;
