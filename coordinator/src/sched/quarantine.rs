//! Workers held back after faults of their own ([`Quarantine`]): a worker
//! that reports [`FAULTS`] failures of its own (a full disk, a local I/O
//! error) within [`WINDOW`] gets no lease for [`COOL_DOWN`], so that one
//! bad node cannot take job after job and fail each while healthy workers
//! wait. It ends early when the worker registers again (it then has a new
//! id). Kept in memory: a coordinator restart forgives every worker.

use std::collections::{HashMap, VecDeque};

use crate::model::ids::{Millis, WorkerId};

/// Faults of its own that quarantine a worker (our choice).
pub const FAULTS: usize = 3;
/// The time they must fall within, ms (our choice).
pub const WINDOW: Millis = 10 * 60 * 1000;
/// How long a quarantine lasts, ms (our choice).
pub const COOL_DOWN: Millis = 10 * 60 * 1000;

/// One quarantined worker.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Held {
    /// Until when.
    pub until: Millis,
    /// Why, in words: the count and the last reason.
    pub reason: String,
}

/// Faults by worker, and the quarantines they led to.
#[derive(Debug, Default)]
pub struct Quarantine {
    faults: HashMap<WorkerId, VecDeque<Millis>>,
    held: HashMap<WorkerId, Held>,
}

impl Quarantine {
    /// Counts a fault of `worker`'s own at `now`; the quarantine it starts,
    /// if this one makes [`FAULTS`] within [`WINDOW`].
    pub fn fault(&mut self, worker: &WorkerId, reason: &str, now: Millis) -> Option<Held> {
        let times = self.faults.entry(worker.clone()).or_default();
        times.push_back(now);
        while times.front().is_some_and(|&t| now.saturating_sub(t) > WINDOW) {
            times.pop_front();
        }
        if times.len() < FAULTS {
            return None;
        }
        times.clear();
        let minutes = WINDOW / 60_000;
        let held = Held {
            until: now + COOL_DOWN,
            reason: format!("{FAULTS} faults of its own within {minutes} min; the last: {reason}"),
        };
        self.held.insert(worker.clone(), held.clone());
        Some(held)
    }

    /// `worker`'s quarantine at `now`, if it is in one.
    pub fn of(&self, worker: &WorkerId, now: Millis) -> Option<&Held> {
        self.held.get(worker).filter(|h| h.until > now)
    }

    /// Every worker quarantined at `now`, by id.
    pub fn all(&self, now: Millis) -> Vec<(WorkerId, Held)> {
        let mut out: Vec<(WorkerId, Held)> =
            self.held.iter().filter(|(_, h)| h.until > now).map(|(w, h)| (w.clone(), h.clone())).collect();
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// Forgets `worker` (it is gone), and quarantines that have ended.
    pub fn forget(&mut self, worker: &WorkerId, now: Millis) {
        self.faults.remove(worker);
        self.held.remove(worker);
        self.held.retain(|_, h| h.until > now);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn three_faults_within_the_window_quarantine_a_worker_for_the_cool_down() {
        let (mut q, w, other) = (Quarantine::default(), WorkerId("w-a".into()), WorkerId("w-b".into()));
        assert_eq!(q.fault(&w, "disk full", 0), None);
        assert_eq!(q.fault(&w, "disk full", 1_000), None);
        assert_eq!(q.fault(&other, "oom", 1_500), None, "another worker's faults are its own");
        let held = q.fault(&w, "No space left on device", 2_000).unwrap();
        assert_eq!(held.until, 2_000 + COOL_DOWN);
        assert!(held.reason.contains("3 faults") && held.reason.ends_with("the last: No space left on device"));
        assert_eq!(q.of(&w, 2_001), Some(&held));
        assert_eq!(q.of(&other, 2_001), None);
        assert_eq!(q.all(2_001).len(), 1);
        assert_eq!(q.of(&w, 2_000 + COOL_DOWN), None, "the cool-down ends");
        assert!(q.all(2_000 + COOL_DOWN).is_empty());
    }

    #[test]
    fn faults_further_apart_than_the_window_do_not_add_up() {
        let (mut q, w) = (Quarantine::default(), WorkerId("w-a".into()));
        for i in 0..10 {
            assert_eq!(q.fault(&w, "x", i * (WINDOW / 2 + 1)), None, "fault {i}");
        }
        q.fault(&w, "x", 100 * WINDOW);
        q.fault(&w, "x", 100 * WINDOW + 1);
        assert!(q.fault(&w, "x", 100 * WINDOW + 2).is_some());
        q.forget(&w, 100 * WINDOW + 3);
        assert_eq!(q.of(&w, 100 * WINDOW + 3), None, "registering again ends it");
    }
}
