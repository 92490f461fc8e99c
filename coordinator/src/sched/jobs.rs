//! The job table: every job's lifecycle as a plain state machine, with time
//! passed in and no I/O, so it is tested without a socket or a clock.
//!
//! `Queued → Leased { worker, attempt, lease_until } → Succeeded | Failed`.
//! Each lease gets a new, higher attempt number, and every report must
//! carry the current one: that fences zombie workers, whose late reports are
//! refused and change nothing. A lease that is not renewed expires; the job
//! is queued again (to resume from its last checkpoint) until it has failed
//! `max_attempts` times. A completion is recorded once; a retried report of
//! the same attempt is acknowledged without effect.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::sched::ids::{Attempt, JobId, SweepId, WorkerId};

/// Milliseconds since the Unix epoch.
pub type Millis = u64;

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
}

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
    /// The state's name.
    pub fn name(&self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Leased { .. } => "leased",
            JobState::Succeeded { .. } => "succeeded",
            JobState::Failed { diverged: true } => "diverged",
            JobState::Failed { diverged: false } => "failed",
        }
    }

    /// Succeeded or failed.
    pub fn is_final(&self) -> bool {
        matches!(self, JobState::Succeeded { .. } | JobState::Failed { .. })
    }
}

/// All jobs, by id (ids sort in submission then grid order), with indexes
/// of the queued and the leased ones, so leasing and expiry cost
/// O(log n) and O(leased) rather than a scan of every job.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JobTable {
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
                state: other.name(),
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

    /// Records the result of `attempt`, exactly once.
    pub fn complete(&mut self, id: &JobId, worker: &WorkerId, attempt: Attempt) -> Result<Completion, TableError> {
        if let Some(Job { state: JobState::Succeeded { attempt: done }, .. }) = self.jobs.get(id) {
            if *done == attempt {
                return Ok(Completion::Duplicate);
            }
        }
        self.check(id, worker, attempt)?;
        let job = self.job_mut(id)?;
        job.state = JobState::Succeeded { attempt };
        job.progress.0 = job.progress.1;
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
            job.reasons.push("cancelled".to_owned());
            job.state = JobState::Failed { diverged: false };
            touched.push(job.id.clone());
        }
        for id in &touched {
            self.reindex(id);
        }
        touched
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TTL: Millis = 15_000;

    fn table(n: usize, max_attempts: u32) -> JobTable {
        let sweep = SweepId::from("s");
        JobTable::from_jobs((0..n).map(|i| Job {
            id: JobId::of(&sweep, i),
            sweep: sweep.clone(),
            state: JobState::Queued,
            attempt: Attempt(0),
            failures: 0,
            max_attempts,
            reasons: vec![],
            progress: (0, 100),
        }))
    }

    fn w(s: &str) -> WorkerId {
        WorkerId::from(s)
    }

    #[test]
    fn lease_heartbeat_complete_once() {
        let mut t = table(2, 3);
        let a = t.lease(&w("a"), 0, TTL).unwrap();
        let b = t.lease(&w("b"), 0, TTL).unwrap();
        assert_ne!(a.id, b.id);
        assert!(t.lease(&w("c"), 0, TTL).is_none());
        assert_eq!(a.attempt, Attempt(1));
        t.heartbeat(&a.id, &w("a"), Attempt(1), (50, 100), 10_000, TTL).unwrap();
        // Renewed to 25 s: not expired at 20 s.
        assert!(t.expire(20_000).iter().all(|j| j != &a.id));
        assert_eq!(t.complete(&a.id, &w("a"), Attempt(1)), Ok(Completion::Recorded));
        assert_eq!(t.complete(&a.id, &w("a"), Attempt(1)), Ok(Completion::Duplicate));
        assert_eq!(t.get(&a.id).unwrap().state, JobState::Succeeded { attempt: Attempt(1) });
        // The other worker may not complete a job it never held.
        assert!(matches!(t.complete(&a.id, &w("b"), Attempt(2)), Err(TableError::Stale { .. })));
    }

    #[test]
    fn expiry_requeues_with_a_new_attempt_and_fences_the_zombie() {
        let mut t = table(1, 3);
        let j = t.lease(&w("a"), 0, TTL).unwrap();
        assert_eq!(t.expire(TTL + 1), vec![j.id.clone()]);
        assert_eq!(t.get(&j.id).unwrap().state, JobState::Queued);
        let again = t.lease(&w("b"), TTL + 2, TTL).unwrap();
        assert_eq!(again.attempt, Attempt(2));
        // The zombie (attempt 1) wakes up: every report is refused.
        let before = t.clone();
        assert!(t.heartbeat(&j.id, &w("a"), Attempt(1), (99, 100), TTL + 3, TTL).is_err());
        assert!(t.complete(&j.id, &w("a"), Attempt(1)).is_err());
        assert!(t.fail(&j.id, &w("a"), Attempt(1), "x", false).is_err());
        assert!(t.release(&j.id, &w("a"), Attempt(1)).is_err());
        assert_eq!(t, before, "stale reports change nothing");
        assert_eq!(t.complete(&j.id, &w("b"), Attempt(2)), Ok(Completion::Recorded));
    }

    #[test]
    fn max_attempts_then_failed_with_every_reason_and_divergence_is_final() {
        let mut t = table(2, 2);
        let j = t.lease(&w("a"), 0, TTL).unwrap();
        t.fail(&j.id, &w("a"), Attempt(1), "disk full", false).unwrap();
        let j2 = t.lease(&w("a"), 1, TTL).unwrap();
        assert_eq!(j2.id, j.id);
        assert_eq!(t.expire(1 + TTL + 1), vec![j.id.clone()]);
        let job = t.get(&j.id).unwrap();
        assert_eq!(job.state, JobState::Failed { diverged: false });
        assert_eq!(job.reasons.len(), 2);
        assert!(job.reasons[0].contains("disk full") && job.reasons[1].contains("lease expired"));

        let d = t.lease(&w("a"), 2, TTL).unwrap();
        t.fail(&d.id, &w("a"), d.attempt, "training diverged", true).unwrap();
        assert_eq!(t.get(&d.id).unwrap().state, JobState::Failed { diverged: true });
        assert!(!t.any_open());
    }

    #[test]
    fn release_requeues_without_a_failure_and_regrace_extends_leases() {
        let mut t = table(1, 1);
        let j = t.lease(&w("a"), 0, TTL).unwrap();
        t.release(&j.id, &w("a"), Attempt(1)).unwrap();
        assert_eq!(t.get(&j.id).unwrap().failures, 0);
        let j = t.lease(&w("a"), 0, TTL).unwrap();
        // Coordinator down for a minute, then restarted: leases get a grace.
        t.regrace(60_000, TTL);
        assert!(t.expire(60_000 + TTL - 1).is_empty());
        assert_eq!(t.expire(60_000 + TTL + 1), vec![j.id]);
    }

    #[test]
    fn cancel_closes_open_jobs_of_the_sweep() {
        let mut t = table(3, 3);
        let j = t.lease(&w("a"), 0, TTL).unwrap();
        t.complete(&j.id, &w("a"), j.attempt).unwrap();
        assert_eq!(t.cancel(&SweepId::from("s")).len(), 2);
        assert!(!t.any_open());
        assert!(t.lease(&w("a"), 0, TTL).is_none());
    }
}
