//! The one error type of the environment layer: every message names what went wrong and how to fix it.
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown task `{name}`: known tasks are {known}")]
    UnknownTask { name: String, known: String },
    #[error("unknown body `{name}`: known bodies are {known}")]
    UnknownBody { name: String, known: String },
    #[error(
        "model file {path} not found: run `python3 scripts/setup.py` (the README's commands do it) \
         or point BSP_MODEL_DIR at a directory holding suite/walker.xml, suite/humanoid.xml, suite/cheetah.xml and suite/common/"
    )]
    MissingModel { path: PathBuf },
    #[error("MuJoCo could not load model {path}: {reason}")]
    ModelLoad { path: PathBuf, reason: String },
    #[error("model {path} lacks {kind} `{name}` that task {task} reads")]
    ModelMismatch {
        path: String,
        kind: &'static str,
        name: String,
        task: String,
    },
    #[error("action has {got} components, but {task} takes {expected} (one per actuator)")]
    ActionLength {
        task: String,
        expected: usize,
        got: usize,
    },
    #[error("{what} has {got} values, but the model has {expected}")]
    StateLength {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error(
        "physics state is invalid, MuJoCo warning(s) raised: {warnings} (a NaN or huge action, or a diverged \
         simulation); the episode is over: call reset()"
    )]
    Physics { warnings: String },
    #[error("step() called on an episode that has ended (or never started): call reset() first")]
    NeedsReset,
    #[error(
        "task {task} belongs to body {task_body}, not to {body}: task cycling only mixes tasks of one body"
    )]
    WrongBody {
        task: String,
        task_body: String,
        body: String,
    },
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error(transparent)]
    Core(#[from] bsp_core::CoreError),
}
