//! `bsp train --algo ppo|sac|tdmpc2 --task T`: a PPO, SAC or TD-MPC2 run into a run directory (see
//! `bsp_agents::run`);
//! `bsp finetune --algo ppo|sac`: the same with a DPT actor from a pretraining run or random init.
use anyhow::{Context, Result};
use bsp_agents::run::{Event, RunOptions};
use clap::{Args, ValueEnum};
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Algo {
    Ppo,
    Sac,
    /// DDPG (spec 5.2's fine-tuning algorithm; Stable-Baselines3's DDPG), in the SAC module's off-policy loop.
    Ddpg,
    /// TD-MPC2 from scratch (`bsp train` only).
    Tdmpc2,
}

/// A resolved configuration of any algorithm (`bsp_agents::AnyConfig`).
pub use bsp_agents::AnyConfig as Cfg;

#[derive(Args)]
pub struct TrainArgs {
    #[arg(long, value_enum, default_value = "ppo")]
    pub algo: Algo,
    /// Task (default walker-stand, or with --config the file's own `env.task`); its preset (configs/ppo/<task>.toml,
    /// configs/sac/<task>.toml, configs/tdmpc2/<task>.toml) is the base configuration unless --config is given.
    #[arg(long)]
    pub task: Option<String>,
    #[command(flatten)]
    pub cfg: ConfigFlags,
    #[command(flatten)]
    pub run: RunFlags,
}

/// Where a run's configuration comes from, shared by `bsp pretrain`, `bsp train` and `bsp finetune`: the preset
/// (or --config), then an auto-config preset, then --set.
#[derive(Args)]
pub struct ConfigFlags {
    /// A TOML configuration file (replaces the preset).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Overrides of the configuration's keys, e.g. --set seed=3 --set ppo.lr=1e-4 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// A preset `bsp probe --out` wrote: its section for this command ([pretrain], [train-ppo] or [train-sac]),
    /// applied before --set.
    #[arg(long, value_name = "FILE")]
    pub auto_config: Option<PathBuf>,
}

/// What `bsp train` and `bsp finetune` share: the run directory, resuming, checkpointing, logging.
#[derive(Args)]
pub struct RunFlags {
    /// Run directory; default runs/<algo>-<task>-seed<seed> (`bsp finetune`:
    /// runs/finetune-<task>-<pretrained|random>-seed<seed>, with SAC runs/finetune-sac-...).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in this directory from its newest checkpoint, with its own config.toml (task, --config,
    /// --set and --out are refused beside it).
    #[arg(long, value_name = "RUN_DIR")]
    pub resume: Option<PathBuf>,
    /// Wall seconds between checkpoints (0: after every update); SIGINT/SIGTERM also write one and stop.
    #[arg(long, value_name = "SECONDS", default_value_t = 300.0)]
    pub checkpoint_every: f64,
    /// Print one line per update instead of a progress bar (the default when stderr is not a terminal).
    #[arg(long)]
    pub log: bool,
}

impl RunFlags {
    fn options(&self, kind: &'static str) -> Result<RunOptions> {
        if !(self.checkpoint_every.is_finite() && self.checkpoint_every >= 0.0) {
            anyhow::bail!(
                "--checkpoint-every {}: give a number of seconds >= 0",
                self.checkpoint_every
            );
        }
        Ok(RunOptions {
            kind,
            resume: self.resume.is_some(),
            checkpoint_every: self.checkpoint_every,
            ..RunOptions::default()
        })
    }

    fn log(&self) -> bool {
        crate::line_log(self.log)
    }
}

/// The recorded configuration of the run in `dir`, for `--resume` (refusing the options that would change it: the
/// configuration's flags, --out and the command's `more`).
fn resumed_config(
    dir: &std::path::Path,
    cfg: &ConfigFlags,
    out: &Option<PathBuf>,
    more: &[(&str, bool)],
) -> Result<Cfg> {
    let given = [
        ("--config", cfg.config.is_some()),
        ("--set", !cfg.sets.is_empty()),
        ("--auto-config", cfg.auto_config.is_some()),
        ("--out", out.is_some()),
    ];
    if let Some((flag, _)) = more.iter().chain(&given).find(|(_, set)| *set) {
        anyhow::bail!(
            "--resume continues a run with its own config.toml; {flag} cannot be given beside it"
        );
    }
    let p = dir.join("config.toml");
    let text = std::fs::read_to_string(&p).with_context(|| {
        format!(
            "{}: cannot read the run's config.toml; is {} a bsp train/finetune run directory?",
            p.display(),
            dir.display()
        )
    })?;
    Cfg::parse_recorded(&text).with_context(|| format!("{}", p.display()))
}

pub fn run(args: TrainArgs) -> Result<()> {
    let opts = args.run.options("train")?;
    if let Some(dir) = &args.run.resume {
        let cfg = resumed_config(
            dir,
            &args.cfg,
            &args.run.out,
            &[("--task", args.task.is_some())],
        )?;
        let label = cfg.algo();
        return train_into(cfg, dir, &opts, args.run.log(), label);
    }
    bsp_pipeline::finetune::refuse_flag_keys(&args.cfg.sets, &[("env.task", "--task")])?;
    let task = task_or_config(args.task.as_deref(), args.cfg.config.as_deref())?;
    let mut sets = vec![format!("env.task={task:?}")];
    sets.extend(auto_config_sets(
        args.cfg.auto_config.as_deref(),
        args.algo,
        &args.cfg.sets,
    )?);
    let label = match args.algo {
        Algo::Ppo => "ppo",
        Algo::Sac => "sac",
        Algo::Ddpg => "ddpg",
        Algo::Tdmpc2 => "tdmpc2",
    };
    let preset_of = |t: &str| bsp_agents::presets::preset(label, t);
    let text = bsp_pipeline::config_text(args.cfg.config.as_deref(), preset_of(&task), || {
        format!(
            "no {label} preset for task {task:?} (presets: {}); pass --config FILE",
            bsp_pipeline::tasks_with(preset_of)
        )
    })?;
    let cfg = Cfg::parse(label, &text, &sets)?;
    matching_algo(&cfg, args.algo)?;
    let out = args.run.out.clone().unwrap_or_else(|| {
        PathBuf::from(format!("runs/{label}-{}-seed{}", cfg.task(), cfg.seed()))
    });
    train_into(cfg, &out, &opts, args.run.log(), label)
}

/// The task of `bsp train` / `bsp finetune`: `--task` when given; else, with `--config FILE`, the file's own
/// `env.task` (a run of the configuration it names, not of the default task); else walker-stand.
fn task_or_config(task: Option<&str>, config: Option<&std::path::Path>) -> Result<String> {
    if let Some(t) = task {
        // An unknown task is named as such, with the list of tasks (not as a missing preset).
        t.parse::<bsp_env::TaskId>()?;
        return Ok(t.to_string());
    }
    let Some(path) = config else {
        return Ok("walker-stand".into());
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the configuration file {}", path.display()))?;
    let table: toml::Table = text
        .parse()
        .with_context(|| format!("{} is not valid TOML", path.display()))?;
    Ok(table
        .get("env")
        .and_then(|e| e.get("task"))
        .and_then(|t| t.as_str())
        .unwrap_or("walker-stand")
        .to_string())
}

/// Refuses an off-policy configuration whose `algo` is not the `--algo` given (a `--config` file of the other one).
fn matching_algo(cfg: &Cfg, algo: Algo) -> Result<()> {
    if let Cfg::Sac(c) = cfg
        && c.is_ddpg() != matches!(algo, Algo::Ddpg)
    {
        anyhow::bail!(
            "--algo {} but the configuration says algo = {:?}: give the matching --algo",
            if c.is_ddpg() { "sac" } else { "ddpg" },
            if c.is_ddpg() { "ddpg" } else { "sac" }
        );
    }
    Ok(())
}

/// `sets` with `--auto-config FILE`'s settings for `algo` in front (the preset's `[train-ppo]` or `[train-sac]`
/// table; nothing without the flag).
fn auto_config_sets(
    file: Option<&std::path::Path>,
    algo: Algo,
    sets: &[String],
) -> Result<Vec<String>> {
    if file.is_none() {
        return Ok(sets.to_vec());
    }
    let table = match algo {
        Algo::Ppo => "train-ppo",
        Algo::Sac => "train-sac",
        Algo::Ddpg => anyhow::bail!(
            "--auto-config: the probe derives no DDPG settings (its rules cover PPO, SAC and pretraining)"
        ),
        Algo::Tdmpc2 => anyhow::bail!(
            "--auto-config: the probe derives no TD-MPC2 settings (its rules cover PPO, SAC and pretraining)"
        ),
    };
    Ok(bsp_pipeline::autoconfig::with_auto_config(
        file, table, sets,
    )?)
}

#[derive(Args)]
pub struct FinetuneArgs {
    /// The fine-tuning algorithm: PPO (preset configs/finetune/<task>.toml), SAC (configs/finetune/sac/<task>.toml)
    /// or DDPG (configs/finetune/ddpg/<task>.toml).
    #[arg(long, value_enum, default_value = "ppo")]
    pub algo: Algo,
    /// Task (default walker-stand, or with --config the file's own `env.task`); its preset is the base
    /// configuration unless --config is given.
    #[arg(long)]
    pub task: Option<String>,
    /// A pretraining run directory (its dpt/ is loaded), or `random` for a fresh backbone.
    #[arg(long, required_unless_present = "resume")]
    pub init: Option<String>,
    #[command(flatten)]
    pub cfg: ConfigFlags,
    #[command(flatten)]
    pub run: RunFlags,
}

pub fn finetune(args: FinetuneArgs) -> Result<()> {
    let opts = args.run.options("finetune")?;
    if let Some(dir) = &args.run.resume {
        let more = [
            ("--task", args.task.is_some()),
            ("--init", args.init.is_some()),
        ];
        let cfg = resumed_config(dir, &args.cfg, &args.run.out, &more)?;
        return train_into(cfg, dir, &opts, args.run.log(), "finetune");
    }
    let init = args
        .init
        .as_deref()
        .expect("clap requires --init without --resume");
    bsp_pipeline::finetune::check_init(init)?;
    let all = auto_config_sets(args.cfg.auto_config.as_deref(), args.algo, &args.cfg.sets)?;
    let task = task_or_config(args.task.as_deref(), args.cfg.config.as_deref())?;
    let (task, config, sets) = (&task, args.cfg.config.as_deref(), &all);
    let (cfg, algo) = match args.algo {
        Algo::Ppo => (
            Cfg::Ppo(bsp_pipeline::finetune::config(task, init, config, sets)?),
            "",
        ),
        Algo::Sac => (
            Cfg::Sac(bsp_pipeline::finetune::sac_config(
                task, init, config, sets,
            )?),
            "sac-",
        ),
        Algo::Ddpg => (
            Cfg::Sac(bsp_pipeline::finetune::ddpg_config(
                task, init, config, sets,
            )?),
            "ddpg-",
        ),
        Algo::Tdmpc2 => anyhow::bail!(
            "--algo tdmpc2 trains from scratch: use `bsp train --algo tdmpc2` (fine-tuning takes ppo, sac or ddpg)"
        ),
    };
    matching_algo(&cfg, args.algo)?;
    let arm = if init == "random" {
        "random"
    } else {
        "pretrained"
    };
    let out = args.run.out.clone().unwrap_or_else(|| {
        PathBuf::from(format!(
            "runs/finetune-{algo}{}-{arm}-seed{}",
            cfg.task(),
            cfg.seed()
        ))
    });
    train_into(cfg, &out, &opts, args.run.log(), arm)
}

/// Trains `cfg` into `out` with a progress bar (or one line per update with `log`).
fn train_into(
    cfg: Cfg,
    out: &std::path::Path,
    opts: &RunOptions,
    log: bool,
    label: &str,
) -> Result<()> {
    let total = cfg.total_steps() as u64;
    let bar = if log {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(total).with_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} {bar:30} {pos}/{len} steps (eta {eta}) {msg}",
            )
            .expect("valid template"),
        )
    };
    bar.set_prefix(format!("{label} {} seed {}", cfg.task(), cfg.seed()));
    let mut last_eval = f64::NAN;
    let start = std::time::Instant::now();
    // The pipeline's train: it loads the backbone when finetune.init names a pretraining run.
    let on_event = |e: Event| match e {
        Event::Start { step, note } => {
            bar.set_position(step as u64);
            if let Some(n) = note {
                eprintln!("{}: {n}", out.display());
            }
            if step > 0 {
                eprintln!("{}: resuming at step {step}", out.display());
            }
        }
        Event::Checkpoint { step } => {
            if log {
                println!("checkpoint at step {step}");
            }
        }
        Event::Update(s) => {
            bar.set_position(s.step() as u64);
            let ret = s
                .episodic_return()
                .map_or("-".into(), |r| format!("{r:.1}"));
            bar.set_message(format!(
                "return {ret} eval {last_eval:.1} sps {:.0}",
                s.sps()
            ));
            if log {
                println!("{}", s.line());
            }
        }
        Event::Eval(r) => {
            last_eval = r.mean;
            if log {
                println!("eval step {} mean return {:.1}", r.step, r.mean);
            }
        }
    };
    let result = match cfg {
        Cfg::Ppo(c) => bsp_pipeline::finetune::train(c, out, opts, on_event)?,
        Cfg::Sac(c) => bsp_pipeline::finetune::train_sac(c, out, opts, on_event)?,
        Cfg::Tdmpc2(c) => bsp_agents::run::train_tdmpc2(c, out, opts, on_event)?,
    };
    bar.finish_and_clear();
    println!(
        "final eval at {} steps: mean return {:.1} over {} episodes ({:.0} s); run directory {}",
        result.step,
        result.mean,
        result.returns.len(),
        start.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}
