//! The learning half of the product: the DDPG agent of spec section 7 in
//! candle, and the job runner that trains it on sim-core, checkpoints it
//! exactly, and tests it into the section 8 metrics.
//!
//! - [`mlp`]: the networks, in flat parameters.
//! - [`pass`]: their batched forward and hand-written backward passes, on
//!   kept buffers, through [`gemm`] (candle's matmul kernel, called direct).
//! - [`adam`]: the optimizer, with checkpointable state.
//! - [`replay`]: the replay memory in flat columns.
//! - [`agent`]: DDPG itself, and [`update`], its update step.
//! - [`runner`]: one `(w_j, seed)` job, train then test.
//! - [`record`]: training records and test traces.
//! - [`checkpoint`]: exact, incremental checkpoints on disk, and their layout.
//! - [`output`]: the files a local job writes.
//! - [`alloc`]: the global allocator the binaries that train declare.
//! - `pause`: pause points for the tests (feature `test-hooks`, off in
//!   every product build).
//! - [`join`]: the gRPC client that leases and runs jobs (retrying, with
//!   `retry`, while the coordinator is away).

pub mod adam;
pub mod agent;
pub mod alloc;
pub mod checkpoint;
pub mod config;
pub mod export;
pub mod gemm;
pub mod join;
pub mod mlp;
pub mod output;
pub mod pass;
#[cfg(feature = "test-hooks")]
pub mod pause;
pub mod record;
pub mod replay;
mod retry;
pub mod runner;
pub mod simd;
pub mod tanh;
pub mod update;

pub use config::{Algorithm, DdpgConfig, JobSpec, SpecError, RESULT_VERSION};
pub use record::{EpisodeRecord, Traces};
pub use runner::{run_job, run_job_until, run_job_with, JobError, JobOutput, Progress, Threads, ThreadsPerJob};
