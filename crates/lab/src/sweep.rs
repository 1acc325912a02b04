//! `bsp sweep SPEC.toml` (issue 20): seeds x variants x tasks expanded into `bsp train` / `bsp finetune` runs,
//! run here with a concurrency limit (the default), or as a Slurm job array (`--slurm`; `--dry-run` prints the
//! script), each array task one run (`bsp sweep SPEC --index I`) writing its run directory under the spec's `runs`
//! directory (shared storage on a cluster). Runs are resumable: a finished run is kept, an unfinished one continues
//! from its checkpoint, so a preempted or failed array task is safe to resubmit. `--collect` aggregates whatever has
//! finished into `DIR/NAME/` under the results contract.
//!
//! ```toml
//! name = "sac-vs-ppo"
//! tasks = ["walker-stand", "walker-walk"]
//! seeds = 3                  # seeds 0..3 (or a list: [0, 4, 7])
//! steps = 100000
//! runs = "runs/sweeps"       # run directories: RUNS/NAME/<task>-<variant>-seed<S>
//! jobs = 2                   # runs at once when local
//!
//! [variants.sac-mlp]
//! command = "train"          # train | finetune
//! algo = "sac"               # ppo | sac | ddpg
//! sets = ["sac.threads=1"]
//!
//! [variants.ppo-random]
//! command = "finetune"
//! algo = "ppo"
//! init = "random"            # finetune: a pretraining run directory, or "random"
//!
//! [slurm]                    # optional: the job array's resources
//! time = "04:00:00"
//! cpus_per_task = 1
//! mem = "4G"
//! partition = "cpu"          # optional
//! max_parallel = 16          # optional: --array=0-N%16
//! extra = ["--account=rl"]   # optional: more #SBATCH lines
//! ```
use crate::experiment::read_evals;
use crate::jobs::{Job, run_args_of, run_jobs};
use anyhow::{Context, Result, bail};
use bsp_agents::AnyConfig;
use bsp_results::{Curve, Entry, plot, stage, write_summary};
use clap::Args;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct SweepArgs {
    /// The sweep's specification (TOML; see `bsp_lab::sweep`).
    pub spec: PathBuf,
    /// Runs at once when local (default: the spec's `jobs`, else 2).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Write the Slurm job-array script beside the runs and submit it with `sbatch`.
    #[arg(long)]
    pub slurm: bool,
    /// With --slurm: print the script, submit nothing.
    #[arg(long, requires = "slurm")]
    pub dry_run: bool,
    /// Make the run of this index only (what each array task does); the index list is `--list`.
    #[arg(long, conflicts_with_all = ["slurm", "collect"])]
    pub index: Option<usize>,
    /// Print the runs with their indices.
    #[arg(long, conflicts_with_all = ["slurm", "collect", "index"])]
    pub list: bool,
    /// Write the results of the runs finished so far into DIR/NAME/ (`--results`), marked partial if any is not.
    #[arg(long)]
    pub collect: bool,
    /// Where --collect writes (DIR/NAME).
    #[arg(long, default_value = "runs/results")]
    pub results: PathBuf,
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spec {
    pub name: String,
    pub tasks: Vec<String>,
    pub seeds: Seeds,
    pub steps: usize,
    #[serde(default = "default_runs")]
    pub runs: PathBuf,
    #[serde(default)]
    pub jobs: Option<usize>,
    pub variants: BTreeMap<String, Variant>,
    #[serde(default)]
    pub slurm: Option<Slurm>,
}

fn default_runs() -> PathBuf {
    PathBuf::from("runs/sweeps")
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(untagged)]
pub enum Seeds {
    Count(u64),
    List(Vec<u64>),
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    pub command: String,
    #[serde(default = "default_algo")]
    pub algo: String,
    #[serde(default)]
    pub init: Option<String>,
    #[serde(default)]
    pub sets: Vec<String>,
}

fn default_algo() -> String {
    "ppo".into()
}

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

/// One run of the sweep.
pub struct Run {
    pub task: String,
    pub variant: String,
    pub seed: u64,
    pub dir: PathBuf,
    want: Want,
    /// The fresh command's arguments.
    pub args: Vec<String>,
}

type Want = Box<AnyConfig>;

impl Spec {
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the sweep spec {}", path.display()))?;
        let spec: Spec = toml::from_str(&text)
            .with_context(|| format!("{}: not a sweep spec", path.display()))?;
        spec.validate()
            .with_context(|| format!("{}", path.display()))?;
        Ok(spec)
    }

    fn validate(&self) -> Result<()> {
        anyhow::ensure!(
            !self.name.is_empty()
                && self
                    .name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_'),
            "name {:?}: letters, digits, '-' and '_' only (it names directories)",
            self.name
        );
        anyhow::ensure!(!self.tasks.is_empty(), "tasks: give at least one");
        anyhow::ensure!(!self.variants.is_empty(), "variants: give at least one");
        anyhow::ensure!(self.steps > 0, "steps must be at least 1");
        anyhow::ensure!(!self.seeds().is_empty(), "seeds: give at least one");
        anyhow::ensure!(self.jobs != Some(0), "jobs must be at least 1");
        for (name, v) in &self.variants {
            anyhow::ensure!(
                name.chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.'),
                "variants.{name}: letters, digits, '-', '_' and '.' only (it names directories)"
            );
            match (v.command.as_str(), v.algo.as_str()) {
                ("train", "ppo" | "sac" | "ddpg") | ("finetune", "ppo" | "sac" | "ddpg") => {}
                (c, a) => bail!(
                    "variants.{name}: command {c:?} with algo {a:?}; commands: train, finetune; algos: ppo, sac, ddpg"
                ),
            }
            anyhow::ensure!(
                (v.command == "finetune") == v.init.is_some(),
                "variants.{name}: `init` (a pretraining run or \"random\") is what `finetune` needs and `train` \
                 refuses"
            );
        }
        if let Some(s) = &self.slurm {
            anyhow::ensure!(
                s.cpus_per_task > 0 && s.max_parallel != Some(0),
                "slurm.cpus_per_task and slurm.max_parallel must be at least 1"
            );
        }
        Ok(())
    }

    fn seeds(&self) -> Vec<u64> {
        match &self.seeds {
            Seeds::Count(n) => (0..*n).collect(),
            Seeds::List(v) => v.clone(),
        }
    }

    /// Every run, seed-major (every cell's seed 0 first), so that a sweep cut short leaves whole comparisons.
    pub fn runs(&self) -> Result<Vec<Run>> {
        let root = std::path::absolute(self.runs.join(&self.name))?;
        let mut out = Vec::new();
        for seed in self.seeds() {
            for task in &self.tasks {
                for (name, v) in &self.variants {
                    let dir = root.join(format!("{task}-{name}-seed{seed}"));
                    let mut sets = vec![
                        format!("seed={seed}"),
                        format!("total_steps={}", self.steps),
                    ];
                    sets.extend(v.sets.iter().cloned());
                    let want = resolve(v, task, &sets)
                        .with_context(|| format!("variant {name} on {task} seed {seed}"))?;
                    let mut args: Vec<String> = vec![
                        v.command.clone(),
                        "--algo".into(),
                        v.algo.clone(),
                        "--task".into(),
                        task.clone(),
                    ];
                    if let Some(i) = &v.init {
                        args.extend(["--init".into(), i.clone()]);
                    }
                    args.extend(["--log".into(), "--out".into(), dir.display().to_string()]);
                    for s in sets {
                        args.extend(["--set".into(), s]);
                    }
                    out.push(Run {
                        task: task.clone(),
                        variant: name.clone(),
                        seed,
                        dir,
                        want,
                        args,
                    });
                }
            }
        }
        Ok(out)
    }
}

/// The configuration `bsp train` / `bsp finetune` would resolve for a variant's run.
fn resolve(v: &Variant, task: &str, sets: &[String]) -> Result<Want> {
    let with_task = || {
        let mut all = vec![format!("env.task={task:?}")];
        all.extend(sets.iter().cloned());
        all
    };
    let missing = |kind: &str| format!("no {kind} preset for {task} with algo {}", v.algo);
    Ok(Box::new(match v.command.as_str() {
        "train" => AnyConfig::parse(
            &v.algo,
            bsp_agents::presets::preset(&v.algo, task).with_context(|| missing("train"))?,
            &with_task(),
        )?,
        _ => {
            let init = v.init.as_deref().expect("validated");
            match v.algo.as_str() {
                "ppo" => AnyConfig::Ppo(bsp_pipeline::finetune::config(task, init, None, sets)?),
                "sac" => {
                    AnyConfig::Sac(bsp_pipeline::finetune::sac_config(task, init, None, sets)?)
                }
                _ => AnyConfig::Sac(bsp_pipeline::finetune::ddpg_config(task, init, None, sets)?),
            }
        }
    }))
}

impl Run {
    fn label(&self) -> String {
        format!("{} {} seed {}", self.task, self.variant, self.seed)
    }

    /// The arguments that (continue to) make this run, or None when it is finished.
    fn todo(&self) -> Result<Option<Vec<String>>> {
        let label = self.label();
        run_args_of(
            &self.dir,
            self.want.as_ref(),
            AnyConfig::parse_recorded,
            &label,
            self.args.clone(),
        )
    }
}

pub fn run(args: SweepArgs) -> Result<()> {
    let spec = Spec::read(&args.spec)?;
    let runs = spec.runs()?;
    if args.list {
        for (i, r) in runs.iter().enumerate() {
            println!("{i}\t{}\t{}", r.label(), r.dir.display());
        }
        return Ok(());
    }
    if args.collect {
        return collect(&spec, &runs, &args);
    }
    if let Some(i) = args.index {
        let r = runs.get(i).with_context(|| {
            format!(
                "--index {i}: the sweep has {} runs (0..{})",
                runs.len(),
                runs.len()
            )
        })?;
        let Some(a) = r.todo()? else {
            return Ok(());
        };
        std::fs::create_dir_all(r.dir.parent().expect("a parent"))?;
        let exe = std::env::current_exe()?;
        let status = std::process::Command::new(exe)
            .args(&a)
            .status()
            .with_context(|| format!("cannot start {}", r.label()))?;
        anyhow::ensure!(status.success(), "{} failed ({status})", r.label());
        return Ok(());
    }
    if args.slurm {
        return slurm(&spec, &runs, &args);
    }
    let root = std::path::absolute(spec.runs.join(&spec.name))?;
    std::fs::create_dir_all(&root)?;
    let mut jobs = Vec::new();
    for r in &runs {
        if let Some(a) = r.todo()? {
            jobs.push(Job {
                label: r.label(),
                dir: r.dir.clone(),
                log: crate::experiment::log_beside(&r.dir),
                program: None,
                args: a,
                total: spec.steps as u64,
            });
        }
    }
    let parallel = args.jobs.or(spec.jobs).unwrap_or(2);
    anyhow::ensure!(parallel >= 1, "--jobs must be at least 1");
    run_jobs(&spec.name, "steps", jobs, parallel, |d| {
        crate::experiment::last_step(d) as u64
    })?;
    println!(
        "{}: {} runs finished in {}; `bsp sweep {} --collect` writes the results",
        spec.name,
        runs.len(),
        root.display(),
        args.spec.display()
    );
    Ok(())
}

/// The job-array script: one array task per run index, each `bsp sweep SPEC --index $SLURM_ARRAY_TASK_ID`.
pub fn slurm_script(spec: &Spec, n: usize, spec_path: &Path, bsp: &Path, workdir: &Path) -> String {
    let s = spec.slurm.clone().unwrap_or(Slurm {
        time: "04:00:00".into(),
        cpus_per_task: 1,
        mem: None,
        partition: None,
        max_parallel: None,
        extra: Vec::new(),
    });
    let root = std::path::absolute(spec.runs.join(&spec.name)).unwrap_or_default();
    let mut out = format!(
        "#!/bin/bash\n# bsp sweep {spec}: {n} runs, one per array task (bsp sweep {spec} --list shows them).\n\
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
    if let Some(m) = &s.mem {
        out.push_str(&format!("#SBATCH --mem={m}\n"));
    }
    if let Some(p) = &s.partition {
        out.push_str(&format!("#SBATCH --partition={p}\n"));
    }
    for e in &s.extra {
        out.push_str(&format!("#SBATCH {e}\n"));
    }
    out.push_str(&format!(
        "set -euo pipefail\ncd {}\nexec {} sweep {} --index \"$SLURM_ARRAY_TASK_ID\"\n",
        shell_quote(&workdir.display().to_string()),
        shell_quote(&bsp.display().to_string()),
        shell_quote(&spec_path.display().to_string()),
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

fn slurm(spec: &Spec, runs: &[Run], args: &SweepArgs) -> Result<()> {
    let spec_path = std::path::absolute(&args.spec)?;
    let script = slurm_script(
        spec,
        runs.len(),
        &spec_path,
        &std::env::current_exe()?,
        &std::env::current_dir()?,
    );
    if args.dry_run {
        print!("{script}");
        return Ok(());
    }
    let root = std::path::absolute(spec.runs.join(&spec.name))?;
    std::fs::create_dir_all(&root)?;
    let path = root.join("sweep.sbatch");
    bsp_core::write_atomic(&path, script.as_bytes())?;
    let out = std::process::Command::new("sbatch")
        .arg(&path)
        .output()
        .context("cannot run sbatch: is Slurm installed here (its client commands on PATH)?")?;
    anyhow::ensure!(
        out.status.success(),
        "sbatch {} failed: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    print!("{}", String::from_utf8_lossy(&out.stdout));
    println!(
        "{}: {} array tasks submitted ({}); `bsp sweep {} --collect` aggregates what has finished",
        spec.name,
        runs.len(),
        path.display(),
        args.spec.display()
    );
    Ok(())
}

fn collect(spec: &Spec, runs: &[Run], args: &SweepArgs) -> Result<()> {
    let command = format!(
        "bsp sweep {} --collect --results {}",
        args.spec.display(),
        args.results.display()
    );
    let staged = stage(&args.results.join(&spec.name), &spec.name, &command, false)?;
    let out = staged.dir.clone();
    let mut cells: BTreeMap<(String, String), Vec<Vec<(usize, f64)>>> = BTreeMap::new();
    let mut missing = Vec::new();
    for r in runs {
        if !r.dir.join("final_eval.json").exists() {
            missing.push(r.label());
            continue;
        }
        let ev = read_evals(&r.dir.join("eval.csv"))?;
        let mut csv = String::from("step,eval_return,episode_returns\n");
        for (s, m, eps) in &ev {
            let e: Vec<String> = eps.iter().map(|x| format!("{x:.3}")).collect();
            csv.push_str(&format!("{s},{m:.3},{}\n", e.join(" ")));
        }
        std::fs::write(
            out.join(format!("{}-{}-seed{}.csv", r.task, r.variant, r.seed)),
            csv,
        )?;
        cells
            .entry((r.task.clone(), r.variant.clone()))
            .or_default()
            .push(ev.iter().map(|e| (e.0, e.1)).collect());
    }
    let mut entries = Vec::new();
    let mut table =
        String::from("| task | variant | seeds | final IQM [95% CI] |\n|---|---|---:|---|\n");
    for task in &spec.tasks {
        let mut curves = Vec::new();
        for ((t, v), seeds) in &cells {
            if t != task {
                continue;
            }
            let mut es = Vec::new();
            for (s, _) in &seeds[0] {
                let per: Option<Vec<f64>> = seeds
                    .iter()
                    .map(|c| c.iter().find(|x| x.0 == *s).map(|x| x.1))
                    .collect();
                if let Some(p) = per {
                    es.push(Entry::new(t, v, *s, p));
                }
            }
            if let Some(last) = es.last() {
                table.push_str(&format!(
                    "| {t} | {v} | {} | {:.1} [{:.1}, {:.1}] |\n",
                    last.seeds, last.iqm, last.ci95[0], last.ci95[1]
                ));
            }
            curves.push(Curve::from_entries(v, &es.iter().collect::<Vec<_>>(), true));
            entries.extend(es);
        }
        if !curves.is_empty() {
            plot(
                &out.join(format!("learning_curve_{task}")),
                &format!("{task}: {} (IQM, 95% CI)", spec.name),
                "eval return",
                &curves,
            )?;
        }
    }
    write_summary(&out, &spec.name, &command, &entries)?;
    let status = if missing.is_empty() {
        "Complete.".to_string()
    } else {
        format!(
            "**Partial**: {} of {} runs not finished ({}); run the sweep again (or resubmit its array) to finish \
             them, then collect again.",
            missing.len(),
            runs.len(),
            missing.join("; ")
        )
    };
    let readme = format!(
        "# {name}\n\nA `bsp sweep` of {} tasks x {} variants x {} seeds, {} environment steps per run (spec \
         `{}`, copied beside this file).\n\nCommand: `{command}`\n\n{status}\n\n{table}\nFiles: \
         `<task>-<variant>-seedS.csv`, `summary.json`, `learning_curve_<task>.png`/`.svg`, `sweep.toml`.\n",
        spec.tasks.len(),
        spec.variants.len(),
        spec.seeds().len(),
        spec.steps,
        args.spec.display(),
        name = spec.name,
    );
    std::fs::copy(&args.spec, out.join("sweep.toml"))?;
    let dir = staged.commit(readme)?;
    println!(
        "{}: results in {} ({} of {} runs)",
        spec.name,
        dir.display(),
        runs.len() - missing.len(),
        runs.len()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEC: &str = r#"
name = "t"
tasks = ["walker-stand", "walker-walk"]
seeds = 2
steps = 1000
runs = "/tmp/bsp-sweep-unit"
[variants.sac-mlp]
command = "train"
algo = "sac"
[variants.ppo-random]
command = "finetune"
init = "random"
sets = ["ppo.threads=1"]
[slurm]
time = "01:00:00"
max_parallel = 3
extra = ["--account=rl"]
"#;

    #[test]
    fn a_spec_expands_seed_major_into_runs_and_a_job_array() {
        let spec: Spec = toml::from_str(SPEC).unwrap();
        spec.validate().unwrap();
        let runs = spec.runs().unwrap();
        assert_eq!(runs.len(), 8);
        let labels: Vec<String> = runs.iter().take(4).map(|r| r.label()).collect();
        assert!(labels.iter().all(|l| l.ends_with("seed 0")), "{labels:?}");
        let r = &runs[0];
        assert_eq!(
            r.dir,
            PathBuf::from("/tmp/bsp-sweep-unit/t/walker-stand-ppo-random-seed0")
        );
        assert_eq!(
            &r.args[..7],
            [
                "finetune",
                "--algo",
                "ppo",
                "--task",
                "walker-stand",
                "--init",
                "random"
            ]
        );
        assert!(r.args.contains(&"total_steps=1000".to_string()));
        let s = slurm_script(
            &spec,
            runs.len(),
            Path::new("/w/s.toml"),
            Path::new("/opt/bsp"),
            Path::new("/w"),
        );
        for line in [
            "#SBATCH --array=0-7%3",
            "#SBATCH --time=01:00:00",
            "#SBATCH --account=rl",
            "exec /opt/bsp sweep /w/s.toml --index \"$SLURM_ARRAY_TASK_ID\"",
        ] {
            assert!(s.lines().any(|l| l == line), "{line} missing from\n{s}");
        }
    }

    #[test]
    fn bad_specs_are_refused_by_name() {
        // A line a case: what the spec has | what it gets instead | what the error names (`\n`: a newline).
        let cases = r#"
command = "train" | command = "pretrain" | commands: train, finetune
init = "random"\n |  | init
seeds = 2 | seeds = 0 | seeds
name = "t" | name = "a b" | name
steps = 1000 | steps = 1000\nstep = 3 | step"#;
        for case in cases.lines().skip(1) {
            let c: Vec<String> = case.split(" | ").map(|x| x.replace("\\n", "\n")).collect();
            let (to, key) = (&c[1], &c[2]);
            let text = SPEC.replacen(&c[0], to, 1);
            let e = toml::from_str::<Spec>(&text)
                .map_err(anyhow::Error::from)
                .and_then(|s| s.validate().map(|_| s))
                .unwrap_err();
            assert!(format!("{e:#}").contains(key.as_str()), "{to}: {e:#}");
        }
    }
}
