//! The error type of the network layer: every message names what went wrong and how to fix it.
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum NnError {
    /// A configuration value out of range (the message names the key).
    #[error("{0}")]
    Config(String),
    /// Training produced a NaN or an infinity (the message says where and what to change).
    #[error("{0}")]
    NonFinite(String),
    /// Optimiser state that does not fit the model it is restored onto.
    #[error("{0}")]
    Mismatch(String),
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
    #[error(transparent)]
    Data(#[from] bsp_data::DataError),
    #[error(transparent)]
    Core(#[from] bsp_core::CoreError),
}
