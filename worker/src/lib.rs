//! The learning half of the product: the DDPG agent of spec section 7 in
//! candle, and the job runner that trains it on sim-core, checkpoints it
//! exactly, and tests it into the section 8 metrics.
//!
//! - [`mlp`]: the networks, flat parameters, hand-written backward.
//! - [`adam`]: the optimizer, with checkpointable state.
//! - [`replay`]: the replay memory in flat columns.
//! - [`agent`]: DDPG itself.
//! - [`runner`]: one `(w_j, seed)` job, train then test.
//! - [`checkpoint`]: exact, incremental checkpoints on disk.
//! - [`output`]: the files a local job writes.

pub mod adam;
pub mod agent;
pub mod checkpoint;
pub mod config;
pub mod mlp;
pub mod output;
pub mod replay;
pub mod runner;

pub use config::{DdpgConfig, JobSpec, SpecError};
pub use runner::{run_job, run_job_until, EpisodeRecord, JobError, JobOutput, Progress};
pub mod join;
