//! bsp's agents: PPO as in Stable-Baselines3 with the method's regularisers (spec 3.3, 4.2, 4.5) and DDPG, the MLP
//! and DPT actors, and the run loop that writes a run directory. Knows the DPT as a network, never a pretraining
//! run's files: stage 2 hands a pretrained backbone in (`bsp_pipeline::finetune`).
pub mod config;
pub mod ddpg;
pub mod dpt_host;
pub mod error;
mod flat;
pub mod gae;
pub mod history;
pub mod hostnet;
pub mod loss;
pub mod model;
pub mod nets;
pub mod policy;
pub mod ppo;
pub mod qnet;
pub mod rollout;
pub mod run;
pub mod sac;
pub mod tdmpc2;

pub use config::{Engine, RunConfig};
pub use error::AgentError;
pub use ppo::{EvalResult, Ppo, UpdateStats};
