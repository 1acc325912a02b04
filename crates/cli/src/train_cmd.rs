//! `bsp train --algo ppo --task T`: a PPO run into a run directory (see `bsp_agents::run`).
use anyhow::{Context, Result};
use bsp_agents::RunConfig;
use bsp_agents::run::{Event, RunOptions};
use clap::{Args, ValueEnum};
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Algo {
    Ppo,
}

#[derive(Args)]
pub struct TrainArgs {
    #[arg(long, value_enum, default_value = "ppo")]
    pub algo: Algo,
    /// Task; its preset (configs/ppo/<task>.toml) is the base configuration unless --config is given.
    #[arg(long, default_value = "walker-stand")]
    pub task: String,
    /// A TOML configuration file (replaces the preset).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Overrides, e.g. --set ppo.lr=1e-4 --set seed=3 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Run directory; default runs/ppo-<task>-seed<seed>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub run: RunFlags,
}

/// What `bsp train` and `bsp finetune` share: resuming, checkpointing, logging.
#[derive(Args)]
pub struct RunFlags {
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

/// The recorded configuration of the run in `dir`, for `--resume` (refusing the options that would change it).
fn resumed_config(dir: &std::path::Path, given: &[(&str, bool)]) -> Result<RunConfig> {
    if let Some((flag, _)) = given.iter().find(|(_, set)| *set) {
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
    Ok(RunConfig::parse(&text, &[]).with_context(|| format!("{}", p.display()))?)
}

pub fn run(args: TrainArgs) -> Result<()> {
    let Algo::Ppo = args.algo;
    let opts = args.run.options("train")?;
    if let Some(dir) = &args.run.resume {
        let cfg = resumed_config(
            dir,
            &[
                ("--config", args.config.is_some()),
                ("--set", !args.sets.is_empty()),
                ("--out", args.out.is_some()),
            ],
        )?;
        return train_into(cfg, dir, &opts, args.run.log(), "ppo");
    }
    bsp_pipeline::finetune::refuse_flag_keys(&args.sets, &[("env.task", "--task")])?;
    let mut sets = vec![format!("env.task={:?}", args.task)];
    sets.extend(args.sets.iter().cloned());
    let text = bsp_pipeline::config_text(
        args.config.as_deref(),
        bsp_agents::config::preset(&args.task),
        || {
            format!(
                "no preset for task {:?} (presets: walker-stand, walker-walk, walker-run); pass --config FILE",
                args.task
            )
        },
    )?;
    let cfg = RunConfig::parse(&text, &sets)?;
    let out = args
        .out
        .unwrap_or_else(|| PathBuf::from(format!("runs/ppo-{}-seed{}", cfg.env.task, cfg.seed)));
    train_into(cfg, &out, &opts, args.run.log(), "ppo")
}

#[derive(Args)]
pub struct FinetuneArgs {
    /// Task; its preset (configs/finetune/<task>.toml) is the base configuration unless --config is given.
    #[arg(long, default_value = "walker-stand")]
    pub task: String,
    /// A pretraining run directory (its dpt/ is loaded), or `random` for a fresh backbone.
    #[arg(long, required_unless_present = "resume")]
    pub init: Option<String>,
    /// A TOML configuration file (replaces the preset).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Overrides, e.g. --set finetune.freeze_backbone_updates=5 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Run directory; default runs/finetune-<task>-<pretrained|random>-seed<seed>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub run: RunFlags,
}

pub fn finetune(args: FinetuneArgs) -> Result<()> {
    let opts = args.run.options("finetune")?;
    if let Some(dir) = &args.run.resume {
        let cfg = resumed_config(
            dir,
            &[
                ("--init", args.init.is_some()),
                ("--config", args.config.is_some()),
                ("--set", !args.sets.is_empty()),
                ("--out", args.out.is_some()),
            ],
        )?;
        return train_into(cfg, dir, &opts, args.run.log(), "finetune");
    }
    let init = args
        .init
        .as_deref()
        .expect("clap requires --init without --resume");
    let cfg = bsp_pipeline::finetune::config(&args.task, init, args.config.as_deref(), &args.sets)?;
    let arm = if init == "random" {
        "random"
    } else {
        "pretrained"
    };
    let out = args.out.unwrap_or_else(|| {
        PathBuf::from(format!(
            "runs/finetune-{}-{arm}-seed{}",
            cfg.env.task, cfg.seed
        ))
    });
    train_into(cfg, &out, &opts, args.run.log(), arm)
}

/// Trains `cfg` into `out` with a progress bar (or one line per update with `log`).
fn train_into(
    cfg: RunConfig,
    out: &std::path::Path,
    opts: &RunOptions,
    log: bool,
    label: &str,
) -> Result<()> {
    let total = cfg.total_steps as u64;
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
    bar.set_prefix(format!("{label} {} seed {}", cfg.env.task, cfg.seed));
    let mut last_eval = f64::NAN;
    let start = std::time::Instant::now();
    // The pipeline's train: it loads the backbone when finetune.init names a pretraining run.
    let result = bsp_pipeline::finetune::train(cfg, out, opts, |e| match e {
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
            bar.set_position(s.step as u64);
            let ret = s.episodic_return.map_or("-".into(), |r| format!("{r:.1}"));
            bar.set_message(format!("return {ret} eval {last_eval:.1} sps {:.0}", s.sps));
            if log {
                println!(
                    "update {} step {} return {ret} sps {:.0} kl {:.4} clip {:.3} ev {:.3} log_std {:.3} sat {:.3}",
                    s.update,
                    s.step,
                    s.sps,
                    s.approx_kl,
                    s.clip_fraction,
                    s.explained_variance,
                    s.log_std_mean,
                    s.action_saturation
                );
            }
        }
        Event::Eval(r) => {
            last_eval = r.mean;
            if log {
                println!("eval step {} mean return {:.1}", r.step, r.mean);
            }
        }
    })?;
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
