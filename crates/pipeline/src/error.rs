//! The error type of the pipeline: every message names what went wrong and how to fix it.
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// A configuration value out of range, or one the stage must not be given (the message names the key).
    #[error("{0}")]
    Config(String),
    /// A run directory in a state the command cannot use as asked (the message says what to do instead).
    #[error("{0}")]
    RunDir(String),
    /// Training produced a NaN or an infinity (the message says where and what to change).
    #[error("{0}")]
    NonFinite(String),
    /// Also a failed read or write ([`PipelineError::file`]: the agents' `File`, `{path}: {reason}`).
    #[error(transparent)]
    Agent(#[from] bsp_agents::AgentError),
    #[error(transparent)]
    Nn(#[from] bsp_nn::NnError),
    #[error(transparent)]
    Checkpoint(#[from] bsp_nn::checkpoint::CheckpointError),
    #[error(transparent)]
    Data(#[from] bsp_data::DataError),
    #[error(transparent)]
    Env(#[from] bsp_env::EnvError),
    #[error(transparent)]
    Core(#[from] bsp_core::CoreError),
}

impl PipelineError {
    /// A failed read or write of `path`.
    pub fn file(path: &Path, e: impl std::fmt::Display) -> Self {
        bsp_agents::AgentError::file(path, e).into()
    }
}
