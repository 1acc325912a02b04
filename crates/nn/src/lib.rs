//! bsp's network layer: the Dynamics Predictor Transformer of spec 3.1 and what it is trained with. Knows nothing of
//! agents or environments (its data are `bsp_data`'s episodes; seeds and normalisers are `bsp_core`'s).
pub mod batch;
pub mod checkpoint;
pub mod dpt;
pub mod error;
pub mod heldout;
pub mod host;
pub mod intrinsic;
pub mod positional;
pub mod run;
pub mod simnorm;
pub mod train;

pub use dpt::{
    ActionHead, Backbone, Dpt, DptConfig, DptInput, Pooling, ReconstructionHead, seeded,
};
pub mod objective;
pub mod optim;

pub use batch::WindowBatch;
pub use error::NnError;
pub use objective::{
    MaskConfig, masked_reconstruction_loss, next_state_error, next_state_prediction,
    sample_token_mask,
};
pub use train::{
    Engine, Eval, HostLearner, LrSchedule, TrainConfig, Trainer, scheduled_lr, training_loss,
};
