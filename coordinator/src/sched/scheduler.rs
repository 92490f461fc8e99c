//! The coordinator's state: the job table in memory, written through to the
//! store on every transition, plus the worker registry. Every method takes
//! the current time, so the whole scheduler runs in tests without a clock
//! or a socket; the gRPC service is a thin adapter over it.
//!
//! Every transition that matters after a crash (submit, register,
//! checkpoint, result, failure, release, expiry, cancel, and a "done"
//! answer) is flushed to disk before it is acknowledged, outside the table's
//! lock, so concurrent requests share one fsync. Heartbeats and leases are
//! not flushed: a lost renewal is harmless, since a restart gives every live
//! lease a fresh grace period, and a lost lease only means the job is queued
//! again; its worker learns at its next heartbeat that the lease is gone and
//! stops, and no result ever depends on an unflushed lease.

use std::collections::HashMap;
use std::sync::Mutex;

use worker::JobSpec;

use crate::sched::ids::{Attempt, JobId, SweepId, WorkerId};
use crate::sched::jobs::{Completion, Job, JobState, JobTable, Millis, TableError};
use crate::sched::runs::{self, Detail, SweepData};
use crate::sched::store::{JobResult, Store, StoreError, StoredCheckpoint, WorkerRecord};
use crate::sched::sweep_file::{SweepError, SweepFile};

/// Why a request was refused.
#[derive(Debug, thiserror::Error)]
pub enum CoordError {
    /// Malformed input; names the field.
    #[error("invalid `{field}`: {reason}")]
    Invalid {
        /// The field.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// A sweep file was refused.
    #[error(transparent)]
    Sweep(#[from] SweepError),
    /// The worker speaks another protocol version.
    #[error("protocol version {got} is not supported (this coordinator speaks {want})")]
    Version {
        /// The worker's.
        got: u32,
        /// Ours.
        want: u32,
    },
    /// A report from an attempt that does not hold the job.
    #[error(transparent)]
    Table(#[from] TableError),
    /// Unknown worker or sweep.
    #[error("unknown {what} `{id}`")]
    NotFound {
        /// What kind of thing.
        what: &'static str,
        /// Its id.
        id: String,
    },
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Heartbeat-dirty rows written per lock acquisition by [`Coordinator::tick`].
const DIRTY_BATCH: usize = 32;

/// The answer to a lease request.
#[derive(Debug, Clone, PartialEq)]
pub enum LeaseReply {
    /// A job to run.
    Job {
        /// The job row after leasing.
        job: Job,
        /// Its spec.
        spec: Box<JobSpec>,
        /// Whether a checkpoint exists to resume from.
        has_checkpoint: bool,
    },
    /// Nothing to do now; leased jobs may come back.
    Wait,
    /// Every job is final.
    Done,
}

/// One progress report inside a heartbeat.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaseProgress {
    /// The job.
    pub job: JobId,
    /// The reporter's attempt.
    pub attempt: Attempt,
    /// Steps done (training then test).
    pub step: u64,
    /// Steps in all.
    pub total: u64,
}

/// A status snapshot.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    /// `(sweep id, name, cancelled)`.
    pub sweeps: Vec<(SweepId, String, bool)>,
    /// Jobs with their `(w_j, seed)`.
    pub jobs: Vec<(Job, f64, u64)>,
    /// Workers heard from within three lease times.
    pub workers_alive: u32,
    /// Seconds to finish at the rate seen since the coordinator started.
    pub eta_seconds: Option<f64>,
}

struct Inner {
    table: JobTable,
    specs: HashMap<JobId, JobSpec>,
    workers: HashMap<WorkerId, WorkerRecord>,
    next_worker: u64,
    /// Jobs whose progress changed in memory only (heartbeats).
    dirty: std::collections::HashSet<JobId>,
    /// When this process opened the store, and the steps done by then.
    opened: (Millis, u64),
}

/// The coordinator's state.
pub struct Coordinator {
    store: Store,
    inner: Mutex<Inner>,
    /// Lease time to live, ms.
    pub lease_ttl: Millis,
}

impl Coordinator {
    /// Loads everything from `store`; live leases get a fresh `lease_ttl`
    /// from `now`, so workers that outlived a coordinator restart keep them.
    pub fn open(store: Store, lease_ttl: Millis, now: Millis) -> Result<Self, CoordError> {
        let mut table = JobTable::from_jobs(store.jobs()?);
        table.regrace(now, lease_ttl);
        store.put_jobs(table.jobs())?;
        let mut specs = HashMap::new();
        for sweep in store.sweeps()? {
            for (i, spec) in sweep.jobs.iter().enumerate() {
                specs.insert(JobId::of(&sweep.id, i), spec.clone());
            }
        }
        let workers: HashMap<_, _> = store.workers()?.into_iter().map(|w| (w.id.clone(), w)).collect();
        let next_worker = workers.len() as u64 + 1;
        let done: u64 = table.jobs().map(|j| j.progress.0.min(j.progress.1)).sum();
        let inner =
            Mutex::new(Inner { table, specs, workers, next_worker, dirty: Default::default(), opened: (now, done) });
        store.event(&format!("coordinator started at {now}"))?;
        Ok(Self { store, inner, lease_ttl })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A panic while holding the lock cannot leave the table half-updated
        // (each transition is one assignment), so poisoning is ignored.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The store, for read-only queries.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// Validates and stores a sweep; idempotent for the same content.
    pub fn submit(&self, toml_text: &str) -> Result<(SweepId, usize, bool), CoordError> {
        let sweep = SweepFile::parse(toml_text)?.into_sweep()?;
        let mut inner = self.lock();
        if self.store.sweep(&sweep.id)?.is_some() {
            return Ok((sweep.id, sweep.jobs.len(), false));
        }
        let jobs: Vec<Job> = (0..sweep.jobs.len())
            .map(|i| Job {
                id: JobId::of(&sweep.id, i),
                sweep: sweep.id.clone(),
                state: JobState::Queued,
                attempt: Attempt(0),
                failures: 0,
                max_attempts: sweep.file.max_attempts,
                reasons: vec![],
                progress: (0, sweep.jobs[i].train_steps + sweep.jobs[i].test_steps),
            })
            .collect();
        self.store.put_sweep(&sweep, &jobs)?;
        for (job, spec) in jobs.iter().zip(&sweep.jobs) {
            inner.specs.insert(job.id.clone(), spec.clone());
            inner.table.insert(job.clone());
        }
        self.store.event(&format!("sweep {} submitted: {} jobs", sweep.id, jobs.len()))?;
        drop(inner);
        self.store.flush()?;
        Ok((sweep.id, jobs.len(), true))
    }

    /// Registers a worker speaking `protocol_version`.
    pub fn register(
        &self,
        protocol_version: u32,
        hostname: &str,
        slots: u32,
        now: Millis,
    ) -> Result<WorkerId, CoordError> {
        if protocol_version != proto::PROTOCOL_VERSION {
            return Err(CoordError::Version { got: protocol_version, want: proto::PROTOCOL_VERSION });
        }
        if slots == 0 {
            return Err(CoordError::Invalid { field: "slots".into(), reason: "must be at least 1".into() });
        }
        let mut inner = self.lock();
        let id = WorkerId(format!("w{:04}-{}", inner.next_worker, sanitize(hostname)));
        inner.next_worker += 1;
        let rec = WorkerRecord { id: id.clone(), hostname: hostname.to_owned(), slots, last_seen: now };
        self.store.put_worker(&rec)?;
        inner.workers.insert(id.clone(), rec);
        drop(inner);
        self.store.flush()?;
        Ok(id)
    }

    fn touch(&self, inner: &mut Inner, worker: &WorkerId, now: Millis) -> Result<(), CoordError> {
        let w = inner
            .workers
            .get_mut(worker)
            .ok_or_else(|| CoordError::NotFound { what: "worker", id: worker.0.clone() })?;
        w.last_seen = now;
        Ok(())
    }

    /// Renews the worker's leases; returns those it must stop. Only memory
    /// changes: the renewed rows are written by the next [`Coordinator::tick`].
    pub fn heartbeat(
        &self,
        worker: &WorkerId,
        leases: &[LeaseProgress],
        now: Millis,
    ) -> Result<Vec<(JobId, Attempt)>, CoordError> {
        let mut inner = self.lock();
        self.touch(&mut inner, worker, now)?;
        let mut revoked = Vec::new();
        for l in leases {
            match inner.table.heartbeat(&l.job, worker, l.attempt, (l.step, l.total), now, self.lease_ttl) {
                Ok(()) => {
                    inner.dirty.insert(l.job.clone());
                }
                Err(_) => revoked.push((l.job.clone(), l.attempt)),
            }
        }
        Ok(revoked)
    }

    /// Leases the next queued job to `worker`.
    pub fn lease(&self, worker: &WorkerId, now: Millis) -> Result<LeaseReply, CoordError> {
        let mut inner = self.lock();
        self.touch(&mut inner, worker, now)?;
        let Some(job) = inner.table.lease(worker, now, self.lease_ttl) else {
            let reply = if inner.table.any_open() { LeaseReply::Wait } else { LeaseReply::Done };
            drop(inner);
            // "Done" may rest on a completion another request has not made
            // durable yet: flush before a worker exits on it.
            self.store.flush()?;
            return Ok(reply);
        };
        self.store.put_jobs([&job])?;
        let spec = inner
            .specs
            .get(&job.id)
            .cloned()
            .map(Box::new)
            .ok_or_else(|| CoordError::NotFound { what: "job spec", id: job.id.0.clone() })?;
        let has_checkpoint = self.store.checkpoint(&job.id)?.is_some();
        tracing::debug!(job = %job.id, attempt = %job.attempt, %worker, "leased");
        Ok(LeaseReply::Job { job, spec, has_checkpoint })
    }

    /// Stores a checkpoint uploaded by the lease holder.
    pub fn put_checkpoint(
        &self,
        worker: &WorkerId,
        job: &JobId,
        attempt: Attempt,
        step: u64,
        files: &[(String, Vec<u8>)],
    ) -> Result<(), CoordError> {
        let inner = self.lock();
        let row = inner.table.check(job, worker, attempt)?.clone();
        self.store.put_checkpoint(&row, step, files)?;
        drop(inner);
        self.store.flush()?;
        Ok(())
    }

    /// The newest checkpoint, for the lease holder resuming the job.
    pub fn checkpoint(
        &self,
        worker: &WorkerId,
        job: &JobId,
        attempt: Attempt,
    ) -> Result<Option<StoredCheckpoint>, CoordError> {
        let inner = self.lock();
        inner.table.check(job, worker, attempt)?;
        Ok(self.store.checkpoint(job)?)
    }

    /// Records a job's result, exactly once.
    pub fn complete(
        &self,
        worker: &WorkerId,
        job: &JobId,
        attempt: Attempt,
        result: &JobResult,
    ) -> Result<Completion, CoordError> {
        let mut inner = self.lock();
        let done = inner.table.complete(job, worker, attempt)?;
        if done == Completion::Recorded {
            let row =
                inner.table.get(job).cloned().ok_or_else(|| CoordError::NotFound { what: "job", id: job.0.clone() })?;
            self.store.put_result(&row, result)?;
            self.store.event(&format!("job {job} attempt {attempt} succeeded"))?;
            drop(inner);
            self.store.flush()?;
        }
        Ok(done)
    }

    /// Records a failed attempt.
    pub fn fail(
        &self,
        worker: &WorkerId,
        job: &JobId,
        attempt: Attempt,
        reason: &str,
        diverged: bool,
    ) -> Result<(), CoordError> {
        let mut inner = self.lock();
        inner.table.fail(job, worker, attempt, reason, diverged)?;
        self.store.put_jobs(inner.table.get(job))?;
        self.store.event(&format!("job {job} attempt {attempt} failed: {reason}"))?;
        drop(inner);
        self.store.flush()?;
        Ok(())
    }

    /// The holder gives a job back.
    pub fn release(&self, worker: &WorkerId, job: &JobId, attempt: Attempt) -> Result<(), CoordError> {
        let mut inner = self.lock();
        inner.table.release(job, worker, attempt)?;
        self.store.put_jobs(inner.table.get(job))?;
        drop(inner);
        self.store.flush()?;
        Ok(())
    }

    /// Cancels a sweep's open jobs.
    pub fn cancel(&self, sweep: &SweepId) -> Result<usize, CoordError> {
        let mut inner = self.lock();
        if self.store.sweep(sweep)?.is_none() {
            return Err(CoordError::NotFound { what: "sweep", id: sweep.0.clone() });
        }
        let touched = inner.table.cancel(sweep);
        self.store.put_jobs(touched.iter().filter_map(|id| inner.table.get(id)))?;
        self.store.event(&format!("sweep {sweep} cancelled: {} open jobs closed", touched.len()))?;
        drop(inner);
        self.store.flush()?;
        Ok(touched.len())
    }

    /// Expires leases past their time, and writes the rows heartbeats
    /// changed since the last tick (without a flush).
    pub fn tick(&self, now: Millis) -> Result<usize, CoordError> {
        let mut inner = self.lock();
        let touched = inner.table.expire(now);
        let dirty: Vec<JobId> = inner.dirty.drain().filter(|id| !touched.contains(id)).collect();
        self.store.put_jobs(touched.iter().filter_map(|id| inner.table.get(id)))?;
        // Heartbeat-renewed rows only carry progress for status readers, and
        // there can be thousands: write them a few at a time, taking the
        // lock afresh for each batch (so each row is current when written)
        // instead of stalling every RPC for the whole batch.
        for batch in dirty.chunks(DIRTY_BATCH) {
            drop(inner);
            inner = self.lock();
            self.store.put_jobs(batch.iter().filter_map(|id| inner.table.get(id)))?;
        }
        if !touched.is_empty() {
            for id in &touched {
                self.store.event(&format!("job {id}: lease expired"))?;
            }
            drop(inner);
            self.store.flush()?;
        }
        Ok(touched.len())
    }

    /// A sweep's runs as stored, with their states from the live table.
    pub fn results(&self, sweep: Option<&SweepId>, detail: Detail) -> Result<SweepData, CoordError> {
        let sweeps = self.store.sweeps()?;
        let chosen = runs::pick(&sweeps, sweep)?;
        let jobs: Vec<Job> = self.lock().table.jobs().filter(|j| j.sweep == chosen.id).cloned().collect();
        runs::collect(&self.store, chosen, &jobs, detail)
    }

    /// Sweeps, jobs and live workers, optionally for one sweep.
    pub fn snapshot(&self, sweep: Option<&SweepId>, now: Millis) -> Result<Snapshot, CoordError> {
        let inner = self.lock();
        let sweeps: Vec<_> = self
            .store
            .sweeps()?
            .into_iter()
            .filter(|s| sweep.is_none_or(|id| &s.id == id))
            .map(|s| {
                let cancelled =
                    inner.table.jobs().any(|j| j.sweep == s.id && j.reasons.last().is_some_and(|r| r == "cancelled"));
                (s.id, s.file.name, cancelled)
            })
            .collect();
        if let Some(id) = sweep {
            if sweeps.is_empty() {
                return Err(CoordError::NotFound { what: "sweep", id: id.0.clone() });
            }
        }
        let jobs = inner
            .table
            .jobs()
            .filter(|j| sweep.is_none_or(|id| &j.sweep == id))
            .map(|j| {
                let (w_j, seed) = inner.specs.get(&j.id).map_or((f64::NAN, 0), |s| (s.w_j, s.seed));
                (j.clone(), w_j, seed)
            })
            .collect();
        let horizon = 3 * self.lease_ttl;
        let workers_alive =
            inner.workers.values().filter(|w| now.saturating_sub(w.last_seen) <= horizon).count() as u32;
        let (mut done, mut left) = (0u64, 0u64);
        for j in inner.table.jobs() {
            done += j.progress.0.min(j.progress.1);
            if !j.state.is_final() {
                left += j.progress.1.saturating_sub(j.progress.0);
            }
        }
        let (t0, done0) = inner.opened;
        let rate = done.saturating_sub(done0) as f64 / (now.saturating_sub(t0).max(1) as f64 / 1000.0);
        let eta_seconds = (rate > 0.0).then(|| left as f64 / rate);
        Ok(Snapshot { sweeps, jobs, workers_alive, eta_seconds })
    }
}

fn sanitize(host: &str) -> String {
    let s: String = host.chars().filter(|c| c.is_ascii_alphanumeric() || *c == '-').take(32).collect();
    if s.is_empty() {
        "host".into()
    } else {
        s
    }
}

#[cfg(test)]
#[path = "scheduler_tests.rs"]
mod tests;
