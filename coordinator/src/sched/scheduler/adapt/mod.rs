//! Adaptive sweeps grow here. After each run of one finishes, the rule of
//! [`crate::analysis::adaptive`] decides from the sweep's stored results
//! which runs to add, and they are queued in one durable step with the
//! sweep's new record, each decision an event with its reason.
//!
//! One sweep record changes at a time (`Scheduler::growing`, which
//! revisions take too), so each decision sees every run the one before it
//! added, as the rule's `max_runs` cap needs. Decisions read stored
//! results only, and a restart decides again for every adaptive sweep, so
//! a crash between a result and its decision loses nothing. A sweep with a
//! cancelled run does not grow until it is retried. A child module of
//! `scheduler`, so it changes `Inner` without widening it.

use std::collections::HashMap;

use super::{lock, new_job, Inner, Scheduler};
use crate::error::CoordError;
use crate::model::ids::run_key;
use crate::model::ids::{JobId, RunKey, SweepId};
use crate::query::standing::{self, Standing};

impl Inner {
    /// The adaptive sweeps that show `job`: those its finish may grow.
    pub(super) fn adaptive_holders(&self, job: &JobId) -> Vec<SweepId> {
        let holders = self.holders.get(job).map(Vec::as_slice).unwrap_or_default();
        holders.iter().filter(|s| self.sweeps.get(*s).is_some_and(|e| e.adaptive)).cloned().collect()
    }
}

impl Scheduler {
    /// Grows `sweeps`, the adaptive ones that show a run that just
    /// finished ([`Inner::adaptive_holders`], read in the finish's own
    /// critical section, so that a finish of a sweep that is not adaptive
    /// takes the table lock no more). The finish is durable already, so a
    /// failure here is logged, not the caller's: the next finish, or a
    /// restart, decides again.
    pub(super) fn grow_after(&self, sweeps: &[SweepId]) {
        for sweep in sweeps {
            self.grow_logged(sweep);
        }
    }

    /// Every adaptive sweep decides again (at open).
    pub(super) fn grow_all(&self) {
        let ids: Vec<SweepId> = self.lock().sweeps.keys().cloned().collect();
        for id in ids {
            self.grow_logged(&id);
        }
    }

    /// [`Scheduler::grow`], after a transition that is durable already.
    pub(super) fn grow_logged(&self, sweep: &SweepId) {
        if let Err(e) = self.grow(sweep) {
            tracing::warn!(sweep = %sweep, error = %e, "deciding the adaptive sweep's next runs failed");
        }
    }

    /// Applies the adaptive rule to `sweep`; returns the runs it queued (0
    /// for a sweep that is not adaptive).
    pub(super) fn grow(&self, sweep: &SweepId) -> Result<usize, CoordError> {
        // Most sweeps are not adaptive: their finishes take no turn and
        // read no record.
        if !self.lock().sweeps.get(sweep).is_some_and(|e| e.adaptive) {
            return Ok(0);
        }
        let _turn = lock(&self.growing);
        let Some(mut stored) = self.store.sweep(sweep)? else { return Ok(0) };
        self.lock().unshare_gone(&mut stored);
        let rows: Vec<_> = {
            let inner = self.lock();
            stored.current().filter_map(|(id, _)| inner.table.get(&id).cloned()).collect()
        };
        let Some(Standing { plan, note, outlook, weights }) = standing::standing(&self.store, &stored, &rows)? else {
            return Ok(0);
        };
        let decided = super::Decided { note, outlook, weights };
        let Some(plan) = plan.filter(|p| !p.add.is_empty()) else {
            self.lock().notes.insert(sweep.clone(), decided);
            return Ok(0);
        };
        let grid = stored.file.w_j.len();
        // The new record: added runs are found by their keys first, so a
        // run a revision dropped comes back rather than being stored twice.
        let mut next = stored.clone();
        next.keys = (0..next.jobs.len()).map(|i| next.key(i)).collect();
        next.refined = plan.weights[grid..].to_vec();
        let by_key: HashMap<RunKey, usize> = next.keys.iter().enumerate().map(|(i, k)| (k.clone(), i)).collect();
        let mut members: Vec<u32> = next.members().into_iter().map(|i| i as u32).collect();
        // Each added run in its setting group (the file's own settings
        // without a grid).
        let configs = next.file.group_configs().map_err(|e| CoordError::Invalid {
            field: "grid".into(),
            reason: format!("the stored sweep's grid no longer expands: {e}"),
        })?;
        let mut specs = Vec::with_capacity(plan.add.len());
        for a in &plan.add {
            let Some((ddpg, env)) = configs.get(a.group as usize) else {
                return Err(CoordError::Invalid {
                    field: "grid".into(),
                    reason: format!("no setting group {}", a.group),
                });
            };
            specs.push(worker::JobSpec { ddpg: ddpg.clone(), env: env.clone(), ..next.file.spec(a.w_j, a.seed) });
        }
        let gridded = !next.file.grid.is_empty();
        if gridded {
            next.groups = (0..next.jobs.len()).map(|i| next.group(i)).collect();
        }
        let keys: Vec<RunKey> = specs.iter().map(|s| run_key(s, worker::RESULT_VERSION)).collect();
        // A run another sweep stored is shared, not trained again.
        let elsewhere = self.lock().elsewhere(keys.iter().filter(|k| !by_key.contains_key(k)), sweep);
        let (mut fresh, mut back) = (vec![], vec![]);
        for ((spec, key), group) in specs.into_iter().zip(keys).zip(plan.add.iter().map(|a| a.group)) {
            let i = match by_key.get(&key) {
                Some(&i) if members.contains(&(i as u32)) => continue,
                Some(&i) => {
                    back.push(i);
                    i
                }
                None => {
                    let i = next.jobs.len();
                    match elsewhere.get(&key) {
                        Some(id) => {
                            next.shared.insert(i as u32, id.clone());
                            back.push(i);
                        }
                        None => fresh.push(i),
                    }
                    next.jobs.push(spec);
                    next.keys.push(key);
                    if gridded {
                        next.groups.push(group);
                    }
                    i
                }
            };
            members.push(i as u32);
        }
        next.members = Some(members);
        let mut inner = self.lock();
        let mut changed = Vec::with_capacity(fresh.len() + back.len());
        for &i in &fresh {
            let id = next.run_id(i);
            inner.specs.insert(id.clone(), next.jobs[i].clone());
            inner.table.insert(new_job(&next, i, &next.jobs[i]));
            changed.push(id);
        }
        for &i in &back {
            let id = next.run_id(i);
            inner.table.requeue_cancelled(&id, "added again by the adaptive rule");
            changed.push(id);
        }
        inner.index_keys(&next);
        let entry = super::SweepEntry::of(&next);
        let members = entry.members.clone();
        inner.sweeps.insert(sweep.clone(), entry);
        inner.hold(sweep, &members);
        inner.notes.insert(sweep.clone(), decided);
        let rows: Vec<_> = changed.iter().filter_map(|id| inner.table.get(id).cloned()).collect();
        let events: Vec<String> = plan.add.iter().map(|a| format!("sweep {sweep} adaptive: {}", a.reason)).collect();
        self.write_behind(inner, |s| {
            s.put_revision(&next, &rows)?;
            events.iter().try_for_each(|e| s.event(e))
        })?;
        self.store.flush()?;
        Ok(changed.len())
    }
}

#[cfg(test)]
mod tests;
