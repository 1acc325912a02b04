//! `bsp dpt train`: the DPT trained by masked reconstruction on recorded trajectories.
use anyhow::{Context, Result};
use bsp_data::Dataset;
use bsp_nn::{DptConfig, TrainConfig, Trainer};
use burn::tensor::Device;
use clap::Subcommand;
use std::io::Write;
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
    },
}

#[derive(serde::Serialize)]
struct Resolved<'a> {
    seed: u64,
    data: String,
    model: &'a DptConfig,
    train: &'a TrainConfig,
}

pub fn run(cmd: DptCommand) -> Result<()> {
    let DptCommand::Train {
        data,
        out,
        seed,
        steps,
        batch,
        eval_every,
        lr,
        next_state_weight,
    } = cmd;
    let dataset = Dataset::load(&data)?;
    let model_cfg = DptConfig::new(dataset.meta.obs_dim, dataset.meta.act_dim);
    let mut cfg = TrainConfig::default();
    cfg.steps = steps.unwrap_or(cfg.steps);
    cfg.batch = batch.unwrap_or(cfg.batch);
    cfg.eval_every = eval_every.unwrap_or(cfg.eval_every);
    cfg.lr = lr.unwrap_or(cfg.lr);
    cfg.next_state_weight = next_state_weight.unwrap_or(cfg.next_state_weight);
    let name = data
        .file_name()
        .map_or("data".into(), |n| n.to_string_lossy().into_owned());
    let out = out.unwrap_or_else(|| PathBuf::from(format!("runs/dpt-{name}-seed{seed}")));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let resolved = Resolved {
        seed,
        data: data.display().to_string(),
        model: &model_cfg,
        train: &cfg,
    };
    let cpath = out.join("config.toml");
    bsp_core::write_atomic(&cpath, toml::to_string(&resolved)?.as_bytes())
        .with_context(|| format!("cannot write {}", cpath.display()))?;
    let episodes = dataset.episodes.len();
    let mut trainer = Trainer::new(
        &model_cfg,
        cfg.clone(),
        dataset.episodes,
        seed,
        Device::flex().autodiff(),
    )?;
    let (before, copy) = trainer.evaluate();
    println!(
        "{episodes} episodes; held-out next-state error before training {before:.4}, copy-last-state baseline {copy:.4}"
    );
    let mpath = out.join("metrics.jsonl");
    let mut metrics = std::fs::File::create(&mpath)
        .with_context(|| format!("cannot create {}", mpath.display()))?;
    // The first failed write of a metrics line, reported as the command's error once training ends.
    let mut write_error: Option<std::io::Error> = None;
    let bar = indicatif::ProgressBar::new(cfg.steps as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "training {bar:40} {pos}/{len} updates ({per_sec}, eta {eta}) {msg}",
        )
        .expect("valid template"),
    );
    let start = std::time::Instant::now();
    let last = trainer
        .run(|e| {
            bar.set_position(e.step as u64);
            bar.set_message(format!("held-out {:.4} (copy-last {:.4})", e.heldout_next_state_error, e.copy_last_error));
            let line = serde_json::json!({"step": e.step, "train_loss": e.train_loss,
                "heldout_next_state_error": e.heldout_next_state_error, "copy_last_error": e.copy_last_error,
                "seconds": start.elapsed().as_secs_f64()});
            if write_error.is_none()
                && let Err(err) = writeln!(metrics, "{line}").and_then(|_| metrics.flush())
            {
                write_error = Some(err);
            }
        })
        ?;
    if let Some(e) = write_error {
        return Err(e).with_context(|| format!("cannot write {}", mpath.display()));
    }
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let ckpt = out.join("checkpoints/final");
    bsp_nn::checkpoint::save(&trainer.model, &model_cfg, &ckpt)?;
    trainer.normalizer.save(&ckpt.join("normalizer.json"))?;
    println!(
        "after {} updates ({:.0} s, {:.1} updates/s): held-out next-state error {:.4} vs copy-last-state {:.4} ({:.1}% of it); \
         metrics in {}, checkpoint in {}",
        last.step,
        secs,
        last.step as f64 / secs,
        last.heldout_next_state_error,
        last.copy_last_error,
        100.0 * last.heldout_next_state_error / last.copy_last_error,
        out.join("metrics.jsonl").display(),
        ckpt.display()
    );
    Ok(())
}
