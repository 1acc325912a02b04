//! bsp's agents: PPO as in Stable-Baselines3 with the method's regularisers (spec 3.3, 4.2, 4.5) and DDPG, the MLP
//! and DPT actors, and the run loop that writes a run directory. Knows the DPT as a network, never a pretraining
//! run's files: stage 2 hands a pretrained backbone in (`bsp_pipeline::finetune`).
/// A struct of one update's `f64` numbers with its field-wise mean over an iteration's updates ([`run::mean_by`]:
/// 0 for none), the fields listed once: the logged stats embed the mean (`#[serde(flatten)]`, so the metrics lines
/// read as if the fields were their own).
macro_rules! per_update {
    ($(#[$m:meta])* pub struct $name:ident { $($(#[$fm:meta])* pub $f:ident: f64,)* }) => {
        $(#[$m])*
        #[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
        pub struct $name {
            $($(#[$fm])* pub $f: f64,)*
        }

        impl $name {
            /// The field-wise mean over `xs` (0 for none).
            pub fn mean(xs: &[Self]) -> Self {
                Self {
                    $($f: crate::run::mean_by(xs, |i| i.$f),)*
                }
            }
        }
    };
}

pub mod any_config;
pub mod burn_nets;
mod checkpoint;
pub mod config;
pub mod ddpg;
pub mod dpt_host;
pub mod error;
pub mod eval;
pub mod gae;
pub mod history;
pub mod host_mlp;
pub mod loss;
pub mod model;
pub mod policy;
pub mod ppo;
pub mod ppo_host;
pub mod presets;
pub mod pretrained;
pub mod rollout;
pub mod run;
pub mod sac;
pub mod tdmpc2;

pub use any_config::AnyConfig;
pub use config::{Engine, RunConfig};
pub use error::AgentError;
pub use eval::EvalResult;
pub use ppo::{Ppo, UpdateStats};
