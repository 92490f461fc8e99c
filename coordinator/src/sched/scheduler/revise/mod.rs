//! Submitting under a stored name, and retrying: the scheduler's side of
//! [`crate::model::revision`]. A revision is decided from the stored sweep
//! in the turn at changing sweep records (`Scheduler::growing`, which an
//! adaptive sweep's growth takes too), read outside the table lock and
//! applied under it, so two revisions of one sweep never lose each
//! other's runs. A child module of `scheduler`, so
//! it changes `Inner` without widening it.

use super::{lock, new_job, not_found, Inner, Scheduler, SweepEntry};
use crate::error::CoordError;
use crate::model::ids::Millis;
use crate::model::ids::{JobId, SweepId};
use crate::model::jobs::{Job, JobState};
use crate::model::revision::{self, Revision};
use crate::model::sweep_file::{Sweep, SweepFile};
use crate::sched::requests::{Revised, Submitted};

/// What a retry queued again, by the state each run left.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Retried {
    /// Failed runs (attempts spent).
    pub failed: usize,
    /// Cancelled runs.
    pub cancelled: usize,
    /// Diverged runs (with `--diverged` only).
    pub diverged: usize,
}

impl Retried {
    /// Runs queued again in all.
    pub fn total(&self) -> usize {
        self.failed + self.cancelled + self.diverged
    }
}

impl Scheduler {
    /// The sweep `id` names: its own id, or a revision's.
    pub(super) fn root(inner: &Inner, id: &SweepId) -> Result<SweepId, CoordError> {
        if inner.sweeps.contains_key(id) {
            return Ok(id.clone());
        }
        inner.aliases.get(id).cloned().ok_or_else(|| not_found("sweep", &id.0))
    }

    /// The sweep that `named` names: its id, a revision's id, or its name.
    pub fn resolve(&self, named: &str) -> Result<SweepId, CoordError> {
        let inner = self.lock();
        if let Ok(id) = Self::root(&inner, &SweepId(named.to_owned())) {
            return Ok(id);
        }
        let mut by_name = inner.sweeps.iter().filter(|(_, e)| e.name == named).map(|(id, _)| id.clone());
        match (by_name.next(), by_name.next()) {
            (Some(id), None) => Ok(id),
            (None, _) => Err(not_found("sweep", named)),
            (Some(a), Some(b)) => Err(CoordError::Invalid {
                field: "sweep".into(),
                reason: format!("several sweeps are named {named:?} (e.g. {a} and {b}): name one by its id"),
            }),
        }
    }

    /// Validates and stores a sweep. A file whose name a stored sweep has
    /// revises that sweep ([`revision::revise`]), at `now`; its content
    /// again is idempotent. `new_revision` allows a revision that changes
    /// what its runs are.
    pub fn submit_with(&self, toml_text: &str, new_revision: bool, now: Millis) -> Result<Submitted, CoordError> {
        let sweep = SweepFile::parse(toml_text)?.into_sweep()?;
        let done = {
            let _turn = lock(&self.growing);
            self.submit_in_turn(sweep, new_revision, now)?
        };
        // A revision may leave an adaptive sweep's decision open (its kept
        // runs all finished): it decides now, not at a finish to come. A
        // new adaptive sweep decides too, so that its standing and the runs
        // it may add are known from the start.
        if done.revised.is_some() || done.created {
            self.grow(&done.sweep)?;
        }
        Ok(done)
    }

    /// [`Scheduler::submit_with`] in the turn at changing sweep records, so
    /// the record read here is the one the revision changes.
    fn submit_in_turn(&self, sweep: Sweep, new_revision: bool, now: Millis) -> Result<Submitted, CoordError> {
        let named: Vec<(SweepId, SweepId, usize)> = {
            let inner = self.lock();
            let same = inner.sweeps.iter().filter(|(_, e)| e.name == sweep.file.name);
            same.map(|(id, e)| (id.clone(), e.current.clone(), e.members.len())).collect()
        };
        if let Some((id, _, runs)) = named.iter().find(|(_, current, _)| *current == sweep.id) {
            self.store.flush()?;
            return Ok(Submitted { sweep: id.clone(), jobs: *runs, created: false, revised: None, shared: 0 });
        }
        let id = match named.as_slice() {
            [] => return self.create(sweep),
            [(id, ..)] => id,
            [(a, ..), (b, ..), ..] => {
                let reason = format!(
                    "{} stored sweeps are named {:?} (e.g. {a} and {b}, from a release before revisions): \
                     delete all but one, or give this file another name",
                    named.len(),
                    sweep.file.name
                );
                return Err(CoordError::Invalid { field: "name".into(), reason });
            }
        };
        let mut stored = self.store.sweep(id)?.ok_or_else(|| not_found("sweep", &id.0))?;
        let elsewhere = {
            let inner = self.lock();
            inner.unshare_gone(&mut stored);
            inner.elsewhere(sweep.keys.iter(), id)
        };
        let (revised, r) = revision::revise(&stored, sweep, new_revision, &elsewhere)?;
        self.apply(revised, r, now)
    }

    /// Applies revision `r`: adds its runs, queues dropped runs that are
    /// back again if they were cancelled, and cancels the open runs it
    /// drops.
    fn apply(&self, revised: Sweep, r: Revision, now: Millis) -> Result<Submitted, CoordError> {
        let mut inner = self.lock();
        let mut changed: Vec<JobId> = Vec::with_capacity(r.added.len() + r.dropped.len());
        for &i in &r.added {
            let (id, spec) = (revised.run_id(i as usize), &revised.jobs[i as usize]);
            match inner.table.get(&id).map(|j| &j.state) {
                // Cancelled when an older revision dropped it, or by hand:
                // this revision asks for it again. Any other state stands.
                Some(JobState::Cancelled) => {
                    inner.table.requeue(&id, false, &format!("back in revision {}", r.number));
                }
                Some(_) => continue,
                // Shared, yet its run is gone: cannot happen, as deletes take
                // this turn and `unshare_gone` made such runs its own.
                None if !revised.owns(i as usize) => continue,
                None => {
                    inner.specs.insert(id.clone(), spec.clone());
                    inner.table.insert(new_job(&revised, i as usize, spec));
                }
            }
            changed.push(id);
        }
        // A dropped run another sweep (not cancelled) shows goes on for it.
        let dropped: Vec<JobId> = r
            .dropped
            .iter()
            .map(|&i| revised.run_id(i as usize))
            .filter(|id| !inner.wanted_elsewhere(id, &revised.id))
            .collect();
        changed.extend(inner.table.close(&dropped, &format!("dropped by revision {}", r.number), now));
        let entry = SweepEntry::of(&revised);
        let runs = entry.members.len();
        let shared = r.added.iter().filter(|&&i| !revised.owns(i as usize)).count();
        inner.sweeps.insert(revised.id.clone(), entry);
        inner.index_keys(&revised);
        inner.rebuild_holders();
        inner.aliases.insert(r.id.clone(), revised.id.clone());
        let rows: Vec<Job> = changed.iter().filter_map(|id| inner.table.get(id).cloned()).collect();
        let revised_counts =
            Revised { number: r.number, added: r.added.len(), kept: r.kept.len(), dropped: r.dropped.len() };
        let event = format!(
            "sweep {} revision {} ({}): {} added, {} kept, {} dropped",
            revised.id, r.number, r.id, revised_counts.added, revised_counts.kept, revised_counts.dropped
        );
        self.write_behind(inner, |s| {
            s.put_revision(&revised, &rows)?;
            s.event(&event)
        })?;
        self.store.flush()?;
        Ok(Submitted { sweep: revised.id, jobs: runs, created: true, revised: Some(revised_counts), shared })
    }

    /// Queues `sweep`'s failed and cancelled runs again at `now`, with a
    /// fresh attempt budget, and its diverged ones too if `diverged` (a
    /// divergence is the seed's result, so it stays unless asked). Runs
    /// resume from their newest checkpoint; a diverged run kept none, and
    /// starts afresh.
    pub fn retry(&self, sweep: &SweepId, diverged: bool, now: Millis) -> Result<Retried, CoordError> {
        let mut inner = self.lock();
        let sweep = Self::root(&inner, sweep)?;
        // Its members, shared runs too: this sweep wants them.
        let ids: Vec<JobId> = inner.sweeps.get(&sweep).map(|e| e.members.clone()).unwrap_or_default();
        let mut done = Retried::default();
        let mut rows = Vec::new();
        for id in &ids {
            let Some(was) = inner.table.requeue(id, diverged, &format!("retried at {now}")) else { continue };
            match was {
                JobState::Failed { diverged: true } => done.diverged += 1,
                JobState::Cancelled => done.cancelled += 1,
                _ => done.failed += 1,
            }
            rows.extend(inner.table.get(id).cloned());
        }
        let event = format!(
            "sweep {sweep} retried: {} runs queued again ({} failed, {} cancelled, {} diverged)",
            done.total(),
            done.failed,
            done.cancelled,
            done.diverged
        );
        self.write_behind(inner, |s| {
            s.put_jobs(&rows)?;
            s.event(&event)
        })?;
        self.store.flush()?;
        // An adaptive sweep's standing is no longer "paused".
        self.grow_logged(&sweep);
        Ok(done)
    }
}

#[cfg(test)]
mod tests;
