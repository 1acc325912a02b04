//! The error type of the agents: every message names what went wrong and how to fix it.
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// A configuration value out of range or a combination the agent cannot run (the message names the key).
    #[error("{0}")]
    Config(String),
    /// A run directory in a state the command cannot use as asked (the message says what to do instead).
    #[error("{0}")]
    RunDir(String),
    /// Training produced a NaN or an infinity (the message says where and what to change).
    #[error("{0}")]
    NonFinite(String),
    /// A stop signal ended the run after writing a checkpoint (the message says how to continue).
    #[error("{0}")]
    Stopped(String),
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error(transparent)]
    Env(#[from] bsp_env::EnvError),
    #[error(transparent)]
    Core(#[from] bsp_core::CoreError),
    #[error(transparent)]
    Data(#[from] bsp_data::DataError),
    #[error(transparent)]
    Nn(#[from] bsp_nn::NnError),
}

impl AgentError {
    /// A failed read or write of `path`.
    pub fn file(path: &Path, e: impl std::fmt::Display) -> Self {
        Self::File {
            path: path.to_path_buf(),
            reason: e.to_string(),
        }
    }
}
