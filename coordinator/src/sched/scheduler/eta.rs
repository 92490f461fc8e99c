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

impl Inner {
    /// Seconds until the open work is done on `slots` job slots, and the
    /// range it lies in; `None` before any pace is known.
    pub(super) fn eta(&self, slots: usize) -> (Option<f64>, Option<(f64, f64)>) {
        let time = |adds| self.work(adds).map(|w| forecast::makespan(&w, slots));
        let point = time(Adds::Likely);
        let (fast, slow) = self.pace.spread();
        let range = time(Adds::None).zip(time(Adds::Most)).map(|(lo, hi)| (lo * fast, hi * slow));
        (point, range.filter(|(lo, hi)| hi > lo))
    }

    /// The open work, with the runs adaptive sweeps that are not cancelled
    /// add as `adds` says.
    fn work(&self, adds: Adds) -> Option<Work> {
        let mut work = Work::default();
        // Each open run's chain: its adaptive sweep's weight, if open.
        let mut chain_of: HashMap<&JobId, usize> = HashMap::new();
        for (id, d) in &self.notes {
            let Some(e) = self.sweeps.get(id).filter(|e| !self.cancelled(e)) else { continue };
            let Some(spec) = e.members.first().and_then(|j| self.specs.get(j)) else { continue };
            let secs = self.pace.left(&OpenJob::fresh(spec.train_steps, spec.train_steps + spec.test_steps))?;
            let sweep = work.sweeps.len();
            let mut chained = 0;
            let mut chains: HashMap<(u64, u32), usize> = HashMap::new();
            for w in &d.weights {
                let more = adds.of(w.likely, w.most);
                chained += more;
                chains.insert((w.w_j.to_bits(), w.group), work.chains.len());
                work.chains.push(Chain { more, secs, sweep, waiting: w.waiting });
            }
            for (j, &(w_j, _)) in e.members.iter().zip(&e.at) {
                let group = e.groups.get(j).copied().unwrap_or(0);
                if let Some(&c) = chains.get(&(w_j.to_bits(), group)) {
                    chain_of.entry(j).or_insert(c);
                }
            }
            let budget = adds.of(d.outlook.likely, d.outlook.most);
            work.sweeps.push(forecast::Sweep { budget, last: budget.saturating_sub(chained), secs });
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
        Some(work)
    }
}
