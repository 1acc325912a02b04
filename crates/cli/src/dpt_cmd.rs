//! `bsp dpt train`: the DPT trained by masked reconstruction on recorded trajectories.
use anyhow::Result;
use bsp_nn::TrainConfig;
use bsp_nn::run::Event;
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum DptCommand {
    /// Train on a directory written by `bsp env record`; reports held-out next-state error against the
    /// copy-last-state baseline.
    Train {
        /// Recorded trajectories (`bsp env record --out DIR`).
        #[arg(long)]
        data: PathBuf,
        /// Run directory (config.toml, metrics.jsonl, checkpoints/final/{model.safetensors, model.json,
        /// normalizer.json}); default runs/dpt-<data dir name>-seed<seed>.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Gradient updates (train.steps).
        #[arg(long)]
        steps: Option<usize>,
        /// Windows per update (train.batch).
        #[arg(long)]
        batch: Option<usize>,
        /// Updates between held-out evaluations (train.eval_every).
        #[arg(long)]
        eval_every: Option<usize>,
        /// Learning rate (train.lr).
        #[arg(long)]
        lr: Option<f64>,
        /// Weight of the next-state query's error (train.next_state_weight).
        #[arg(long)]
        next_state_weight: Option<f64>,
        /// The engine that trains (train.engine): host (hand-written, default) or burn (burn autodiff, the
        /// reference).
        #[arg(long, value_parser = ["host", "burn"])]
        engine: Option<String>,
        /// Host engine worker threads (train.threads; results depend on it, default 2).
        #[arg(long)]
        threads: Option<usize>,
        /// The next-state query predicts the change from the newest state (model.next_state_residual).
        #[arg(long)]
        residual: bool,
        /// Learning-rate schedule (train.lr_schedule): constant, or cosine to --lr-final after --warmup updates.
        #[arg(long, value_parser = ["constant", "cosine"])]
        lr_schedule: Option<String>,
        #[arg(long)]
        lr_final: Option<f64>,
        #[arg(long)]
        warmup: Option<usize>,
        /// Train the next-state query on the masked windows (train.query_masked; the behaviour before issue 15).
        #[arg(long)]
        query_masked: bool,
    },
    /// How well a DPT checkpoint knows a body: next-state error 1 step and k steps ahead open loop beside
    /// copy-last, on trajectories `bsp env record` wrote, in units of that data's per-dimension std.
    Eval {
        /// A checkpoint directory (model.json, model.safetensors, normalizer.json), a `bsp dpt train` run or a
        /// `bsp pretrain` run (its newest checkpoint).
        #[arg(long)]
        model: PathBuf,
        /// Recorded trajectories (`bsp env record --out DIR`) of the model's body.
        #[arg(long)]
        data: PathBuf,
        /// Windows evaluated (lengths drawn as in training).
        #[arg(long, default_value_t = 1024)]
        windows: usize,
        /// Steps of the open-loop prediction.
        #[arg(long, default_value_t = 10)]
        k: usize,
        #[command(flatten)]
        read: ReadFlags,
    },
    /// Linear probes (closed-form ridge, held-out episodes) from each DPT output a stage-2 agent could read, and
    /// from the normalised observation, to the next-state change, every task of the body's reward and (with
    /// --returns) the episodes' discounted return: held-out R² per feature and target. `bsp experiment
    /// linear-probes` runs it over backbone seeds and writes results/linear-probes.
    LinearProbe {
        /// A pretraining run (`bsp pretrain`; its dpt/ and normaliser).
        #[arg(long)]
        backbone: PathBuf,
        /// Probe a random-init backbone of the same architecture instead (weights from this seed), reading
        /// through --backbone's normaliser.
        #[arg(long)]
        random_seed: Option<u64>,
        /// Recorded episodes of the backbone's body (`bsp env record`, with reward inputs).
        #[arg(long)]
        data: PathBuf,
        /// Steps of history per window (SAC's DPT actor: actor.history = 16).
        #[arg(long, default_value_t = 16)]
        horizon: usize,
        /// Also probe the discounted return of the episodes' own task (for a trained policy's episodes).
        #[arg(long)]
        returns: bool,
        #[arg(long, default_value_t = 0.99)]
        gamma: f64,
        #[command(flatten)]
        read: ReadFlags,
    },
}

/// What `dpt eval` and `dpt linear-probe` share.
#[derive(Args)]
pub struct ReadFlags {
    /// Seed of what is drawn: `eval`'s windows, `linear-probe`'s episode split.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Host engine worker threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Print the result (`eval`'s report, `linear-probe`'s scores) as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: DptCommand) -> Result<()> {
    if let DptCommand::LinearProbe {
        backbone,
        random_seed,
        data,
        horizon,
        returns,
        gamma,
        read: ReadFlags {
            seed,
            threads,
            json,
        },
    } = cmd
    {
        use bsp_pipeline::linear_probe::{Backbone, probes, table};
        anyhow::ensure!(horizon >= 1, "--horizon must be at least 1");
        anyhow::ensure!(
            gamma > 0.0 && gamma < 1.0,
            "--gamma must be in (0, 1), got {gamma}"
        );
        let mut b = Backbone::pretrained(&backbone)?;
        if let Some(s) = random_seed {
            b = Backbone::random_like(&b, s)?;
        }
        let d = bsp_data::Dataset::load(&data)?;
        let tab = table(&b, &d, horizon, threads)?;
        let scores = probes(&tab, &d, gamma, returns, seed)?;
        if json {
            println!("{}", serde_json::to_string_pretty(&scores)?);
        } else {
            println!(
                "{:<20} {:<22} {:>8} {:>8}",
                "feature", "target", "R2", "lambda"
            );
            for s in &scores {
                println!(
                    "{:<20} {:<22} {:>8.4} {:>8.0e}",
                    s.feature, s.target, s.r2, s.lambda
                );
            }
        }
        return Ok(());
    }
    if let DptCommand::Eval {
        model,
        data,
        windows,
        k,
        read: ReadFlags {
            seed,
            threads,
            json,
        },
    } = cmd
    {
        let r = bsp_nn::heldout::evaluate_checkpoint(&model, &data, windows, k, seed, threads)?;
        if json {
            println!("{}", serde_json::to_string_pretty(&r)?);
        } else {
            let e = &r.errors;
            println!(
                "{} on {} ({} windows; errors summed over dimensions in units of the data's std):",
                r.model, r.data, e.windows
            );
            println!(
                "  1 step:  {:.4} vs copy-last {:.4} ({:.3}x)",
                e.next_state, e.copy_last, r.ratio
            );
            println!(
                "  {k} steps open loop ({} windows): {:.4} vs copy-last {:.4} ({:.3}x)",
                e.k_windows,
                e.k_step.last().copied().unwrap_or(f64::NAN),
                e.k_copy_last.last().copied().unwrap_or(f64::NAN),
                r.k_ratio
            );
        }
        return Ok(());
    }
    let DptCommand::Train {
        data,
        out,
        seed,
        steps,
        batch,
        eval_every,
        lr,
        next_state_weight,
        engine,
        threads,
        residual,
        lr_schedule,
        lr_final,
        warmup,
        query_masked,
    } = cmd
    else {
        unreachable!("eval handled above")
    };
    let mut cfg = TrainConfig::default();
    cfg.steps = steps.unwrap_or(cfg.steps);
    cfg.batch = batch.unwrap_or(cfg.batch);
    cfg.eval_every = eval_every.unwrap_or(cfg.eval_every);
    cfg.lr = lr.unwrap_or(cfg.lr);
    cfg.next_state_weight = next_state_weight.unwrap_or(cfg.next_state_weight);
    cfg.threads = threads.unwrap_or(cfg.threads);
    cfg.lr_final = lr_final.unwrap_or(cfg.lr_final);
    cfg.warmup = warmup.unwrap_or(cfg.warmup);
    cfg.query_masked = query_masked;
    if let Some(s) = lr_schedule {
        cfg.lr_schedule = if s == "cosine" {
            bsp_nn::LrSchedule::Cosine
        } else {
            bsp_nn::LrSchedule::Constant
        };
    }
    match engine.as_deref() {
        Some("burn") => cfg.engine = bsp_nn::Engine::Burn,
        Some(_) => cfg.engine = bsp_nn::Engine::Host,
        None => {}
    }
    let name = data
        .file_name()
        .map_or("data".into(), |n| n.to_string_lossy().into_owned());
    let out = out.unwrap_or_else(|| PathBuf::from(format!("runs/dpt-{name}-seed{seed}")));
    let bar = indicatif::ProgressBar::new(cfg.steps as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "training {bar:40} {pos}/{len} updates (eta {eta}) {msg}",
        )
        .expect("valid template"),
    );
    let start = std::time::Instant::now();
    let done = bsp_nn::run::train(&data, cfg, residual, seed, &out, |e| match e {
        Event::Start {
            episodes,
            before,
            copy_last,
        } => println!(
            "{episodes} episodes; held-out next-state error before training {before:.4}, copy-last-state baseline {copy_last:.4}"
        ),
        Event::Eval(e) => {
            bar.set_position(e.step as u64);
            bar.set_message(format!(
                "held-out {:.4} (copy-last {:.4})",
                e.heldout_next_state_error, e.copy_last_error
            ));
        }
    })?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let last = &done.last;
    println!(
        "after {} updates ({:.0} s, {:.1} updates/s): held-out next-state error {:.4} vs copy-last-state {:.4} ({:.1}% of it); \
         metrics in {}, checkpoint in {}",
        last.step,
        secs,
        last.step as f64 / secs,
        last.heldout_next_state_error,
        last.copy_last_error,
        100.0 * last.heldout_next_state_error / last.copy_last_error,
        done.metrics.display(),
        done.checkpoint.display()
    );
    Ok(())
}
