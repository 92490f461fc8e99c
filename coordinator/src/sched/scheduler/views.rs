//! Read-only views of the scheduler's memory: results and status
//! snapshots (paged), the pace, and for the dashboard one job's row, the
//! workers with their leases, a job's checkpoint step and the live
//! training curves. A
//! child module of `scheduler`, so it reads `Inner` without widening it.

use std::collections::HashMap;

use super::*;
use crate::error::CoordError;
use crate::model::ids::Millis;
use crate::model::ids::{JobId, WorkerId};
use crate::model::jobs::{Job, JobState};
use crate::query::snapshot::{span, JobStatus, QuarantinedWorker};
use crate::sched::live::LiveCurve;
use crate::store::WorkerRecord;

/// A job a worker holds: its id, (steps done, steps in all), and its steps
/// per second in the phase it is in (a moving average of its heartbeats).
pub type HeldJob = (JobId, (u64, u64), Option<f64>);

/// A worker with the jobs leased to it now.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkerView {
    /// As registered, with its last heartbeat.
    pub record: WorkerRecord,
    /// The jobs it holds, each with its steps done, in all, and its steps
    /// per second in the phase it is in (a moving average of its heartbeats).
    pub jobs: Vec<HeldJob>,
    /// Heard from within three lease times of `now`.
    pub alive: bool,
    /// Its quarantine, if it is in one: until when, and why.
    pub quarantined: Option<crate::sched::quarantine::Held>,
}

impl Scheduler {
    /// One job's row as the table holds it.
    pub fn job(&self, id: &JobId) -> Result<Job, CoordError> {
        lock(&self.inner).table.get(id).cloned().ok_or_else(|| not_found("run", &id.0))
    }

    /// A run's status at `now`, listed under the sweeps that show it; a
    /// run no sweep shows (dropped by every revision) is not found.
    pub fn job_status(&self, id: &JobId, now: Millis) -> Result<JobStatus, CoordError> {
        let inner = lock(&self.inner);
        let job = inner.table.get(id).filter(|j| inner.shown(&j.id)).ok_or_else(|| not_found("run", &id.0))?;
        Ok(inner.status(job, now))
    }

    /// The training step of a job's committed checkpoint.
    pub fn checkpoint_step(&self, id: &JobId) -> Option<u64> {
        lock(&self.inner).heads.get(id).map(|h| h.step)
    }

    /// A running job's live training curve, from its heartbeats.
    pub fn live_curve(&self, id: &JobId) -> Option<LiveCurve> {
        lock(&self.inner).live.get(id).cloned()
    }

    /// The recent return of each of `jobs` that has a live curve (a page
    /// asks for its own sweep's jobs, not every running job's).
    pub fn recent_returns<'a>(&self, jobs: impl IntoIterator<Item = &'a JobId>) -> HashMap<JobId, f64> {
        let inner = lock(&self.inner);
        jobs.into_iter().filter_map(|id| Some((id.clone(), inner.live.get(id)?.recent_return()?))).collect()
    }

    /// Every registered worker, by id, as seen at `now`.
    pub fn workers(&self, now: Millis) -> Vec<WorkerView> {
        let inner = lock(&self.inner);
        let mut held: HashMap<&WorkerId, Vec<HeldJob>> = HashMap::new();
        for j in inner.table.jobs() {
            if let JobState::Leased { worker, .. } = &j.state {
                held.entry(worker).or_default().push((j.id.clone(), j.progress, inner.pace.of(&j.id)));
            }
        }
        let horizon = 3 * self.lease_ttl;
        let mut out: Vec<WorkerView> = inner
            .workers
            .values()
            .map(|w| WorkerView {
                record: w.clone(),
                jobs: held.remove(&w.id).unwrap_or_default(),
                alive: now.saturating_sub(w.last_seen) <= horizon,
                quarantined: inner.quarantine.of(&w.id, now).cloned(),
            })
            .collect();
        out.sort_by(|a, b| a.record.id.cmp(&b.record.id));
        out
    }
}

impl Scheduler {
    /// A sweep's runs as stored, with their states from the live table.
    pub fn results(&self, sweep: Option<&SweepId>, detail: Detail) -> Result<SweepData, CoordError> {
        let sweeps = self.store.sweeps()?;
        let chosen = runs::pick(&sweeps, sweep)?;
        let jobs: Vec<Job> = {
            let inner = self.lock();
            inner.sweeps.get(&chosen.id).map(|e| inner.member_rows(e)).unwrap_or_default()
        };
        runs::collect(&self.store, chosen, &jobs, detail)
    }

    /// Sweeps, jobs and live workers, optionally for one sweep; from memory.
    pub fn snapshot(&self, sweep: Option<&SweepId>, now: Millis) -> Result<Snapshot, CoordError> {
        self.snapshot_page(sweep, None, usize::MAX, now)
    }

    /// One job's pace in training and in testing, from heartbeats.
    pub fn pace(&self) -> (Option<f64>, Option<f64>) {
        self.lock().pace.rates()
    }

    /// Each running job's steps per second between its last two
    /// heartbeats (one heartbeat yet: none).
    pub fn running_paces(&self) -> HashMap<JobId, f64> {
        let inner = self.lock();
        let running = inner.table.jobs().filter(|j| matches!(j.state, JobState::Leased { .. }));
        running.filter_map(|j| Some((j.id.clone(), inner.pace.of(&j.id)?))).collect()
    }

    /// A page of [`Scheduler::snapshot`]: at most `limit` jobs after
    /// `after`; the first page (`after` is `None`) alone lists the sweeps.
    pub fn snapshot_page(
        &self,
        sweep: Option<&SweepId>,
        after: Option<&JobId>,
        limit: usize,
        now: Millis,
    ) -> Result<Snapshot, CoordError> {
        let inner = self.lock();
        let root = sweep.map(|id| Self::root(&inner, id)).transpose()?;
        let sweep = root.as_ref();
        let wanted = |s: &SweepId| sweep.is_none_or(|id| s == id);
        let order = inner.listing(sweep);
        // One sweep's first page: its rows, found once for its listing and
        // its status (a sweep may have 100,000).
        let whole: Option<Vec<(&Job, (f64, u64))>> = (sweep.is_some() && after.is_none())
            .then(|| order.iter().filter_map(|(id, at)| Some((inner.table.get(id)?, *at))).collect());
        let sweeps = match after {
            Some(_) => vec![],
            None => inner
                .sweeps
                .iter()
                .filter(|(id, _)| wanted(id))
                .map(|(id, e)| {
                    let (note, outlook) = inner.notes.get(id).map(|d| (d.note.clone(), d.outlook)).unzip();
                    // One pass over its runs for both.
                    let rows: Vec<&Job> = match &whole {
                        Some(rows) => rows.iter().map(|(j, _)| *j).collect(),
                        None => e.members.iter().filter_map(|j| inner.table.get(j)).collect(),
                    };
                    let (started, ended) = span(rows.iter().copied());
                    SweepStatus {
                        id: id.clone(),
                        name: e.name.clone(),
                        cancelled: super::shared::any_cancelled(rows.iter().copied()),
                        note: note.unwrap_or_default(),
                        outlook,
                        started,
                        ended,
                    }
                })
                .collect(),
        };
        let start = match after {
            None => 0,
            Some(a) => {
                1 + order.iter().position(|(id, _)| *id == a).ok_or_else(|| CoordError::Invalid {
                    field: "page_token".into(),
                    reason: format!("{a} is in no page of this listing (deleted since?): start from the first page"),
                })?
            }
        };
        let (jobs, next_page) = match whole {
            Some(rows) => {
                let jobs: Vec<JobStatus> =
                    rows.iter().take(limit).map(|(j, at)| inner.status_at(j, *at, now)).collect();
                let next = (rows.len() > limit).then(|| jobs.last().map(|j| j.id.clone())).flatten();
                (jobs, next)
            }
            None => {
                let rest = order[start.min(order.len())..].iter();
                let mut listed = rest.filter_map(|(id, at)| Some((inner.table.get(id)?, *at)));
                let jobs: Vec<JobStatus> =
                    listed.by_ref().take(limit).map(|(j, at)| inner.status_at(j, at, now)).collect();
                let next = listed.next().and(jobs.last().map(|j| j.id.clone()));
                (jobs, next)
            }
        };
        let horizon = 3 * self.lease_ttl;
        let workers_alive =
            inner.workers.values().filter(|w| now.saturating_sub(w.last_seen) <= horizon).count() as u32;
        // The slots of the workers alive and not held back.
        let slots: usize = inner
            .workers
            .values()
            .filter(|w| now.saturating_sub(w.last_seen) <= horizon && inner.quarantine.of(&w.id, now).is_none())
            .map(|w| w.slots as usize)
            .sum();
        let (eta_seconds, eta_range) = inner.eta(slots);
        let quarantined = inner
            .quarantine
            .all(now)
            .into_iter()
            .map(|(id, held)| QuarantinedWorker {
                hostname: inner.workers.get(&id).map(|w| w.hostname.clone()).unwrap_or_default(),
                id,
                for_ms: held.until.saturating_sub(now),
                reason: held.reason,
            })
            .collect();
        Ok(Snapshot { sweeps, jobs, workers_alive, eta_seconds, eta_range, next_page, quarantined })
    }
}
