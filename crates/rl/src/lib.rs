//! bsp's agents: PPO as in Stable-Baselines3 with the method's regularisers (spec 3.3, 4.2, 4.5), MLP and DPT
//! actors, and the run loop that writes a run directory.
pub mod config;
pub mod ddpg;
pub mod gae;
pub mod history;
pub mod hostnet;
pub mod nets;
pub mod optim;
pub mod policy;
pub mod ppo;
pub mod pretrain;
pub mod run;

pub use config::{Engine, RunConfig};
pub use ppo::{EvalResult, Ppo, UpdateStats};
