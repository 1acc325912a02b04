//! A `bsp dpt train` run directory: `config.toml` (seed, data, model and training configuration), `metrics.jsonl`
//! (one line per held-out evaluation) and `checkpoints/final/` (the DPT and the normaliser fitted on the training
//! episodes).
use crate::dpt::DptConfig;
use crate::error::NnError;
use crate::train::{Eval, TrainConfig, Trainer};
use bsp_data::Dataset;
use burn::tensor::Device;
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(serde::Serialize)]
struct Resolved<'a> {
    seed: u64,
    data: String,
    model: &'a DptConfig,
    train: &'a TrainConfig,
}

/// What the caller is told as the run goes.
pub enum Event<'a> {
    /// Before the first update: the episodes loaded and the held-out errors of the initial model and of copying
    /// the last state.
    Start {
        episodes: usize,
        before: f64,
        copy_last: f64,
    },
    Eval(&'a Eval),
}

/// The finished run.
pub struct Finished {
    pub last: Eval,
    pub metrics: PathBuf,
    pub checkpoint: PathBuf,
}

fn file(path: &Path, e: impl std::fmt::Display) -> NnError {
    NnError::File {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// Trains a DPT (default architecture for the dataset's dimensions, a residual next-state query when `residual`,
/// initialised from `seed`) on the recorded trajectories in `data` into the run directory `out`.
pub fn train(
    data: &Path,
    cfg: TrainConfig,
    residual: bool,
    seed: u64,
    out: &Path,
    mut on_event: impl FnMut(Event),
) -> Result<Finished, NnError> {
    let lock = bsp_core::rundir::claim(out, "dpt-train")?;
    if out.join("metrics.jsonl").exists() || out.join("checkpoints").exists() {
        return Err(file(
            out,
            "already holds a `bsp dpt train` run; choose another --out (it is not overwritten)",
        ));
    }
    // Anything else there is a start that failed before training: cleared (bsp's own directory only).
    bsp_core::rundir::clear(&lock, "dpt-train")?;
    let dataset = Dataset::load(data)?;
    let mut model_cfg = DptConfig::new(dataset.meta.obs_dim, dataset.meta.act_dim);
    model_cfg.next_state_residual = residual;
    let resolved = Resolved {
        seed,
        data: data.display().to_string(),
        model: &model_cfg,
        train: &cfg,
    };
    let cpath = out.join("config.toml");
    let text = toml::to_string(&resolved).expect("config serialises");
    bsp_core::write_atomic(&cpath, text.as_bytes()).map_err(|e| file(&cpath, e))?;
    let episodes = dataset.episodes.len();
    let mut trainer = Trainer::new(
        &model_cfg,
        cfg,
        dataset.episodes,
        seed,
        Device::flex().autodiff(),
    )?;
    let (before, copy_last) = trainer.evaluate();
    on_event(Event::Start {
        episodes,
        before,
        copy_last,
    });
    let mpath = out.join("metrics.jsonl");
    let mut metrics =
        std::fs::File::create(&mpath).map_err(|e| file(&mpath, format!("cannot create: {e}")))?;
    // The first failed write of a metrics line, returned as the error once training ends.
    let mut write_error: Option<std::io::Error> = None;
    let start = std::time::Instant::now();
    let last = trainer.run(|e| {
        let line = serde_json::json!({"step": e.step, "train_loss": e.train_loss,
            "heldout_next_state_error": e.heldout_next_state_error, "copy_last_error": e.copy_last_error,
            "seconds": start.elapsed().as_secs_f64()});
        if write_error.is_none()
            && let Err(err) = writeln!(metrics, "{line}").and_then(|_| metrics.flush())
        {
            write_error = Some(err);
        }
        on_event(Event::Eval(e));
    })?;
    if let Some(e) = write_error {
        return Err(file(&mpath, format!("cannot write: {e}")));
    }
    let checkpoint = out.join("checkpoints/final");
    crate::checkpoint::save(&trainer.model, &model_cfg, &checkpoint)?;
    trainer
        .normalizer
        .save(&checkpoint.join("normalizer.json"))?;
    bsp_core::tfevents::export_run(out).map_err(|e| {
        file(
            &out.join(bsp_core::tfevents::EVENTS_FILE),
            format!("cannot write: {e}"),
        )
    })?;
    Ok(Finished {
        last,
        metrics: mpath,
        checkpoint,
    })
}
