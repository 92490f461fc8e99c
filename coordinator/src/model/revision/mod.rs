//! Revisions of a sweep. A sweep is known by its `name`: a file submitted
//! under a stored name revises that sweep instead of making another one.
//! Runs are matched across revisions by their [`RunKey`], the hash of what
//! decides their result, so a run that both revisions hold keeps its
//! result and checkpoints and is never trained again. Runs the new grid
//! lacks drop out of the sweep's views but stay stored (a later revision
//! that holds them again finds them); every other run of the new grid is
//! added.
//!
//! A revision that changes what a run *is* (its budgets, DDPG or env
//! config) would set runs that cannot be compared side by side in one
//! sweep's views, so it is refused unless asked for (`--new-revision`).
//! Then every old run drops out, since none of their keys can match.

use std::collections::{HashMap, HashSet};

use worker::JobSpec;

use crate::model::ids::{run_key, JobId, RunKey, SweepId};
use crate::model::sweep_file::{Sweep, SweepError, MAX_RUNS};

/// What a revision did to its sweep's runs, as indices into the revised
/// sweep's `jobs`.
#[derive(Debug, Clone, PartialEq)]
pub struct Revision {
    /// Its number: 2 for the first revision after the submission.
    pub number: u32,
    /// Its own content id, which names the sweep from now on too.
    pub id: SweepId,
    /// Runs new to the sweep, queued.
    pub added: Vec<u32>,
    /// Runs of the last revision that this one holds too.
    pub kept: Vec<u32>,
    /// Runs of the last revision that this one lacks.
    pub dropped: Vec<u32>,
}

impl Sweep {
    /// The id of its run `i`: that of the stored run of another sweep
    /// that it shares, or its own: its key, or, in sweeps stored before
    /// runs were shared, `<sweep>-<index>`.
    pub fn run_id(&self, i: usize) -> JobId {
        match self.shared.get(&(i as u32)) {
            Some(id) => id.clone(),
            None if self.content_ids => JobId::of_key(&self.key(i)),
            None => JobId::of(&self.id, i),
        }
    }

    /// Its run `i`'s setting group (0 in a sweep without a grid).
    pub fn group(&self, i: usize) -> u32 {
        self.groups.get(i).copied().unwrap_or(0)
    }

    /// Whether its run `i` is its own, stored under its id (not shared).
    pub fn owns(&self, i: usize) -> bool {
        !self.shared.contains_key(&(i as u32))
    }

    /// Its current revision's runs, as indices into `jobs`, in grid order.
    pub fn members(&self) -> Vec<usize> {
        match &self.members {
            Some(m) => m.iter().map(|&i| i as usize).filter(|&i| i < self.jobs.len()).collect(),
            None => (0..self.jobs.len()).collect(),
        }
    }

    /// Its current revision's runs with their specs, in grid order.
    pub fn current(&self) -> impl Iterator<Item = (JobId, &JobSpec)> + '_ {
        self.members().into_iter().map(|i| (self.run_id(i), &self.jobs[i]))
    }

    /// The content id of its current revision.
    pub fn current_id(&self) -> &SweepId {
        self.revisions.last().unwrap_or(&self.id)
    }

    /// Its current revision's number (1 before any revision).
    pub fn revision(&self) -> u32 {
        1 + self.revisions.len() as u32
    }

    /// Whether `id` names it: its own id or one of a revision.
    pub fn answers_to(&self, id: &SweepId) -> bool {
        &self.id == id || self.revisions.contains(id)
    }

    /// Run `i`'s key: as stored, or, for sweeps stored before keys, at
    /// result version 1 (the version of every run then).
    pub fn key(&self, i: usize) -> RunKey {
        match self.keys.get(i) {
            Some(k) => k.clone(),
            None => run_key(&self.jobs[i], 1),
        }
    }
}

/// Refuses a revision that changes what a run is, naming the field.
fn same_runs(stored: &Sweep, next: &Sweep) -> Result<(), SweepError> {
    let (a, b) = (&stored.file, &next.file);
    let changed = if a.train_steps != b.train_steps {
        Some(("train_steps", format!("{} -> {}", a.train_steps, b.train_steps)))
    } else if a.test_steps != b.test_steps {
        Some(("test_steps", format!("{} -> {}", a.test_steps, b.test_steps)))
    } else if a.ddpg != b.ddpg {
        Some(("ddpg", "its settings differ from the stored revision's".to_owned()))
    } else if a.env != b.env {
        Some(("env", "its settings differ from the stored revision's".to_owned()))
    } else if a.grid != b.grid {
        Some(("grid", "its setting groups differ from the stored revision's".to_owned()))
    } else {
        None
    };
    match changed {
        None => Ok(()),
        Some((field, what)) => Err(SweepError::Invalid {
            field: field.to_owned(),
            reason: format!(
                "{what}: this changes what a run of the stored sweep `{}` is, and its views would mix runs that \
                 do not compare; submit with --new-revision to make a revision whose views start afresh, or \
                 give the file another name",
                a.name
            ),
        }),
    }
}

/// `stored` revised by `next`, a sweep of the same name with other
/// content. Refused as [`same_runs`] has it unless `new_revision`. A run
/// new to the sweep whose key `elsewhere` holds is shared: it is that
/// stored run of another sweep, not a new one.
pub fn revise(
    stored: &Sweep,
    next: Sweep,
    new_revision: bool,
    elsewhere: &HashMap<RunKey, JobId>,
) -> Result<(Sweep, Revision), SweepError> {
    if !new_revision {
        same_runs(stored, &next)?;
    }
    let mut keys: Vec<RunKey> = (0..stored.jobs.len()).map(|i| stored.key(i)).collect();
    let mut by_key: HashMap<RunKey, u32> = HashMap::with_capacity(keys.len());
    for (i, k) in keys.iter().enumerate().rev() {
        by_key.insert(k.clone(), i as u32);
    }
    let total = stored.jobs.len() + next.jobs.iter().zip(&next.keys).filter(|(_, k)| !by_key.contains_key(k)).count();
    if total > MAX_RUNS {
        let reason = format!(
            "the sweep would hold {total} runs over its revisions; the limit is {MAX_RUNS}: delete it and submit \
             the file afresh"
        );
        return Err(SweepError::Invalid { field: "w_j/seeds".into(), reason });
    }
    let (mut jobs, mut shared) = (stored.jobs.clone(), stored.shared.clone());
    // Groups are the new file's: a run both revisions hold takes its group
    // there (the same one unless the grid changed, which --new-revision
    // allows).
    let mut groups: Vec<u32> = (0..jobs.len()).map(|i| stored.group(i)).collect();
    let next_groups: Vec<u32> = (0..next.jobs.len()).map(|i| next.group(i)).collect();
    let (mut members, mut added, mut kept) = (Vec::with_capacity(next.jobs.len()), vec![], vec![]);
    let before: HashSet<usize> = stored.members().into_iter().collect();
    for ((spec, key), group) in next.jobs.into_iter().zip(next.keys).zip(next_groups) {
        let (i, fresh) = match by_key.get(&key) {
            Some(&i) => (i, false),
            None => {
                if let Some(id) = elsewhere.get(&key) {
                    shared.insert(jobs.len() as u32, id.clone());
                }
                jobs.push(spec);
                keys.push(key);
                groups.push(0);
                (jobs.len() as u32 - 1, true)
            }
        };
        groups[i as usize] = group;
        // A run an older revision held and the last one dropped comes
        // back into the views: added, though not new.
        if !fresh && before.contains(&(i as usize)) {
            kept.push(i);
        } else {
            added.push(i);
        }
        members.push(i);
    }
    let now: HashSet<u32> = members.iter().copied().collect();
    let dropped = stored.members().into_iter().map(|i| i as u32).filter(|i| !now.contains(i)).collect();
    let mut revisions = stored.revisions.clone();
    revisions.push(next.id.clone());
    let revision = Revision { number: 1 + revisions.len() as u32, id: next.id, added, kept, dropped };
    // Refinement decides its weights afresh from the new grid's runs (and
    // finds the runs of any weight it adds again by their keys).
    let sweep = Sweep {
        id: stored.id.clone(),
        file: next.file,
        jobs,
        refined: vec![],
        keys,
        members: Some(members),
        revisions,
        shared,
        content_ids: stored.content_ids,
        groups: if groups.iter().all(|&g| g == 0) { vec![] } else { groups },
    };
    Ok((sweep, revision))
}

#[cfg(test)]
mod tests;
