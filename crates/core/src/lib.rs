//! The bottom of bsp's crate stack: what every other crate shares and nothing else. Named seed streams from one
//! root seed ([`rng`]), atomic file writes ([`fs`]), run directories bsp owns and the stop flag ([`rundir`]), the repository's own paths ([`repo`]), Welford observation statistics ([`normalize`]) and the error
//! type of these ([`CoreError`]). Depends on no other bsp crate.
pub mod error;
pub mod fs;
pub mod memory;
pub mod normalize;
pub mod repo;
pub mod rng;
pub mod rundir;
pub mod tfevents;

pub use error::CoreError;
pub use fs::write_atomic;
pub use normalize::{ObsNormalizer, Welford};
pub use repo::{repo_root, sb3_python};
pub use rng::{RandomState, derive_seed};
