//! A job's attempts history: who ran each attempt, when it started and
//! ended, and why it ended. Bounded, so that a job given back again and
//! again (releases count no failure) cannot grow its row without limit.

use serde::{Deserialize, Serialize};

use crate::model::ids::Millis;
use crate::model::ids::{Attempt, WorkerId};

/// Most attempts a job's row keeps; older ones are dropped first. The
/// retry budget (`max_attempts`) is far below it, so only releases reach it.
pub const MAX_HISTORY: usize = 64;

/// One attempt at a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Attempted {
    /// Its number.
    pub attempt: Attempt,
    /// The worker it was leased to.
    pub worker: WorkerId,
    /// When it was leased.
    pub started: Millis,
    /// When and how it ended; `None` while it runs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ended: Option<Ended>,
}

/// The end of an attempt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ended {
    /// When.
    pub at: Millis,
    /// Why.
    pub how: Ending,
}

/// Whose fault a failure was. Only the job's count toward its
/// `max_attempts`: a worker whose disk is full must not spend the retries
/// of every job it touches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Blame {
    /// The job's: its spec cannot run, or it diverged.
    Job,
    /// The worker's own: its disk, memory, a local I/O error, a signal.
    Worker,
    /// The coordinator's: it refused or lost what the job needed.
    Coordinator,
}

impl Blame {
    /// Its name in words.
    pub fn as_str(self) -> &'static str {
        match self {
            Blame::Job => "job",
            Blame::Worker => "worker",
            Blame::Coordinator => "coordinator",
        }
    }
}

/// Why an attempt ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Ending {
    /// Its result was recorded.
    Succeeded,
    /// Its worker reported a failure; the job is retried.
    Failed {
        /// The worker's reason.
        reason: String,
    },
    /// Training diverged: the seed's result, never retried.
    Diverged {
        /// The worker's reason.
        reason: String,
    },
    /// It failed through no fault of the job's (its worker's disk, say):
    /// queued again with no failure counted.
    Faulted {
        /// Whose fault: [`Blame::Worker`] or [`Blame::Coordinator`].
        by: Blame,
        /// The worker's reason.
        reason: String,
    },
    /// Its lease ran out without a heartbeat.
    Expired,
    /// Its worker gave it back (a drain or SIGTERM); no failure counted.
    GivenBack,
    /// Its sweep was cancelled.
    Cancelled,
}

impl Ending {
    /// In words, for people.
    pub fn describe(&self) -> String {
        match self {
            Ending::Succeeded => "succeeded".to_owned(),
            Ending::Failed { reason } => format!("failed: {reason}"),
            Ending::Diverged { reason } => format!("diverged: {reason}"),
            Ending::Faulted { by, reason } => format!("{} fault: {reason}", by.as_str()),
            Ending::Expired => "lease expired".to_owned(),
            Ending::GivenBack => "given back".to_owned(),
            Ending::Cancelled => "cancelled".to_owned(),
        }
    }
}

impl Attempted {
    /// Its wall time in seconds: in all once ended, else so far at `now`
    /// if given (a stopped store's running attempt has no "so far").
    pub fn seconds(&self, now: Option<Millis>) -> Option<f64> {
        let end = self.ended.as_ref().map(|e| e.at).or(now)?;
        Some(end.saturating_sub(self.started) as f64 / 1000.0)
    }

    /// Whether its result was recorded.
    pub fn succeeded(&self) -> bool {
        matches!(self.ended, Some(Ended { how: Ending::Succeeded, .. }))
    }

    /// Whether it ended in a failure of any kind on `worker`.
    pub fn failed_on(&self, worker: &WorkerId) -> bool {
        let failed = matches!(
            self.ended,
            Some(Ended { how: Ending::Failed { .. } | Ending::Faulted { .. } | Ending::Expired, .. })
        );
        failed && self.worker == *worker
    }
}

/// Appends a new attempt, dropping the oldest past [`MAX_HISTORY`].
pub fn begin(history: &mut Vec<Attempted>, attempt: Attempt, worker: &WorkerId, now: Millis) {
    if history.len() >= MAX_HISTORY {
        history.drain(..=history.len() - MAX_HISTORY);
    }
    history.push(Attempted { attempt, worker: worker.clone(), started: now, ended: None });
}

/// Ends `attempt` at `now`, if it is the latest and still open.
pub fn end(history: &mut [Attempted], attempt: Attempt, now: Millis, how: Ending) {
    if let Some(last) = history.last_mut().filter(|a| a.attempt == attempt && a.ended.is_none()) {
        last.ended = Some(Ended { at: now, how });
    }
}

/// The latest attempt as rows stored before the history was kept have it
/// (`ran`): its `ended` was set by a recorded result only.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct LegacyRan {
    worker: WorkerId,
    started: Millis,
    ended: Option<Millis>,
}

impl LegacyRan {
    /// As the one attempt of a history, numbered `attempt`.
    pub fn upgrade(self, attempt: Attempt) -> Attempted {
        let ended = self.ended.map(|at| Ended { at, how: Ending::Succeeded });
        Attempted { attempt, worker: self.worker, started: self.started, ended }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn begin_keeps_the_newest_attempts_and_end_touches_only_the_open_latest() {
        let w = WorkerId::from("w");
        let mut h = Vec::new();
        for n in 1..=70u32 {
            begin(&mut h, Attempt(n), &w, u64::from(n) * 10);
            end(&mut h, Attempt(n), u64::from(n) * 10 + 5, Ending::GivenBack);
        }
        assert_eq!(h.len(), MAX_HISTORY);
        assert_eq!((h[0].attempt, h[63].attempt), (Attempt(7), Attempt(70)));
        // Already ended, or not the latest: unchanged.
        end(&mut h, Attempt(70), 999, Ending::Expired);
        end(&mut h, Attempt(3), 999, Ending::Expired);
        assert_eq!(h[63].ended, Some(Ended { at: 705, how: Ending::GivenBack }));
        assert_eq!(h[63].seconds(None), Some(0.005));
    }

    #[test]
    fn a_legacy_row_becomes_one_attempt() {
        let old: LegacyRan = serde_json::from_str(r#"{"worker":"w","started":1000,"ended":4000}"#).unwrap();
        let a = old.upgrade(Attempt(2));
        assert!(a.succeeded());
        assert_eq!((a.attempt, a.seconds(Some(9_000))), (Attempt(2), Some(3.0)));
        let open: LegacyRan = serde_json::from_str(r#"{"worker":"w","started":1000,"ended":null}"#).unwrap();
        let a = open.upgrade(Attempt(1));
        assert_eq!((a.ended.clone(), a.seconds(Some(1_500))), (None, Some(0.5)));
        assert_eq!(Ending::Failed { reason: "oom".into() }.describe(), "failed: oom");
    }
}
