//! A training run on disk: `config.toml` (the resolved configuration), `metrics.jsonl` (one line per update),
//! `eval.csv` (one row per evaluation), `checkpoints/final/` (weights as safetensors, the observation normaliser,
//! the configuration) and `final_eval.json`.
use crate::RunConfig;
use crate::error::AgentError;
use crate::ppo::{EvalResult, Ppo, Pretrained, UpdateStats};
use bsp_core::write_atomic;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use std::io::Write;
use std::path::Path;

/// What the caller is told as the run goes.
pub enum Event<'a> {
    Update(&'a UpdateStats),
    Eval(&'a EvalResult),
}

fn io(path: &Path, e: impl std::fmt::Display) -> AgentError {
    AgentError::file(path, e)
}

/// Saves the agent's weights, normaliser and configuration into `dir`, each file atomically.
pub fn save_checkpoint(ppo: &Ppo, dir: &Path) -> Result<(), AgentError> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let mut store = SafetensorsStore::from_bytes(None);
    ppo.model.save_into(&mut store).map_err(|e| io(dir, e))?;
    let bytes = store.get_bytes().map_err(|e| io(dir, e))?;
    let w = dir.join("model.safetensors");
    write_atomic(&w, &bytes).map_err(|e| io(&w, e))?;
    ppo.normalizer.save(&dir.join("normalizer.json"))?;
    let c = dir.join("config.toml");
    write_atomic(&c, ppo.cfg.to_toml().as_bytes()).map_err(|e| io(&c, e))
}

/// Trains `cfg` into the new directory `out` (refused if it already holds a run); `pretrained` is stage 2's
/// backbone (see [`Ppo::new`]).
pub fn train(
    cfg: RunConfig,
    out: &Path,
    pretrained: Option<Pretrained>,
    mut on_event: impl FnMut(Event),
) -> Result<EvalResult, AgentError> {
    if out.join("metrics.jsonl").exists() {
        return Err(AgentError::RunDir(format!(
            "{} already holds a run; choose another --out or remove it",
            out.display()
        )));
    }
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let cpath = out.join("config.toml");
    write_atomic(&cpath, cfg.to_toml().as_bytes()).map_err(|e| io(&cpath, e))?;
    let mut ppo = Ppo::new(cfg, Device::flex().autodiff(), pretrained)?;
    let mpath = out.join("metrics.jsonl");
    let mut metrics = std::fs::File::create(&mpath).map_err(|e| io(&mpath, e))?;
    let epath = out.join("eval.csv");
    let mut evals = std::fs::File::create(&epath).map_err(|e| io(&epath, e))?;
    let k = ppo.cfg.eval.episodes;
    let header: Vec<String> = (0..k).map(|i| format!("return_{i}")).collect();
    writeln!(evals, "step,mean,{}", header.join(",")).map_err(|e| io(&epath, e))?;
    let mut write_eval = |e: &EvalResult| -> Result<(), AgentError> {
        let cols: Vec<String> = e.returns.iter().map(|r| format!("{r:.6}")).collect();
        writeln!(evals, "{},{:.6},{}", e.step, e.mean, cols.join(","))
            .and_then(|_| evals.flush())
            .map_err(|x| io(&epath, x))
    };
    let every = ppo.cfg.eval.every;
    let first = ppo.evaluate()?;
    write_eval(&first)?;
    on_event(Event::Eval(&first));
    let mut next_eval = every;
    let mut last = first;
    while ppo.steps < ppo.cfg.total_steps {
        let stats = ppo.iterate()?;
        let line = serde_json::to_string(&stats).expect("stats serialise");
        writeln!(metrics, "{line}")
            .and_then(|_| metrics.flush())
            .map_err(|e| io(&mpath, e))?;
        on_event(Event::Update(&stats));
        let end = ppo.steps >= ppo.cfg.total_steps;
        if (every > 0 && ppo.steps >= next_eval) || end {
            while every > 0 && next_eval <= ppo.steps {
                next_eval += every;
            }
            last = ppo.evaluate()?;
            write_eval(&last)?;
            on_event(Event::Eval(&last));
        }
    }
    save_checkpoint(&ppo, &out.join("checkpoints").join("final"))?;
    let fpath = out.join("final_eval.json");
    write_atomic(
        &fpath,
        serde_json::to_string_pretty(&last)
            .expect("eval serialises")
            .as_bytes(),
    )
    .map_err(|e| io(&fpath, e))?;
    Ok(last)
}
