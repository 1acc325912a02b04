//! The method's two stages, the only crate that knows both the DPT and the agents. Stage 1 ([`pretrain`],
//! spec 3.2): reward-free curiosity pretraining of the DPT on one body's tasks. Stage 2 ([`finetune`], spec 3.3):
//! the pretrained backbone put into PPO's actor for a task of that body.
pub mod error;
pub mod finetune;
pub mod pretrain;

pub use error::PipelineError;
