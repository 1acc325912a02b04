//! `bsp pretrain --body walker --algo ppo`: stage 1, curiosity pretraining of the DPT (see `bsp_pipeline::pretrain`).
use anyhow::{Context, Result};
use bsp_pipeline::pretrain::{Event, PretrainConfig, resolve};
use clap::{Args, ValueEnum};
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Algo {
    Ppo,
    Ddpg,
    /// Uniform random actions and no agent: the control curiosity has to beat.
    Random,
}

#[derive(Args)]
pub struct PretrainArgs {
    /// Body whose tasks are cycled (default walker); its preset (configs/pretrain/<body>.toml) is the base unless
    /// --config is given.
    #[arg(long)]
    pub body: Option<String>,
    /// The explorer (default ppo).
    #[arg(long, value_enum)]
    pub algo: Option<Algo>,
    #[command(flatten)]
    pub cfg: crate::train_cmd::ConfigFlags,
    /// Run directory; default runs/pretrain-<body>-<algo>-seed<seed>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in this directory from its last checkpoint (its own config; other options ignored).
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["body", "algo", "config", "sets", "auto_config", "out"])]
    pub resume: Option<PathBuf>,
    /// Print one line per round instead of a progress bar (the default when stderr is not a terminal).
    #[arg(long)]
    pub log: bool,
}

impl From<Algo> for bsp_pipeline::pretrain::Algo {
    fn from(a: Algo) -> Self {
        match a {
            Algo::Ppo => Self::Ppo,
            Algo::Ddpg => Self::Ddpg,
            Algo::Random => Self::Random,
        }
    }
}

pub fn run(args: PretrainArgs) -> Result<()> {
    let (cfg, out, resume) = match &args.resume {
        Some(dir) => (None, dir.clone(), true),
        None => {
            let sets = bsp_pipeline::autoconfig::with_auto_config(
                args.cfg.auto_config.as_deref(),
                "pretrain",
                &args.cfg.sets,
            )?;
            let cfg = resolve(
                args.body.as_deref().unwrap_or("walker"),
                args.algo.unwrap_or(Algo::Ppo).into(),
                args.cfg.config.as_deref(),
                &sets,
            )?;
            let out = args.out.clone().unwrap_or_else(|| {
                PathBuf::from(format!(
                    "runs/pretrain-{}-{}-seed{}",
                    cfg.env.task,
                    cfg.algo.name(),
                    cfg.seed
                ))
            });
            (Some(cfg), out, false)
        }
    };
    let (rounds, label) = match &cfg {
        Some(c) => (
            c.rounds,
            format!("pretrain {} {} seed {}", c.env.task, c.algo.name(), c.seed),
        ),
        None => {
            bsp_core::rundir::check_ours(&out, "pretrain")?;
            let text = std::fs::read_to_string(out.join("config.toml"))
                .with_context(|| format!("{} is not a pretraining run directory", out.display()))?;
            let c = PretrainConfig::parse(&text, &[])?;
            (
                c.rounds,
                format!(
                    "pretrain {} {} seed {} (resumed)",
                    c.env.task,
                    c.algo.name(),
                    c.seed
                ),
            )
        }
    };
    let log = crate::line_log(args.log);
    let bar = if log {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(rounds as u64).with_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} {bar:30} round {pos}/{len} (eta {eta}) {msg}",
            )
            .expect("valid template"),
        )
    };
    bar.set_prefix(label);
    let start = std::time::Instant::now();
    let dpt = bsp_pipeline::pretrain::run(cfg, &out, resume, |e| match e {
        Event::Start { round, note } => {
            bar.set_position(round as u64);
            if let Some(n) = note {
                eprintln!("{}: {n}", out.display());
            }
            if log && round > 0 {
                println!("resuming after round {round}");
            }
        }
        Event::Round(m) => {
            bar.set_position(m.round as u64);
            let msg = format!(
                "steps {} dpt loss {:.3} held-out next-state {:.2} (copy-last {:.2}) intrinsic {:.2} sat {:.3}",
                m.step,
                m.dpt_loss_train,
                m.next_state_error_heldout,
                m.copy_last_error_heldout,
                m.intrinsic_mean,
                m.action_saturation
            );
            if log {
                println!("round {} {msg} ({:.0} s)", m.round, m.seconds.total);
            }
            bar.set_message(msg);
        }
    })?;
    bar.finish_and_clear();
    println!(
        "pretraining done ({:.0} s); DPT and normaliser in {}; metrics in {}",
        start.elapsed().as_secs_f64(),
        dpt.display(),
        out.join("metrics.jsonl").display()
    );
    Ok(())
}
