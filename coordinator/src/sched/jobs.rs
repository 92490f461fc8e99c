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

use std::collections::{BTreeMap, BTreeSet};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::sched::ids::{Attempt, JobId, SweepId, WorkerId};

/// Milliseconds since the Unix epoch.
pub type Millis = u64;

/// The clock, for the callers of this time-passed-in state machine.
pub fn now_ms() -> Millis {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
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
    /// Who ran its latest attempt, and when; absent before the first lease
    /// and in rows stored before it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ran: Option<Ran>,
}

/// Who ran a job's latest attempt, and when.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ran {
    /// The worker it was leased to.
    pub worker: WorkerId,
    /// When it was leased.
    pub started: Millis,
    /// When its result was recorded; `None` while it runs, and for an
    /// attempt that failed or was given back.
    pub ended: Option<Millis>,
}

impl Ran {
    /// Its wall time in seconds: in all once ended, else so far at `now`
    /// if given (a stopped store's running attempt has no "so far").
    pub fn seconds(&self, now: Option<Millis>) -> Option<f64> {
        let end = self.ended.or(now)?;
        Some(end.saturating_sub(self.started) as f64 / 1000.0)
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

/// All jobs, by id (ids sort in submission then grid order), with indexes
/// of the queued and the leased ones, so leasing and expiry cost
/// O(log n) and O(leased) rather than a scan of every job.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct JobTable {
    jobs: BTreeMap<JobId, Job>,
    queued: BTreeSet<JobId>,
    leased: BTreeSet<JobId>,
}

impl JobTable {
    /// A table holding `jobs`.
    pub fn from_jobs(jobs: impl IntoIterator<Item = Job>) -> Self {
        let mut t = Self::default();
        for job in jobs {
            t.insert(job);
        }
        t
    }

    /// Rows written before cancellation had a state of its own say
    /// `Failed` with the reason [`CANCELLED`]: gives them their state.
    /// Returns the rows changed.
    pub fn upgrade_cancelled(&mut self) -> Vec<JobId> {
        let mut touched = Vec::new();
        for job in self.jobs.values_mut() {
            if job.state == (JobState::Failed { diverged: false }) && job.reasons.last().is_some_and(|r| r == CANCELLED)
            {
                job.state = JobState::Cancelled;
                touched.push(job.id.clone());
            }
        }
        touched
    }

    /// Adds a job (no-op if it exists).
    pub fn insert(&mut self, job: Job) {
        if self.jobs.contains_key(&job.id) {
            return;
        }
        let id = job.id.clone();
        self.jobs.insert(id.clone(), job);
        self.reindex(&id);
    }

    /// Puts `id` in the index its state belongs to.
    fn reindex(&mut self, id: &JobId) {
        self.queued.remove(id);
        self.leased.remove(id);
        match self.jobs.get(id).map(|j| &j.state) {
            Some(JobState::Queued) => {
                self.queued.insert(id.clone());
            }
            Some(JobState::Leased { .. }) => {
                self.leased.insert(id.clone());
            }
            _ => {}
        }
    }

    /// A job.
    pub fn get(&self, id: &JobId) -> Option<&Job> {
        self.jobs.get(id)
    }

    /// All jobs in id order.
    pub fn jobs(&self) -> impl Iterator<Item = &Job> {
        self.jobs.values()
    }

    /// Jobs after `after` (all with `None`), in id order.
    pub fn jobs_after<'a>(&'a self, after: Option<&JobId>) -> Box<dyn Iterator<Item = &'a Job> + 'a> {
        match after {
            Some(id) => Box::new(
                self.jobs
                    .range::<JobId, _>((std::ops::Bound::Excluded(id), std::ops::Bound::Unbounded))
                    .map(|(_, j)| j),
            ),
            None => Box::new(self.jobs.values()),
        }
    }

    /// Removes a sweep's jobs; returns them.
    pub fn remove_sweep(&mut self, sweep: &SweepId) -> Vec<Job> {
        let ids: Vec<JobId> = self.jobs.values().filter(|j| &j.sweep == sweep).map(|j| j.id.clone()).collect();
        ids.iter()
            .filter_map(|id| {
                self.queued.remove(id);
                self.leased.remove(id);
                self.jobs.remove(id)
            })
            .collect()
    }

    /// Whether a job is queued or leased.
    pub fn any_open(&self) -> bool {
        !self.queued.is_empty() || !self.leased.is_empty()
    }

    fn job_mut(&mut self, id: &JobId) -> Result<&mut Job, TableError> {
        self.jobs.get_mut(id).ok_or_else(|| TableError::UnknownJob(id.clone()))
    }

    /// Leases the first queued job to `worker` until `now + ttl`.
    pub fn lease(&mut self, worker: &WorkerId, now: Millis, ttl: Millis) -> Option<Job> {
        let id = self.queued.first()?.clone();
        let job = self.jobs.get_mut(&id)?;
        job.attempt = Attempt(job.attempt.0 + 1);
        job.state = JobState::Leased { worker: worker.clone(), attempt: job.attempt, lease_until: now + ttl };
        job.ran = Some(Ran { worker: worker.clone(), started: now, ended: None });
        let out = job.clone();
        self.reindex(&id);
        Some(out)
    }

    /// Checks that `(worker, attempt)` holds the job's lease now.
    pub fn check(&self, id: &JobId, worker: &WorkerId, attempt: Attempt) -> Result<&Job, TableError> {
        let job = self.jobs.get(id).ok_or_else(|| TableError::UnknownJob(id.clone()))?;
        match &job.state {
            JobState::Leased { worker: w, attempt: a, .. } if w == worker && *a == attempt => Ok(job),
            other => Err(TableError::Stale {
                job: id.clone(),
                attempt,
                worker: worker.clone(),
                current: job.attempt,
                state: other.phase().as_str(),
            }),
        }
    }

    /// Renews a lease and records progress.
    pub fn heartbeat(
        &mut self,
        id: &JobId,
        worker: &WorkerId,
        attempt: Attempt,
        progress: (u64, u64),
        now: Millis,
        ttl: Millis,
    ) -> Result<(), TableError> {
        self.check(id, worker, attempt)?;
        let job = self.job_mut(id)?;
        job.progress = progress;
        if let JobState::Leased { lease_until, .. } = &mut job.state {
            *lease_until = now + ttl;
        }
        Ok(())
    }

    /// Records the result of `attempt`, exactly once, at `now`.
    pub fn complete(
        &mut self,
        id: &JobId,
        worker: &WorkerId,
        attempt: Attempt,
        now: Millis,
    ) -> Result<Completion, TableError> {
        if let Some(Job { state: JobState::Succeeded { attempt: done }, .. }) = self.jobs.get(id) {
            if *done == attempt {
                return Ok(Completion::Duplicate);
            }
        }
        self.check(id, worker, attempt)?;
        let job = self.job_mut(id)?;
        job.state = JobState::Succeeded { attempt };
        job.progress.0 = job.progress.1;
        if let Some(ran) = &mut job.ran {
            ran.ended = Some(now);
        }
        self.reindex(id);
        Ok(Completion::Recorded)
    }

    /// A reported failure. Divergence is final (it is the seed's result);
    /// anything else is retried until `max_attempts` failures.
    pub fn fail(
        &mut self,
        id: &JobId,
        worker: &WorkerId,
        attempt: Attempt,
        reason: &str,
        diverged: bool,
    ) -> Result<(), TableError> {
        self.check(id, worker, attempt)?;
        let job = self.job_mut(id)?;
        job.reasons.push(format!("attempt {attempt} on {worker}: {reason}"));
        if diverged {
            job.state = JobState::Failed { diverged: true };
        } else {
            Self::count_failure(job);
        }
        self.reindex(id);
        Ok(())
    }

    /// The worker gives the job back (e.g. on SIGTERM): queued again, with no
    /// failure counted.
    pub fn release(&mut self, id: &JobId, worker: &WorkerId, attempt: Attempt) -> Result<(), TableError> {
        self.check(id, worker, attempt)?;
        self.job_mut(id)?.state = JobState::Queued;
        self.reindex(id);
        Ok(())
    }

    fn count_failure(job: &mut Job) {
        job.failures += 1;
        job.state =
            if job.failures >= job.max_attempts { JobState::Failed { diverged: false } } else { JobState::Queued };
    }

    /// Expires every lease past its time; returns the jobs it touched.
    pub fn expire(&mut self, now: Millis) -> Vec<JobId> {
        let mut touched = Vec::new();
        for id in &self.leased {
            let Some(job) = self.jobs.get_mut(id) else { continue };
            if let JobState::Leased { worker, attempt, lease_until } = &job.state {
                if *lease_until < now {
                    job.reasons.push(format!("attempt {attempt} on {worker}: lease expired"));
                    Self::count_failure(job);
                    touched.push(id.clone());
                }
            }
        }
        for id in &touched {
            self.reindex(id);
        }
        touched
    }

    /// After a coordinator restart: every live lease gets `ttl` from now,
    /// so workers that are still training can reconnect and renew.
    pub fn regrace(&mut self, now: Millis, ttl: Millis) {
        for job in self.jobs.values_mut() {
            if let JobState::Leased { lease_until, .. } = &mut job.state {
                *lease_until = now + ttl;
            }
        }
    }

    /// Cancels a sweep's open jobs; returns them.
    pub fn cancel(&mut self, sweep: &SweepId) -> Vec<JobId> {
        let mut touched = Vec::new();
        for job in self.jobs.values_mut().filter(|j| &j.sweep == sweep && !j.state.is_final()) {
            job.reasons.push(CANCELLED.to_owned());
            job.state = JobState::Cancelled;
            touched.push(job.id.clone());
        }
        for id in &touched {
            self.reindex(id);
        }
        touched
    }
}

#[cfg(test)]
#[path = "jobs_tests.rs"]
mod tests;
