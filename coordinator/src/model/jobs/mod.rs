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

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::model::attempts::{self, Attempted, Ending, LegacyRan};
use crate::model::ids::{Attempt, JobId, Millis, SweepId, WorkerId};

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

/// All jobs, by id, with indexes of the queued and the leased ones, so
/// leasing and expiry cost O(log n) and O(leased) rather than a scan of
/// every job, and expiry O(1) until a lease may be due. Queued jobs are
/// leased in the order they were added (ids are content keys, whose order
/// means nothing), or in the order [`JobTable::rank`] gives after a
/// restart.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct JobTable {
    jobs: BTreeMap<JobId, Job>,
    queued: BTreeSet<(u64, JobId)>,
    leased: BTreeSet<JobId>,
    /// No lease ends before this ([`JobTable::expire`] skips its scan until
    /// then): lowered wherever a lease's end is set, raised only by a scan.
    /// The lease ticker runs four times a second under the scheduler's lock,
    /// and a scan of 1,000 leases among 60,000 jobs takes 0.14 to 0.20 ms
    /// even with warm caches (README, "Load").
    expiry_floor: Millis,
    /// Each job's place in the lease order.
    ranks: HashMap<JobId, u64>,
    next_rank: u64,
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

    /// Adds a job (no-op if it exists), last in the lease order.
    pub fn insert(&mut self, job: Job) {
        if self.jobs.contains_key(&job.id) {
            return;
        }
        let id = job.id.clone();
        self.jobs.insert(id.clone(), job);
        self.ranks.insert(id.clone(), self.next_rank);
        self.next_rank += 1;
        self.reindex(&id);
    }

    /// Leases jobs in `order` (its unknown ids skipped), then the rest as
    /// they were: a restart restores the order of the grids.
    pub fn rank<'a>(&mut self, order: impl IntoIterator<Item = &'a JobId>) {
        let mut ranks = HashMap::with_capacity(self.jobs.len());
        for id in order.into_iter().filter(|id| self.jobs.contains_key(*id)) {
            let next = ranks.len() as u64;
            ranks.entry(id.clone()).or_insert(next);
        }
        let mut rest: Vec<(u64, JobId)> =
            self.ranks.iter().filter(|(id, _)| !ranks.contains_key(*id)).map(|(id, r)| (*r, id.clone())).collect();
        rest.sort();
        for (_, id) in rest {
            let next = ranks.len() as u64;
            ranks.insert(id, next);
        }
        self.next_rank = ranks.len() as u64;
        self.ranks = ranks;
        self.queued = self.queued.iter().map(|(_, id)| (self.ranks[id], id.clone())).collect();
    }

    /// Puts `id` in the index its state belongs to.
    fn reindex(&mut self, id: &JobId) {
        let rank = self.ranks.get(id).copied().unwrap_or(u64::MAX);
        self.queued.remove(&(rank, id.clone()));
        self.leased.remove(id);
        match self.jobs.get(id).map(|j| &j.state) {
            Some(JobState::Queued) => {
                self.queued.insert((rank, id.clone()));
            }
            Some(JobState::Leased { lease_until, .. }) => {
                self.expiry_floor = self.expiry_floor.min(*lease_until);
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

    /// Removes a sweep's jobs; returns them.
    pub fn remove_sweep(&mut self, sweep: &SweepId) -> Vec<Job> {
        let ids: Vec<JobId> = self.jobs.values().filter(|j| &j.sweep == sweep).map(|j| j.id.clone()).collect();
        ids.iter()
            .filter_map(|id| {
                let rank = self.ranks.remove(id).unwrap_or(u64::MAX);
                self.queued.remove(&(rank, id.clone()));
                self.leased.remove(id);
                self.jobs.remove(id)
            })
            .collect()
    }

    /// How many jobs are leased.
    pub fn leased_count(&self) -> usize {
        self.leased.len()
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
        let (_, id) = self.queued.first()?.clone();
        let job = self.jobs.get_mut(&id)?;
        job.attempt = Attempt(job.attempt.0 + 1);
        job.state = JobState::Leased { worker: worker.clone(), attempt: job.attempt, lease_until: now + ttl };
        attempts::begin(&mut job.history, job.attempt, worker, now);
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
        // Later than before but for a clock set back.
        self.expiry_floor = self.expiry_floor.min(now + ttl);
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
        attempts::end(&mut job.history, attempt, now, Ending::Succeeded);
        self.reindex(id);
        Ok(Completion::Recorded)
    }

    /// A failure reported at `now`. Divergence is final (it is the seed's
    /// result); anything else is retried until `max_attempts` failures.
    pub fn fail(
        &mut self,
        id: &JobId,
        worker: &WorkerId,
        attempt: Attempt,
        reason: &str,
        diverged: bool,
        now: Millis,
    ) -> Result<(), TableError> {
        self.check(id, worker, attempt)?;
        let job = self.job_mut(id)?;
        job.reasons.push(format!("attempt {attempt} on {worker}: {reason}"));
        let reason = reason.to_owned();
        let how = if diverged { Ending::Diverged { reason } } else { Ending::Failed { reason } };
        attempts::end(&mut job.history, attempt, now, how);
        if diverged {
            job.state = JobState::Failed { diverged: true };
        } else {
            Self::count_failure(job);
        }
        self.reindex(id);
        Ok(())
    }

    /// The worker gives the job back at `now` (e.g. on SIGTERM): queued
    /// again, with no failure counted.
    pub fn release(&mut self, id: &JobId, worker: &WorkerId, attempt: Attempt, now: Millis) -> Result<(), TableError> {
        self.check(id, worker, attempt)?;
        let job = self.job_mut(id)?;
        job.state = JobState::Queued;
        attempts::end(&mut job.history, attempt, now, Ending::GivenBack);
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
        if now <= self.expiry_floor {
            debug_assert!(self.lease_ends().all(|end| end >= now), "a lease ends before the expiry floor");
            return Vec::new();
        }
        let mut touched = Vec::new();
        let mut floor = Millis::MAX;
        for id in &self.leased {
            let Some(job) = self.jobs.get_mut(id) else { continue };
            if let JobState::Leased { worker, attempt, lease_until } = &job.state {
                if *lease_until < now {
                    job.reasons.push(format!("attempt {attempt} on {worker}: lease expired"));
                    attempts::end(&mut job.history, *attempt, now, Ending::Expired);
                    Self::count_failure(job);
                    touched.push(id.clone());
                } else {
                    floor = floor.min(*lease_until);
                }
            }
        }
        self.expiry_floor = floor;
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
        self.expiry_floor = self.expiry_floor.min(now + ttl);
    }

    /// When each lease ends.
    fn lease_ends(&self) -> impl Iterator<Item = Millis> + '_ {
        self.leased.iter().filter_map(|id| match self.jobs.get(id).map(|j| &j.state) {
            Some(JobState::Leased { lease_until, .. }) => Some(*lease_until),
            _ => None,
        })
    }

    /// Cancels the open jobs among `ids` at `now`, recording `reason`;
    /// returns the jobs it closed.
    pub fn close(&mut self, ids: &[JobId], reason: &str, now: Millis) -> Vec<JobId> {
        let mut touched = Vec::new();
        for id in ids {
            let Some(job) = self.jobs.get_mut(id).filter(|j| !j.state.is_final()) else { continue };
            job.reasons.push(reason.to_owned());
            if let JobState::Leased { attempt, .. } = job.state {
                attempts::end(&mut job.history, attempt, now, Ending::Cancelled);
            }
            job.state = JobState::Cancelled;
            touched.push(id.clone());
        }
        for id in &touched {
            self.reindex(id);
        }
        touched
    }

    /// Queues job `id` again if it is cancelled, recording `why`; returns
    /// whether it was.
    pub fn requeue_cancelled(&mut self, id: &JobId, why: &str) -> bool {
        self.get(id).is_some_and(|j| j.state == JobState::Cancelled) && self.requeue(id, false, why).is_some()
    }

    /// Queues failed, cancelled or (with `diverged`) diverged job `id`
    /// again, with a fresh attempt budget: its failures are forgotten, its
    /// reasons and history kept, and `why` added to its reasons. Attempt
    /// numbers go on rising, so every earlier attempt's reports stay
    /// fenced. Returns the state it left, or `None` if it was not one of
    /// those.
    pub fn requeue(&mut self, id: &JobId, diverged: bool, why: &str) -> Option<JobState> {
        let job = self.jobs.get_mut(id)?;
        let was = job.state.clone();
        let retried = match job.state {
            JobState::Failed { diverged: d } => !d || diverged,
            JobState::Cancelled => true,
            _ => false,
        };
        if !retried {
            return None;
        }
        if was == (JobState::Failed { diverged: true }) {
            // Its checkpoints retired with the divergence: it starts afresh.
            job.progress.0 = 0;
        }
        job.state = JobState::Queued;
        job.failures = 0;
        job.reasons.push(why.to_owned());
        self.reindex(id);
        Some(was)
    }
}

#[cfg(test)]
mod tests;
