//! The method's two stages, the only crate that knows both the DPT and the agents. Stage 1 ([`pretrain`],
//! spec 3.2): reward-free curiosity pretraining of the DPT on one body's tasks. Stage 2 ([`finetune`], spec 3.3):
//! the pretrained backbone put into PPO's actor for a task of that body.
pub mod autoconfig;
pub mod error;
pub mod finetune;
pub mod linear_probe;
pub mod pretrain;

pub use error::PipelineError;

use std::path::Path;

/// The tasks `preset` has a preset for, in the registry's order, comma-separated (for the no-preset error).
pub fn tasks_with(preset: impl Fn(&str) -> Option<&'static str>) -> String {
    bsp_env::TaskId::ALL
        .iter()
        .map(|t| t.name())
        .filter(|t| preset(t).is_some())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The base text of a run's configuration: the file `config` if given, else `preset`; `no_preset` is the error
/// message when there is neither.
pub fn config_text(
    config: Option<&Path>,
    preset: Option<&'static str>,
    no_preset: impl FnOnce() -> String,
) -> Result<String, PipelineError> {
    match (config, preset) {
        (Some(p), _) => std::fs::read_to_string(p).map_err(|e| {
            PipelineError::Config(format!("cannot read the config {}: {e}", p.display()))
        }),
        (None, Some(t)) => Ok(t.to_string()),
        (None, None) => Err(PipelineError::Config(no_preset())),
    }
}
