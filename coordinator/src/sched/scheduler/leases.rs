//! The transitions workers drive: register and authenticate, heartbeat,
//! lease, complete, fail and release, and the lease ticker's expiry. A
//! child module of `scheduler`, so it reads `Inner` without widening it.

use super::*;

/// The most job slots a worker may register (our choice): far past any
/// machine's cores, and a bound on what one registration may claim.
pub const MAX_SLOTS: u32 = 1024;

/// The longest hostname a worker may register, in bytes: a DNS name's.
pub const MAX_HOSTNAME_BYTES: usize = 253;

impl Scheduler {
    /// Registers a worker; returns its public id and the secret key of its
    /// session ([`crate::model::worker_keys`]).
    pub fn register(&self, hostname: &str, slots: u32, now: Millis) -> Result<(WorkerId, SessionKey), CoordError> {
        if !(1..=MAX_SLOTS).contains(&slots) {
            let reason = format!("{slots} is not in 1..={MAX_SLOTS}");
            return Err(CoordError::Invalid { field: "slots".into(), reason });
        }
        if hostname.len() > MAX_HOSTNAME_BYTES {
            let reason = format!("{} bytes, at most {MAX_HOSTNAME_BYTES}", hostname.len());
            return Err(CoordError::Invalid { field: "hostname".into(), reason });
        }
        // Shown in status and on the dashboard: nothing that reorders or
        // rewrites what is around it.
        if hostname.chars().any(|c| c.is_control() || crate::model::sweep_file::is_bidi_control(c)) {
            let reason = "holds a control or bidirectional control character".into();
            return Err(CoordError::Invalid { field: "hostname".into(), reason });
        }
        lock(&self.registrations)
            .admit(now)
            .map_err(|retry_ms| CoordError::Busy { what: "registrations", retry_ms })?;
        // Random, so ids never collide across restarts; the session key,
        // not the id, is what lets a client act as the worker.
        let id = WorkerId(format!("w-{:032x}-{}", rand::random::<u128>(), sanitize(hostname)));
        let key = SessionKey::random();
        let rec = WorkerRecord {
            id: id.clone(),
            hostname: hostname.to_owned(),
            slots,
            last_seen: now,
            session_digest: key.digest(),
        };
        self.lock().workers.insert(id.clone(), rec.clone());
        self.sessions.bind(id.clone(), &rec.session_digest);
        self.store.put_worker(&rec)?;
        self.store.flush()?;
        Ok((id, key))
    }

    /// Whether `key` is the session key of `worker`. Memory only, and
    /// never waits for the table lock ([`Sessions`]).
    pub fn authenticate(&self, worker: &WorkerId, key: Option<&str>) -> Result<(), CoordError> {
        let digest = self.sessions.digest(worker).ok_or_else(|| not_found("worker", &worker.0))?;
        Ok(worker_keys::check(&worker.0, &digest, key)?)
    }

    fn touch(inner: &mut Inner, worker: &WorkerId, now: Millis) -> Result<(), CoordError> {
        let w = inner.workers.get_mut(worker).ok_or_else(|| not_found("worker", &worker.0))?;
        w.last_seen = now;
        Ok(())
    }

    /// Renews the worker's leases; returns those it must stop, and how many
    /// episodes each renewed one's live curve holds. Only memory changes:
    /// the renewed rows are written by the next [`Scheduler::tick`].
    pub fn heartbeat(&self, worker: &WorkerId, leases: &[LeaseProgress], now: Millis) -> Result<Beat, CoordError> {
        let mut inner = self.lock();
        Self::touch(&mut inner, worker, now)?;
        // All or nothing: a report that cannot be true renews no lease.
        for l in leases {
            let train_steps = inner.specs.get(&l.job).map_or(u64::MAX, |s| s.train_steps);
            live::check(l.episodes, l.first, &l.recent, train_steps)?;
            if let Some(s) = inner.specs.get(&l.job) {
                let budget = s.train_steps + s.test_steps;
                if l.step > budget || l.total > budget {
                    let reason = format!("step {} of {} for a job of {budget} steps", l.step, l.total);
                    return Err(CoordError::Invalid { field: "leases.step".into(), reason });
                }
            }
        }
        let mut beat = Beat::default();
        for l in leases {
            match inner.table.heartbeat(&l.job, worker, l.attempt, (l.step, l.total), now, self.lease_ttl) {
                Ok(()) => {
                    inner.dirty.insert(l.job.clone());
                    let train_steps = inner.specs.get(&l.job).map_or(0, |s| s.train_steps);
                    inner.pace.observe(&l.job, l.attempt, l.step, train_steps, now);
                    beat.held.push((l.job.clone(), Self::plot(&mut inner, l)));
                }
                Err(_) => beat.revoked.push((l.job.clone(), l.attempt)),
            }
        }
        Ok(beat)
    }

    /// Adds a heartbeat's episodes to the job's live curve and returns how
    /// many it holds; forgets the curves of finished jobs once they
    /// outnumber the leased ones.
    fn plot(inner: &mut Inner, l: &LeaseProgress) -> u64 {
        if l.recent.is_empty() {
            return inner.live.get(&l.job).map_or(0, LiveCurve::episodes);
        }
        let curve = inner.live.entry(l.job.clone()).or_default();
        curve.add(l.first, &l.recent);
        let held = curve.episodes();
        if inner.live.len() > 2 * inner.table.leased_count() + 16 {
            let table = &inner.table;
            inner.live.retain(|id, _| table.get(id).is_some_and(|j| !j.state.is_final()));
        }
        held
    }

    /// Leases the next queued job to `worker`.
    pub fn lease(&self, worker: &WorkerId, now: Millis) -> Result<LeaseReply, CoordError> {
        let reply = self.lease_in_memory(worker, now)?;
        if reply == LeaseReply::Done {
            // "Done" may rest on a completion another request has not made
            // durable yet: flush before a worker exits on it.
            self.store.flush()?;
        }
        Ok(reply)
    }

    /// [`Scheduler::lease`] without its store work, so that it can run on
    /// an async thread, as heartbeats do: the caller flushes the store
    /// before it passes on a `Done`.
    pub fn lease_in_memory(&self, worker: &WorkerId, now: Millis) -> Result<LeaseReply, CoordError> {
        let mut inner = self.lock();
        Self::touch(&mut inner, worker, now)?;
        if let Some(held) = inner.quarantine.of(worker, now) {
            return Ok(LeaseReply::Quarantined { for_ms: held.until - now, reason: held.reason.clone() });
        }
        // A worker asks for a job per free slot; one that asks past its
        // slots (a bug, or a client that is no worker) gets none.
        let slots = inner.workers.get(worker).map_or(0, |w| w.slots as usize);
        if inner.table.held_by(worker) >= slots {
            return Ok(LeaseReply::Wait);
        }
        let horizon = 3 * self.lease_ttl;
        let Inner { table, workers, quarantine, .. } = &mut *inner;
        // Whether another worker could take a job this one failed: one
        // heard from lately and not quarantined.
        let others_alive = || {
            workers.values().any(|w| {
                w.id != *worker && now.saturating_sub(w.last_seen) <= horizon && quarantine.of(&w.id, now).is_none()
            })
        };
        let Some(job) = table.lease(worker, now, self.lease_ttl, others_alive) else {
            return Ok(if inner.table.any_open() { LeaseReply::Wait } else { LeaseReply::Done });
        };
        let spec = inner.specs.get(&job.id).cloned().map(Box::new).ok_or_else(|| not_found("job spec", &job.id.0));
        let has_checkpoint = inner.heads.contains_key(&job.id);
        inner.pace.leased(&job.id, job.attempt, has_checkpoint);
        // A lease is not flushed (module docs), so its row need not be
        // written now either: the next tick writes it, as it is then, like
        // a heartbeat's renewal. So a lease never waits on sled, whose
        // writes can take a few hundred ms while checkpoints stream in.
        inner.dirty.insert(job.id.clone());
        drop(inner);
        tracing::debug!(job = %job.id, attempt = %job.attempt, %worker, "leased");
        Ok(LeaseReply::Job { job: Box::new(job), spec: spec?, has_checkpoint })
    }

    /// A succeeded run's final networks and metrics as files
    /// ([`run_files::run_files`]); the store is read with no lock held.
    pub fn run_files(&self, job: &JobId) -> Result<Vec<(String, Vec<u8>)>, CoordError> {
        let (row, spec) = {
            let inner = self.lock();
            let row = inner.table.get(job).cloned().ok_or_else(|| not_found("run", &job.0))?;
            (row, inner.specs.get(job).cloned().ok_or_else(|| not_found("run", &job.0))?)
        };
        run_files::run_files(&self.store, &row, &spec)
    }

    /// Records a job's result, exactly once, at `now`.
    pub fn complete(&self, by: &LeaseRef, result: &JobResult, now: Millis) -> Result<Completion, CoordError> {
        let encoded = Store::encode_result(result);
        let kept = self.keep_final_nets(by)?;
        let mut inner = self.lock();
        let spec = inner.specs.get(&by.job).ok_or_else(|| not_found("job", &by.job.0))?;
        plausible::check_metrics(&result.metrics, spec)?;
        let done = inner.table.complete(&by.job, &by.worker, by.attempt, now)?;
        if done == Completion::Recorded {
            let row = inner.table.get(&by.job).cloned().ok_or_else(|| not_found("job", &by.job.0))?;
            // Its checkpoints retire with the result (`Store::put_result`),
            // and its stored records supersede the live curve.
            let freed = inner.heads.remove(&by.job).is_some();
            inner.live.remove(&by.job);
            let seconds = row.latest().and_then(|r| r.seconds(None)).unwrap_or(0.0);
            inner.pace.finished(&by.job, by.attempt, row.progress.1, seconds);
            let event = format!("job {} attempt {} succeeded", by.job, by.attempt);
            let grow = inner.adaptive_holders(&by.job);
            self.write_behind(inner, |s| {
                s.put_result(&row, &encoded, kept)?;
                s.event(&event)
            })?;
            self.store.flush()?;
            // Only a run that had a checkpoint leaves bytes dead.
            if freed {
                self.shrink();
            }
            self.grow_after(&grow);
        }
        Ok(done)
    }

    /// Records a failed attempt, at `now`.
    pub fn fail(&self, by: &LeaseRef, failure: &Failure, now: Millis) -> Result<(), CoordError> {
        let reason = truncate(&failure.reason, MAX_REASON_BYTES);
        let diverged = failure.diverged;
        let kept = if diverged { self.keep_final_nets(by)? } else { KeptNets::default() };
        let mut inner = self.lock();
        inner.table.fail(&by.job, &by.worker, by.attempt, &Failure { reason: reason.clone(), ..*failure }, now)?;
        let row = inner.table.get(&by.job).cloned();
        // A divergence is the seed's result: the run is over, and its
        // checkpoints retire with its row. Any other failure keeps the
        // newest checkpoint, for the retry or for `gc`.
        let over = row.as_ref().is_some_and(|r| matches!(r.state, JobState::Failed { diverged: true }));
        let freed = over && inner.heads.remove(&by.job).is_some();
        let event = match failure.blame {
            Blame::Job => format!("job {} attempt {} failed: {reason}", by.job, by.attempt),
            by_whom => {
                format!("job {} attempt {} failed, the {}'s fault: {reason}", by.job, by.attempt, by_whom.as_str())
            }
        };
        let mut quarantined = None;
        if failure.blame == Blame::Worker && !diverged {
            if let Some(held) = inner.quarantine.fault(&by.worker, &reason, now) {
                let minutes = (held.until - now) / 60_000;
                tracing::warn!(worker = %by.worker, "quarantined: {}", held.reason);
                quarantined = Some(format!("worker {} quarantined for {minutes} min: {}", by.worker, held.reason));
            }
        }
        let finished = row.as_ref().is_some_and(|r| r.state.is_final());
        let grow = if finished { inner.adaptive_holders(&by.job) } else { Vec::new() };
        self.write_behind(inner, |s| {
            match (&row, over) {
                (Some(row), true) => s.retire(row, kept)?,
                _ => s.put_jobs(row.as_ref())?,
            }
            s.event(&event)?;
            quarantined.as_deref().map_or(Ok(()), |q| s.event(q))
        })?;
        self.store.flush()?;
        if freed {
            self.shrink();
        }
        self.grow_after(&grow);
        Ok(())
    }

    /// Writes the rows heartbeats and leases changed in memory since the
    /// last write, expiring nothing (without a flush): what a tick writes,
    /// and what a stopping coordinator writes last.
    pub fn write_renewals(&self) -> Result<(), CoordError> {
        let dirty = {
            let mut inner = self.lock();
            // Swapped out whole (as many again will come by the next tick).
            let room = HashSet::with_capacity(inner.dirty.len());
            std::mem::replace(&mut inner.dirty, room)
        };
        let dirty: Vec<JobId> = dirty.into_iter().collect();
        // Heartbeat-renewed rows only carry progress for status readers, and
        // there can be thousands: a few at a time, each row as it is now.
        for batch in dirty.chunks(DIRTY_BATCH) {
            let inner = self.lock();
            let rows: Vec<Job> = batch.iter().filter_map(|id| inner.table.get(id).cloned()).collect();
            self.write_behind(inner, |s| s.put_jobs(&rows))?;
        }
        Ok(())
    }

    /// Gives every lease its full time from `now`: the first tick after an
    /// open, so that neither the coordinator's downtime nor the time it took
    /// to open expires a lease its worker would have renewed.
    pub fn regrace(&self, now: Millis) {
        self.lock().table.regrace(now, self.lease_ttl);
    }

    /// The holder gives a job back, at `now`.
    pub fn release(&self, by: &LeaseRef, now: Millis) -> Result<(), CoordError> {
        let mut inner = self.lock();
        inner.table.release(&by.job, &by.worker, by.attempt, now)?;
        let row = inner.table.get(&by.job).cloned();
        self.write_behind(inner, |s| s.put_jobs(row.as_ref()))?;
        self.store.flush()?;
        Ok(())
    }

    /// Cancels a sweep's open jobs at `now`; returns how many were closed.
    pub fn cancel(&self, sweep: &SweepId, now: Millis) -> Result<usize, CoordError> {
        let mut inner = self.lock();
        let sweep = &Self::root(&inner, sweep)?;
        // Runs another sweep (not cancelled) shows too go on for it.
        let members = inner.sweeps.get(sweep).map(|e| e.members.clone()).unwrap_or_default();
        let (mine, shared): (Vec<JobId>, Vec<JobId>) =
            members.into_iter().partition(|id| !inner.wanted_elsewhere(id, sweep));
        let touched = inner.table.close(&mine, CANCELLED, now);
        let rows: Vec<Job> = touched.iter().filter_map(|id| inner.table.get(id).cloned()).collect();
        let open = shared.iter().filter(|id| inner.table.get(id).is_some_and(|j| !j.state.is_final())).count();
        let event = format!(
            "sweep {sweep} cancelled: {} open jobs closed, {open} left open for other sweeps that show them",
            touched.len()
        );
        self.write_behind(inner, |s| {
            s.put_jobs(&rows)?;
            s.event(&event)
        })?;
        self.store.flush()?;
        // An adaptive sweep's standing says it is paused.
        self.grow_logged(sweep);
        Ok(touched.len())
    }

    /// Expires leases past their time, and writes the rows heartbeats
    /// changed since the last tick (without a flush).
    pub fn tick(&self, now: Millis) -> Result<usize, CoordError> {
        // Inside the lock, only what cannot wait: heartbeats queue on it.
        let mut inner = self.lock();
        let touched = inner.table.expire(now);
        let rows: Vec<Job> = touched.iter().filter_map(|id| inner.table.get(id).cloned()).collect();
        self.write_behind(inner, |s| {
            s.put_jobs(&rows)?;
            touched.iter().try_for_each(|id| s.event(&format!("job {id}: lease expired")))
        })?;
        self.write_renewals()?;
        if !touched.is_empty() {
            self.store.flush()?;
        }
        // A run given up after its last expiry has finished, as far as an
        // adaptive sweep's decision goes.
        let grow: Vec<SweepId> = {
            let inner = self.lock();
            let given_up = touched.iter().filter(|id| inner.table.get(id).is_some_and(|j| j.state.is_final()));
            given_up.flat_map(|id| inner.adaptive_holders(id)).collect()
        };
        self.grow_after(&grow);
        Ok(touched.len())
    }
}
