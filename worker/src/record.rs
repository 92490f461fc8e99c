//! What a job records besides its metrics: one [`EpisodeRecord`] per
//! training episode (the training curve) and the [`Traces`] of
//! representative test episodes. Checkpoints, outputs and the coordinator's
//! store all keep these.

use serde::{Deserialize, Serialize};
use sim_core::{Outcome, TraceRow};

/// One training episode: the study's training curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Training step at which it ended.
    pub end_step: u64,
    /// Undiscounted return.
    pub episode_return: f64,
    /// Control steps.
    pub length: u32,
    /// How it ended.
    pub outcome: Outcome,
}

/// Named per-step traces of representative episodes.
pub type Traces = Vec<(String, Vec<TraceRow>)>;
