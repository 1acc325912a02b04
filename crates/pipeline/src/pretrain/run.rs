//! A pretraining run directory: config, metrics, checkpoints, the DPT for fine-tuning; resumable.
use super::{PretrainConfig, Pretrainer, RoundMetrics, io};
use crate::error::PipelineError;
use bsp_core::write_atomic;
use std::io::Write;
use std::path::{Path, PathBuf};

/// What the caller is told as the run goes.
pub enum Event<'a> {
    /// The run (re)starts at this round of `cfg.rounds`; `note` warns of a damaged checkpoint passed over.
    Start {
        round: usize,
        note: Option<String>,
    },
    Round(&'a RoundMetrics),
}

/// Runs `cfg` into the new directory `out`, or, with `resume`, continues the run in `out` from its last checkpoint
/// (its own config.toml; `cfg` is ignored). Directory: bsp-run.json (bsp's marker), config.toml, metrics.jsonl (one
/// line per round), checkpoints/round-NNNNN/ (the full state, the newest two kept; `checkpoints/latest` names the
/// newest), dpt/ (the latest DPT with its normaliser, for fine-tuning), buffer.json (buffer statistics, written at
/// the end). A directory holding this configuration's run that ended before its first checkpoint is started again
/// in place; SIGINT/SIGTERM checkpoint after the current round and stop.
pub fn run(
    cfg: Option<PretrainConfig>,
    out: &Path,
    resume: bool,
    mut on_event: impl FnMut(Event),
) -> Result<PathBuf, PipelineError> {
    let lock = bsp_core::rundir::claim(out, "pretrain")?;
    let metrics_path = out.join("metrics.jsonl");
    let cfg_path = out.join("config.toml");
    let ckpts = out.join("checkpoints");
    let latest = std::fs::read_to_string(ckpts.join("latest"))
        .ok()
        .map(|l| ckpts.join(l.trim()))
        .filter(|d| d.is_dir());
    let mut note = None;
    let (cfg, start) = if resume {
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| {
            io(
                &cfg_path,
                format!("cannot read ({e}); is this a pretraining run directory?"),
            )
        })?;
        let cfg = PretrainConfig::parse(&text, &[])?;
        // The checkpoint `latest` names, unless its checksums fail: then the newest kept one that passes.
        let start = match latest {
            Some(d)
                if !matches!(
                    bsp_core::rundir::verify_checksums(&d),
                    bsp_core::rundir::Integrity::Damaged { .. }
                ) =>
            {
                Some(d)
            }
            Some(_) => {
                let (intact, warnings) = bsp_core::rundir::newest_intact(&ckpts, "round-")?;
                note = Some(format!("warning: {}", warnings.join("; ")));
                intact
            }
            None => None,
        };
        (cfg, start)
    } else {
        let cfg = cfg.ok_or(PipelineError::Config("no configuration given".into()))?;
        let recorded = std::fs::read_to_string(&cfg_path).ok();
        if latest.is_some() || out.join("buffer.json").exists() {
            return Err(PipelineError::RunDir(format!(
                "{} already holds a pretraining run; continue it with --resume, or choose another --out",
                out.display()
            )));
        }
        if recorded.is_some() && recorded.as_deref() != Some(cfg.to_toml().as_str()) {
            return Err(PipelineError::RunDir(format!(
                "{} holds an unfinished pretraining run of another configuration (no checkpoint to resume); \
                 choose another --out, or remove the directory",
                out.display()
            )));
        }
        // Empty, or this configuration's run that ended before its first checkpoint: start (again) in place.
        bsp_core::rundir::clear(&lock, "pretrain")?;
        write_atomic(&cfg_path, cfg.to_toml().as_bytes()).map_err(|e| io(&cfg_path, e))?;
        (cfg, None)
    };
    let mut p = Pretrainer::new(cfg)?;
    // Metrics lines past the checkpoint are from rounds that will be run again.
    let mut kept = String::new();
    if let Some(dir) = &start {
        p.load(dir)?;
        let text = std::fs::read_to_string(&metrics_path).unwrap_or_default();
        for line in text.lines() {
            let m: RoundMetrics = serde_json::from_str(line).map_err(|e| io(&metrics_path, e))?;
            if m.round <= p.round {
                kept.push_str(line);
                kept.push('\n');
            }
        }
    }
    write_atomic(&metrics_path, kept.as_bytes()).map_err(|e| io(&metrics_path, e))?;
    let mut metrics = std::fs::OpenOptions::new()
        .append(true)
        .open(&metrics_path)
        .map_err(|e| io(&metrics_path, e))?;
    on_event(Event::Start {
        round: p.round,
        note,
    });
    while p.round < p.cfg.rounds {
        let m = p.round()?;
        writeln!(
            metrics,
            "{}",
            serde_json::to_string(&m).expect("serialises")
        )
        .map_err(|e| io(&metrics_path, e))?;
        metrics.flush().map_err(|e| io(&metrics_path, e))?;
        let stop = bsp_core::rundir::stop_requested();
        if p.round % p.cfg.checkpoint_every == 0 || p.round == p.cfg.rounds || stop {
            let name = format!("round-{:05}", p.round);
            // The newest two are kept; a kill mid-write leaves the older ones.
            bsp_core::rundir::write_checkpoint(&ckpts, &name, "round-", 2, |tmp| p.save(tmp))?;
            write_atomic(&ckpts.join("latest"), name.as_bytes()).map_err(|e| io(&ckpts, e))?;
            // The DPT for fine-tuning, beside the checkpoint.
            let dpt = out.join("dpt");
            bsp_nn::checkpoint::save(p.dpt(), &p.dpt_config, &dpt)?;
            p.normalizer().save(&dpt.join("normalizer.json"))?;
            // TensorBoard's view of metrics.jsonl, as of this checkpoint.
            bsp_core::tfevents::export_run(out)
                .map_err(|e| io(&out.join(bsp_core::tfevents::EVENTS_FILE), e))?;
        }
        on_event(Event::Round(&m));
        if stop && p.round < p.cfg.rounds {
            return Err(PipelineError::RunDir(format!(
                "stopped by a signal after round {}; checkpoint written; continue with `bsp pretrain --resume {}`",
                p.round,
                out.display()
            )));
        }
    }
    let b = p.buffer();
    let stats = serde_json::json!({
        "episodes": b.episodes().len(),
        "transitions": b.transitions(),
        "evicted": b.evicted(),
        "bytes_per_transition": b.bytes_per_transition(),
        "capacity": p.cfg.buffer_capacity,
    });
    let bpath = out.join("buffer.json");
    write_atomic(
        &bpath,
        &serde_json::to_vec_pretty(&stats).expect("serialises"),
    )
    .map_err(|e| io(&bpath, e))?;
    Ok(out.join("dpt"))
}
