//! Trajectory data for the DPT (spec 3.2.2): whole episodes kept at full resolution, the replay buffer that samples
//! variable-length windows from them, and the on-disk format `bsp env record` writes. Knows nothing of networks.
pub mod buffer;
pub mod episode;
pub mod record;

pub use buffer::{TrajectoryBuffer, Window, WindowLengths};
pub use episode::Episode;
pub use record::{DataError, Dataset};
