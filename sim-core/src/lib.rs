//! The on-ramp merging simulator of `docs/method.md`, sections 1 to
//! 6 and the per-episode metrics of section 8.
//!
//! Pure, synchronous and deterministic from a seed: no async, no ML, no
//! I/O. [`MergeEnv`] is the whole API a learner needs:
//!
//! ```
//! use sim_core::{EnvConfig, MergeEnv};
//! let mut env = MergeEnv::new(EnvConfig::default(), 1).unwrap();
//! let mut obs = env.reset();
//! loop {
//!     // A trivial policy: hold speed.
//!     let step = env.step(0.0);
//!     obs = step.obs;
//!     if let Some(episode) = step.episode {
//!         println!("{:?} after {} steps", episode.outcome, episode.steps);
//!         break;
//!     }
//! }
//! # let _ = obs;
//! ```

pub mod config;
pub mod env;
#[cfg(test)]
mod env_tests;
pub mod idm;
pub mod metrics;
pub mod observation;
pub mod reward;
pub mod trace;
pub mod traffic;

pub use config::{ConfigError, EnvConfig};
pub use env::{MergeEnv, StepResult};
pub use metrics::{metric, EpisodeAccumulator, EpisodeMetrics, MergeSide, Metric, RunAccumulator, RunMetrics, METRICS};
pub use observation::{Kinematics, Observation, Sensed, STATE_DIM};
pub use reward::{Outcome, RewardParts};
pub use trace::{TraceRow, TRACE_COLUMNS};
pub use traffic::{Traffic, TrafficStats, Vehicle};
