//! A snapshot's ETA and its range: the open work as the forecast
//! ([`forecast`]) runs it, each run's time from the pace seen. A child
//! module of `scheduler`, so it reads `Inner` without widening it.
//!
//! Three forecasts: the point, with the runs adaptive sweeps likely add;
//! the range's bottom, with none added and every run as fast as the
//! fastest seen; its top, with all they may add and every run as slow as
//! the slowest.

use super::*;
use crate::sched::forecast::{self, Chain, Run, Work};

/// How many runs an adaptive sweep adds, in one forecast.
#[derive(Clone, Copy)]
enum Adds {
    None,
    Likely,
    Most,
}

impl Adds {
    fn of(self, likely: u64, most: u64) -> u64 {
        match self {
            Adds::None => 0,
            Adds::Likely => likely,
            Adds::Most => most,
        }
    }
}

/// What each chain and each sweep of a [`Work`] may add, likely and at
/// most: one walk over the open jobs serves all three forecasts.
#[derive(Default)]
struct Adding {
    /// Each chain's runs.
    chains: Vec<(u64, u64)>,
    /// Each sweep's runs in all, and those of its chains.
    sweeps: Vec<((u64, u64), (u64, u64))>,
}

impl Adding {
    /// Sets `work` to add as `adds` says.
    fn apply(&self, work: &mut Work, adds: Adds) {
        for (c, &(likely, most)) in work.chains.iter_mut().zip(&self.chains) {
            c.more = adds.of(likely, most);
        }
        for (s, &((likely, most), (chain_likely, chain_most))) in work.sweeps.iter_mut().zip(&self.sweeps) {
            s.budget = adds.of(likely, most);
            s.last = s.budget.saturating_sub(adds.of(chain_likely, chain_most));
        }
    }
}

impl Inner {
    /// Seconds until the open work is done on `slots` job slots, and the
    /// range it lies in; `None` before any pace is known.
    pub(super) fn eta(&self, slots: usize) -> (Option<f64>, Option<(f64, f64)>) {
        let Some((mut work, adding)) = self.work() else { return (None, None) };
        let mut time = |adds| {
            adding.apply(&mut work, adds);
            forecast::makespan(&work, slots)
        };
        let point = time(Adds::Likely);
        let (lo, hi) = (time(Adds::None), time(Adds::Most));
        let (fast, slow) = self.pace.spread();
        (Some(point), Some((lo * fast, hi * slow)).filter(|(lo, hi)| hi > lo))
    }

    /// The open work, adding nothing yet, and what adaptive sweeps that
    /// are not cancelled may add to it.
    fn work(&self) -> Option<(Work, Adding)> {
        if !self.pace.known() {
            return None;
        }
        let (mut work, mut adding) = (Work::default(), Adding::default());
        // Each open run's chain: its adaptive sweep's weight, if open.
        let mut chain_of: HashMap<&JobId, usize> = HashMap::new();
        for (id, d) in &self.notes {
            let Some(e) = self.sweeps.get(id).filter(|e| !self.cancelled(e)) else { continue };
            let Some(spec) = e.members.first().and_then(|j| self.specs.get(j)) else { continue };
            let secs = self.pace.left(&OpenJob::fresh(spec.train_steps, spec.train_steps + spec.test_steps))?;
            let sweep = work.sweeps.len();
            let mut chains: HashMap<(u64, u32), usize> = HashMap::new();
            let mut chained = (0, 0);
            for w in &d.weights {
                chained = (chained.0 + w.likely, chained.1 + w.most);
                chains.insert((w.w_j.to_bits(), w.group), work.chains.len());
                work.chains.push(Chain { more: 0, secs, sweep, waiting: w.waiting });
                adding.chains.push((w.likely, w.most));
            }
            for (j, &(w_j, _)) in e.members.iter().zip(&e.at) {
                let group = e.groups.get(j).copied().unwrap_or(0);
                if let Some(&c) = chains.get(&(w_j.to_bits(), group)) {
                    chain_of.entry(j).or_insert(c);
                }
            }
            work.sweeps.push(forecast::Sweep { budget: 0, last: 0, secs });
            adding.sweeps.push(((d.outlook.likely, d.outlook.most), chained));
        }
        for j in self.table.open_in_order() {
            let train_steps = self.specs.get(&j.id).map_or(0, |s| s.train_steps);
            let open = OpenJob {
                step: j.progress.0,
                train_steps,
                total: j.progress.1,
                leased: matches!(j.state, JobState::Leased { .. }),
                rate: self.pace.of(&j.id),
            };
            let secs = self.pace.left(&open)?;
            work.runs.push(Run { secs, leased: open.leased, chain: chain_of.get(&j.id).copied() });
        }
        Some((work, adding))
    }
}
