//! Read-only views of the scheduler's memory for the dashboard: one job's
//! row, the workers with their leases, a job's checkpoint step, and the
//! live training curves. A
//! child module of `scheduler`, so it reads `Inner` without widening it.

use std::collections::HashMap;

use super::{lock, not_found, Scheduler};
use crate::error::CoordError;
use crate::model::ids::Millis;
use crate::model::ids::{JobId, WorkerId};
use crate::model::jobs::{Job, JobState};
use crate::query::snapshot::JobStatus;
use crate::sched::live::LiveCurve;
use crate::store::WorkerRecord;

/// A worker with the jobs leased to it now.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkerView {
    /// As registered, with its last heartbeat.
    pub record: WorkerRecord,
    /// Jobs it holds.
    pub leases: usize,
    /// Heard from within three lease times of `now`.
    pub alive: bool,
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
        let mut leases: HashMap<&WorkerId, usize> = HashMap::new();
        for j in inner.table.jobs() {
            if let JobState::Leased { worker, .. } = &j.state {
                *leases.entry(worker).or_default() += 1;
            }
        }
        let horizon = 3 * self.lease_ttl;
        let mut out: Vec<WorkerView> = inner
            .workers
            .values()
            .map(|w| WorkerView {
                record: w.clone(),
                leases: leases.get(&w.id).copied().unwrap_or(0),
                alive: now.saturating_sub(w.last_seen) <= horizon,
            })
            .collect();
        out.sort_by(|a, b| a.record.id.cmp(&b.record.id));
        out
    }
}
