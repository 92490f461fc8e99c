//! The job table: every job's lifecycle as a plain state machine, with time
//! passed in and no I/O, so it is tested without a socket or a clock.
//!
//! `Queued → Leased { worker, attempt, lease_until } → Succeeded | Failed`,
//! and any open job `→ Cancelled`.
//! Each lease gets a new, higher attempt number, and every report must
//! carry the current one: that fences zombie workers, whose late reports are
//! refused and change nothing. A lease that is not renewed expires; the job
//! is queued again (to resume from its last checkpoint) until it has failed
//! `max_attempts` times. A completion is recorded once; a retried report of
//! the same attempt is acknowledged without effect.

use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::model::attempts::{self, Attempted, Blame, Ended, Ending, LegacyRan};
use crate::model::ids::{Attempt, JobId, Millis, SweepId, WorkerId};

/// The clock, for the callers of this time-passed-in state machine.
pub fn now_ms() -> Millis {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// A failure a worker reports.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    /// Why, in the worker's words.
    pub reason: String,
    /// Training diverged: the seed's result, final.
    pub diverged: bool,
    /// Whose fault it was.
    pub blame: Blame,
}

impl Failure {
    /// A failure of the job's own.
    pub fn job(reason: impl Into<String>) -> Self {
        Self { reason: reason.into(), diverged: false, blame: Blame::Job }
    }

    /// A divergence: the seed's result.
    pub fn diverged(reason: impl Into<String>) -> Self {
        Self { reason: reason.into(), diverged: true, blame: Blame::Job }
    }

    /// A fault of the worker's own.
    pub fn worker(reason: impl Into<String>) -> Self {
        Self { reason: reason.into(), diverged: false, blame: Blame::Worker }
    }
}

/// Where a job is in its lifecycle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum JobState {
    /// Waiting for a worker.
    Queued,
    /// Held by a worker until `lease_until` unless renewed.
    Leased {
        /// The holder.
        worker: WorkerId,
        /// This lease's number.
        attempt: Attempt,
        /// Expiry time.
        lease_until: Millis,
    },
    /// Finished with metrics.
    Succeeded {
        /// The attempt whose result was recorded.
        attempt: Attempt,
    },
    /// Given up.
    Failed {
        /// True when training diverged (a result of the seed).
        diverged: bool,
    },
    /// Closed by cancelling its sweep before it finished.
    Cancelled,
}

/// A job state by name alone: what status views show and count, and the
/// one source of those names. A cancelled job shows as `failed` (its
/// reason says `cancelled`), as it always has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Phase {
    /// Waiting for a worker.
    Queued,
    /// Held by a worker.
    Leased,
    /// Finished with metrics.
    Succeeded,
    /// Given up, or cancelled.
    Failed,
    /// Training diverged.
    Diverged,
}

/// A name that is no [`Phase`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown job state `{0}`")]
pub struct UnknownPhase(pub String);

impl Phase {
    /// Every phase, in the order status views list them.
    pub const ALL: [Phase; 5] = [Phase::Queued, Phase::Leased, Phase::Succeeded, Phase::Failed, Phase::Diverged];

    /// Its name.
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Queued => "queued",
            Phase::Leased => "leased",
            Phase::Succeeded => "succeeded",
            Phase::Failed => "failed",
            Phase::Diverged => "diverged",
        }
    }

    /// Queued or leased: the job may still run.
    pub fn is_open(self) -> bool {
        matches!(self, Phase::Queued | Phase::Leased)
    }
}

impl std::str::FromStr for Phase {
    type Err = UnknownPhase;
    fn from_str(s: &str) -> Result<Self, UnknownPhase> {
        Phase::ALL.into_iter().find(|p| p.as_str() == s).ok_or_else(|| UnknownPhase(s.to_owned()))
    }
}

impl std::fmt::Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

/// One job's row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(from = "StoredJob")]
pub struct Job {
    /// Its id.
    pub id: JobId,
    /// Its sweep.
    pub sweep: SweepId,
    /// Lifecycle state.
    pub state: JobState,
    /// Number of the latest lease (0 before the first).
    pub attempt: Attempt,
    /// Failed attempts so far (expired or reported).
    pub failures: u32,
    /// Failed attempts allowed.
    pub max_attempts: u32,
    /// The reason of every failed attempt, in order.
    pub reasons: Vec<String>,
    /// Latest reported progress: (steps done, budget).
    pub progress: (u64, u64),
    /// Its attempts, oldest first, at most [`attempts::MAX_HISTORY`].
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub history: Vec<Attempted>,
}

impl Job {
    /// Its latest attempt.
    pub fn latest(&self) -> Option<&Attempted> {
        self.history.last()
    }

    /// The attempt whose result was recorded.
    pub fn succeeded(&self) -> Option<&Attempted> {
        self.history.iter().rev().find(|a| a.succeeded())
    }
}

/// A row as stored, in any version: rows written before the history was
/// kept have their latest attempt alone, as `ran`.
#[derive(Deserialize)]
struct StoredJob {
    id: JobId,
    sweep: SweepId,
    state: JobState,
    attempt: Attempt,
    failures: u32,
    max_attempts: u32,
    reasons: Vec<String>,
    progress: (u64, u64),
    #[serde(default)]
    history: Vec<Attempted>,
    #[serde(default)]
    ran: Option<LegacyRan>,
}

impl From<StoredJob> for Job {
    fn from(r: StoredJob) -> Self {
        let mut history = r.history;
        if let (true, Some(ran)) = (history.is_empty(), r.ran) {
            history.push(ran.upgrade(r.attempt));
        }
        Job {
            id: r.id,
            sweep: r.sweep,
            state: r.state,
            attempt: r.attempt,
            failures: r.failures,
            max_attempts: r.max_attempts,
            reasons: r.reasons,
            progress: r.progress,
            history,
        }
    }
}

/// The reason a cancelled job records.
pub const CANCELLED: &str = "cancelled";

/// Why a transition was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TableError {
    /// No such job.
    #[error("unknown job {0}")]
    UnknownJob(JobId),
    /// The report is from an attempt that no longer holds the job.
    #[error("job {job}: attempt {attempt} of {worker} does not hold the lease (current attempt {current}, {state})")]
    Stale {
        /// The job.
        job: JobId,
        /// The reporter's attempt.
        attempt: Attempt,
        /// The reporter.
        worker: WorkerId,
        /// The job's latest attempt.
        current: Attempt,
        /// The job's state, in words.
        state: &'static str,
    },
}

/// What a completion did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Completion {
    /// Recorded now.
    Recorded,
    /// Already recorded by this same attempt: a retried report.
    Duplicate,
}

impl JobState {
    /// The state by name.
    pub fn phase(&self) -> Phase {
        match self {
            JobState::Queued => Phase::Queued,
            JobState::Leased { .. } => Phase::Leased,
            JobState::Succeeded { .. } => Phase::Succeeded,
            JobState::Failed { diverged: true } => Phase::Diverged,
            JobState::Failed { diverged: false } | JobState::Cancelled => Phase::Failed,
        }
    }

    /// Succeeded, failed or cancelled.
    pub fn is_final(&self) -> bool {
        !self.phase().is_open()
    }
}

mod table;
pub(crate) use table::JobTable;

#[cfg(test)]
mod tests;
