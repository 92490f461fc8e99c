//! Runs shared across sweeps. A run is stored once, under the sweep that
//! added it first (its owner, whose id prefixes the run's); any sweep that
//! adds a run of the same key later (at submission, in a revision, or as
//! an adaptive decision) records it in [`Sweep::shared`] and shows that
//! very run: it is never trained twice, and its result is in both views.
//!
//! Memory keeps, for every run, the sweeps whose current revision shows it
//! (`Inner::holders`): a run no sweep shows is dropped (stored, in no
//! view), a run only its own sweeps show is theirs to cancel, and a
//! sweep another shows runs of cannot be deleted. A child module of
//! `scheduler`, so it reads `Inner` without widening it.

use std::collections::{HashMap, HashSet};

use super::{Inner, SweepEntry};
use crate::error::CoordError;
use crate::model::ids::{JobId, RunKey, SweepId};
use crate::model::jobs::{Job, JobState};
use crate::model::sweep_file::Sweep;
use crate::query::snapshot::JobStatus;

impl Inner {
    /// Recomputes which sweeps show each run, from every sweep's members.
    pub(super) fn rebuild_holders(&mut self) {
        let mut holders: HashMap<JobId, Vec<SweepId>> = HashMap::new();
        for (id, entry) in &self.sweeps {
            for job in &entry.members {
                holders.entry(job.clone()).or_default().push(id.clone());
            }
        }
        self.holders = holders;
    }

    /// Records that `sweep`'s current revision shows `jobs` too.
    pub(super) fn hold(&mut self, sweep: &SweepId, jobs: &[JobId]) {
        for job in jobs {
            let held = self.holders.entry(job.clone()).or_default();
            if !held.contains(sweep) {
                held.push(sweep.clone());
                held.sort();
            }
        }
    }

    /// The runs a listing shows, in order: one sweep's in its grid order
    /// (`None` if it is not stored), or every sweep's, sweep by sweep,
    /// each run once, where the first sweep that shows it lists it.
    pub(super) fn listing(&self, sweep: Option<&SweepId>) -> Vec<(&JobId, (f64, u64))> {
        fn of(e: &SweepEntry) -> impl Iterator<Item = (&JobId, (f64, u64))> {
            e.members.iter().zip(e.at.iter().copied())
        }
        match sweep {
            Some(id) => self.sweeps.get(id).map(|e| of(e).collect()).unwrap_or_default(),
            None => {
                let mut seen = HashSet::new();
                self.sweeps.values().flat_map(of).filter(|(id, _)| seen.insert(*id)).collect()
            }
        }
    }

    /// Whether some sweep's view shows `job`.
    pub(super) fn shown(&self, job: &JobId) -> bool {
        self.holders.contains_key(job)
    }

    /// Whether a sweep other than `sweep` that is not cancelled shows
    /// `job`: then it goes on when `sweep` cancels or drops it.
    pub(super) fn wanted_elsewhere(&self, job: &JobId, sweep: &SweepId) -> bool {
        let others = self.holders.get(job).into_iter().flatten().filter(|s| *s != sweep);
        others.filter_map(|s| self.sweeps.get(s)).any(|e| !self.cancelled(e))
    }

    /// Whether a run `entry` shows is cancelled: the sweep is, as its
    /// status says, until it is retried.
    pub(super) fn cancelled(&self, entry: &SweepEntry) -> bool {
        any_cancelled(entry.members.iter().filter_map(|id| self.table.get(id)))
    }

    /// The stored runs, of sweeps other than `sweep`, that hold one of
    /// `keys`: what a run of that key added to `sweep` is instead.
    pub(super) fn elsewhere<'a>(
        &self,
        keys: impl Iterator<Item = &'a RunKey>,
        sweep: &SweepId,
    ) -> HashMap<RunKey, JobId> {
        keys.filter_map(|k| {
            // Indexed, or a run whose id is the key itself.
            let job = self.by_key.get(k).and_then(|id| self.table.get(id));
            let job = job.or_else(|| self.table.get(&JobId::of_key(k)))?;
            (&job.sweep != sweep).then(|| (k.clone(), job.id.clone()))
        })
        .collect()
    }

    /// Indexes `sweep`'s own runs by key, so later sweeps share them (a
    /// key stored twice, by sweeps from before sharing, keeps its first).
    pub(super) fn index_keys(&mut self, sweep: &Sweep) {
        for i in (0..sweep.jobs.len()).filter(|&i| sweep.owns(i)) {
            self.by_key.entry(sweep.key(i)).or_insert_with(|| sweep.run_id(i));
        }
    }

    /// Forgets the runs `sweep` shares whose owner was deleted (only runs
    /// its current revision lacks can be, as a deletion is refused while
    /// another sweep shows a run): they become its own again, and are
    /// trained for it if a revision or decision asks for them back.
    pub(super) fn unshare_gone(&self, sweep: &mut Sweep) {
        sweep.shared.retain(|_, id| self.table.get(id).is_some());
    }

    /// The rows of the runs `entry` shows, in its grid order.
    pub(super) fn member_rows(&self, entry: &SweepEntry) -> Vec<Job> {
        entry.members.iter().filter_map(|id| self.table.get(id).cloned()).collect()
    }

    /// `job`'s status, listed under the sweeps that show it: its own
    /// sweep first when that shows it, the others in `also`.
    pub(super) fn status(&self, job: &Job, now: u64) -> JobStatus {
        let at = self.specs.get(&job.id).map_or((f64::NAN, 0), |s| (s.w_j, s.seed));
        self.status_at(job, at, now)
    }

    /// [`Inner::status`] of a job whose `(w_j, seed)` the caller has.
    pub(super) fn status_at(&self, job: &Job, (w_j, seed): (f64, u64), now: u64) -> JobStatus {
        let held = self.holders.get(&job.id).map_or(&[][..], Vec::as_slice);
        let status = JobStatus::of(job, w_j, seed, Some(now)).shown_in(held);
        // Its group in the sweep it is listed under, else in the first
        // other sweep with a [grid] that shows it.
        let label_in = |s: &SweepId| {
            let e = self.sweeps.get(s).filter(|e| !e.labels.is_empty())?;
            Some(e.labels.get(*e.groups.get(&job.id)? as usize)?.clone())
        };
        let label = std::iter::once(&status.sweep).chain(&status.also).find_map(label_in);
        status.in_group(label.unwrap_or_default())
    }

    /// Refuses deleting `sweep` while another sweep shows one of its runs,
    /// naming them: deleting it would take that sweep's results too.
    pub(super) fn check_unshared(&self, sweep: &SweepId) -> Result<(), CoordError> {
        let mut by: Vec<&SweepId> = vec![];
        let mut runs = 0;
        for job in self.table.jobs().filter(|j| &j.sweep == sweep) {
            let others: Vec<&SweepId> =
                self.holders.get(&job.id).into_iter().flatten().filter(|s| *s != sweep).collect();
            if !others.is_empty() {
                runs += 1;
                by.extend(others);
            }
        }
        if runs == 0 {
            return Ok(());
        }
        by.sort();
        by.dedup();
        let names: Vec<String> = by.iter().map(|s| s.to_string()).collect();
        Err(CoordError::Invalid {
            field: "sweep".into(),
            reason: format!(
                "{runs} of its runs are shown by other sweeps too ({}), which would lose their results: delete \
                 those first, or revise them without these runs",
                names.join(", ")
            ),
        })
    }
}

#[cfg(test)]
mod tests;

/// Whether a sweep whose runs are `rows` is cancelled: one of them is
/// ([`Inner::cancelled`]; a snapshot that has the rows asks this).
pub(super) fn any_cancelled<'a>(mut rows: impl Iterator<Item = &'a Job>) -> bool {
    rows.any(|j| j.state == JobState::Cancelled)
}
