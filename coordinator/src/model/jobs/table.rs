//! [`JobTable`]: every job by id, indexed for leasing and expiry, and the
//! transitions of the state machine its parent module describes.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use super::*;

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
    /// Who holds each leased job, and how many each worker holds.
    holders: HashMap<JobId, WorkerId>,
    held: HashMap<WorkerId, usize>,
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
        self.unlease(id);
        match self.jobs.get(id).map(|j| &j.state) {
            Some(JobState::Queued) => {
                self.queued.insert((rank, id.clone()));
            }
            Some(JobState::Leased { lease_until, worker, .. }) => {
                self.expiry_floor = self.expiry_floor.min(*lease_until);
                self.leased.insert(id.clone());
                *self.held.entry(worker.clone()).or_default() += 1;
                self.holders.insert(id.clone(), worker.clone());
            }
            _ => {}
        }
    }

    /// Takes `id` out of the leased index.
    fn unlease(&mut self, id: &JobId) {
        self.leased.remove(id);
        if let Some(w) = self.holders.remove(id) {
            if let Some(n) = self.held.get_mut(&w) {
                *n -= 1;
                if *n == 0 {
                    self.held.remove(&w);
                }
            }
        }
    }

    /// How many jobs `worker` holds now.
    pub fn held_by(&self, worker: &WorkerId) -> usize {
        self.held.get(worker).copied().unwrap_or(0)
    }

    /// A job.
    pub fn get(&self, id: &JobId) -> Option<&Job> {
        self.jobs.get(id)
    }

    /// All jobs in id order.
    pub fn jobs(&self) -> impl Iterator<Item = &Job> {
        self.jobs.values()
    }

    /// The open jobs: the leased ones, then the queued ones in the order
    /// they will be leased.
    pub fn open_in_order(&self) -> impl Iterator<Item = &Job> {
        let leased = self.leased.iter();
        leased.chain(self.queued.iter().map(|(_, id)| id)).filter_map(|id| self.jobs.get(id))
    }

    /// Removes a sweep's jobs; returns them.
    pub fn remove_sweep(&mut self, sweep: &SweepId) -> Vec<Job> {
        let ids: Vec<JobId> = self.jobs.values().filter(|j| &j.sweep == sweep).map(|j| j.id.clone()).collect();
        ids.iter()
            .filter_map(|id| {
                let rank = self.ranks.remove(id).unwrap_or(u64::MAX);
                self.queued.remove(&(rank, id.clone()));
                self.unlease(id);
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

    /// Leases the first queued job to `worker` until `now + ttl`; but not a
    /// job whose latest attempt failed on this worker while `others_alive()`
    /// says another could take it (asked only when such a job comes first).
    pub fn lease(
        &mut self,
        worker: &WorkerId,
        now: Millis,
        ttl: Millis,
        others_alive: impl FnOnce() -> bool,
    ) -> Option<Job> {
        let failed_here =
            |id: &JobId| self.jobs.get(id).and_then(|j| j.history.last()).is_some_and(|a| a.failed_on(worker));
        let id = match self.queued.iter().position(|(_, id)| !failed_here(id)) {
            Some(0) => self.queued.first()?.1.clone(),
            // Jobs this worker failed come first: another worker should
            // take them, unless none is there.
            first_other => match (first_other, others_alive()) {
                (Some(i), true) => self.queued.iter().nth(i)?.1.clone(),
                (None, true) => return None,
                (_, false) => self.queued.first()?.1.clone(),
            },
        };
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
    /// result); any other failure of the job's is retried until
    /// `max_attempts` failures; a worker's or the coordinator's fault
    /// queues the job again with no failure counted, until it has faulted
    /// on `max_attempts` different workers: then the job is the common
    /// cause, and that counts.
    pub fn fail(
        &mut self,
        id: &JobId,
        worker: &WorkerId,
        attempt: Attempt,
        failure: &Failure,
        now: Millis,
    ) -> Result<(), TableError> {
        self.check(id, worker, attempt)?;
        let job = self.job_mut(id)?;
        let reason = failure.reason.clone();
        let how = match (failure.diverged, failure.blame) {
            (true, _) => Ending::Diverged { reason },
            (false, Blame::Job) => Ending::Failed { reason },
            (false, by) => Ending::Faulted { by, reason },
        };
        let shown = if matches!(how, Ending::Faulted { .. }) { how.describe() } else { failure.reason.clone() };
        job.reasons.push(format!("attempt {attempt} on {worker}: {shown}"));
        let faulted = matches!(how, Ending::Faulted { .. });
        attempts::end(&mut job.history, attempt, now, how);
        if failure.diverged {
            job.state = JobState::Failed { diverged: true };
        } else if faulted && Self::faulted_workers(job) < job.max_attempts as usize {
            job.state = JobState::Queued;
        } else {
            Self::count_failure(job);
        }
        self.reindex(id);
        Ok(())
    }

    /// How many different workers a job faulted on.
    fn faulted_workers(job: &Job) -> usize {
        let on: BTreeSet<&WorkerId> = job
            .history
            .iter()
            .filter(|a| matches!(&a.ended, Some(Ended { how: Ending::Faulted { .. }, .. })))
            .map(|a| &a.worker)
            .collect();
        on.len()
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
        for id in &self.leased {
            if let Some(JobState::Leased { lease_until, .. }) = self.jobs.get_mut(id).map(|j| &mut j.state) {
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
