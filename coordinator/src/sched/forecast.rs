//! Forecast: when the open work ends, found by running the scheduler
//! forward on a virtual clock with each run's expected time ([`Pace`]).
//!
//! Why a simulation and not the work left divided by the slots: an
//! adaptive weight adds its next seed only once its runs so far have
//! finished, so its runs form a chain; and a chain's next run waits for a
//! free slot like any other. Work ÷ slots misses the chain, the longest
//! chain misses the wait, and studies end on exactly that: the last weight
//! still growing while the others' runs hold both workers. The simulation
//! leases as the table does (running jobs first, then queued ones in
//! lease order), adds each chain's next run when its runs so far are done,
//! and an adaptive sweep's remaining runs (front refinement) at once when
//! every chain of it has settled.
//!
//! [`Pace`]: crate::sched::pace::Pace

use std::cmp::Reverse;
use std::collections::{BinaryHeap, VecDeque};

/// One open run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Run {
    /// Seconds it has left.
    pub secs: f64,
    /// Whether a worker runs it now (else it waits in the queue).
    pub leased: bool,
    /// The chain (an adaptive weight, index into [`Work::chains`]) it
    /// belongs to, if any.
    pub chain: Option<usize>,
}

/// An adaptive weight that may add runs one after another.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Chain {
    /// Runs it adds, each once its runs so far are done.
    pub more: u64,
    /// Seconds each of them takes.
    pub secs: f64,
    /// Its sweep (index into [`Work::sweeps`]).
    pub sweep: usize,
    /// Whether its next run waits until no other chain of its sweep has
    /// a run open (the rule's decisions wait for the weights still
    /// running when `max_runs` leaves too few runs for every ask).
    pub waiting: bool,
}

/// What an adaptive sweep may add in all.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sweep {
    /// Runs it may add in all, its chains' included.
    pub budget: u64,
    /// Runs it adds at once when every chain of it has settled.
    pub last: u64,
    /// Seconds each of those takes.
    pub secs: f64,
}

/// The open work: runs in lease order, chains, adaptive sweeps.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Work {
    pub runs: Vec<Run>,
    pub chains: Vec<Chain>,
    pub sweeps: Vec<Sweep>,
}

/// A time on the virtual clock, ordered (never NaN: times are sums of
/// finite seconds, and a non-finite one is taken as 0).
#[derive(Debug, Clone, Copy)]
struct At(f64);

impl PartialEq for At {
    fn eq(&self, o: &At) -> bool {
        self.cmp(o).is_eq()
    }
}

impl Eq for At {}

impl PartialOrd for At {
    fn partial_cmp(&self, o: &At) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}

impl Ord for At {
    fn cmp(&self, o: &At) -> std::cmp::Ordering {
        self.0.total_cmp(&o.0)
    }
}

fn finite(secs: f64) -> f64 {
    if secs.is_finite() {
        secs.max(0.0)
    } else {
        0.0
    }
}

/// The simulation's state.
struct Clock<'a> {
    work: &'a Work,
    now: f64,
    free: usize,
    ends: BinaryHeap<Reverse<(At, usize)>>,
    queue: VecDeque<(f64, Option<usize>)>,
    /// Each chain's runs not yet done, and the runs it may still add.
    open: Vec<u64>,
    more: Vec<u64>,
    /// Each sweep's: runs it may still add, chain runs not yet done, runs
    /// its chains may still add, whether its last runs were queued, and
    /// its waiting chains.
    budget: Vec<u64>,
    sweep_open: Vec<u64>,
    sweep_more: Vec<u64>,
    released: Vec<bool>,
    waiting: Vec<Vec<usize>>,
    /// Whether each chain waits, and each sweep's runs open in chains
    /// that do not and its chains that may still ask for a run.
    waits: Vec<bool>,
    running_open: Vec<u64>,
    asking: Vec<u64>,
}

/// No chain: the key of a run that belongs to none in [`Clock::ends`].
const NONE: usize = usize::MAX;

impl Clock<'_> {
    fn start(&mut self, secs: f64, chain: Option<usize>) {
        self.ends.push(Reverse((At(self.now + finite(secs)), chain.unwrap_or(NONE))));
    }

    fn fill(&mut self) {
        while self.free > 0 {
            let Some((secs, chain)) = self.queue.pop_front() else { return };
            self.free -= 1;
            self.start(secs, chain);
        }
    }

    /// Queues chain `c`'s next run if its runs so far are done. As the
    /// rule does, a chain waits instead while the sweep's running chains
    /// have not all decided, if it waited already or if the runs the
    /// sweep may still add are fewer than the chains that may ask for one;
    /// `release` says they have all decided.
    fn grow(&mut self, c: usize, release: bool) {
        let chain = self.work.chains[c];
        let s = chain.sweep;
        if self.open[c] > 0 || self.more[c] == 0 || self.budget[s] == 0 {
            return;
        }
        let contended = self.budget[s] < self.asking[s];
        if !release && (self.waits[c] || contended) && self.running_open[s] > 0 {
            if !self.waits[c] {
                self.waits[c] = true;
                self.waiting[s].push(c);
            }
            return;
        }
        self.waits[c] = false;
        self.more[c] -= 1;
        if self.more[c] == 0 {
            self.asking[s] -= 1;
        }
        self.sweep_more[s] -= 1;
        self.budget[s] -= 1;
        self.open[c] += 1;
        self.sweep_open[s] += 1;
        self.running_open[s] += 1;
        self.queue.push_back((chain.secs, Some(c)));
    }

    /// Lets sweep `s`'s waiting chains decide, once none of its running
    /// chains has a run open.
    fn release(&mut self, s: usize) {
        if self.running_open[s] == 0 {
            let waiting = std::mem::take(&mut self.waiting[s]);
            for &w in &waiting {
                self.grow(w, true);
            }
        }
    }

    /// Queues sweep `s`'s last runs once every chain of it has settled.
    fn settle(&mut self, s: usize) {
        let settled = self.sweep_open[s] == 0 && (self.sweep_more[s] == 0 || self.budget[s] == 0);
        if self.released[s] || !settled {
            return;
        }
        self.released[s] = true;
        let sweep = self.work.sweeps[s];
        for _ in 0..sweep.last.min(self.budget[s]) {
            self.queue.push_back((sweep.secs, None));
        }
    }

    /// Chain `c`'s run ended: it decides, and if no running chain of its
    /// sweep has a run open now, the waiting ones decide with it.
    fn ended(&mut self, c: usize) {
        let s = self.work.chains[c].sweep;
        self.open[c] = self.open[c].saturating_sub(1);
        self.sweep_open[s] = self.sweep_open[s].saturating_sub(1);
        self.running_open[s] = self.running_open[s].saturating_sub(1);
        if self.running_open[s] == 0 {
            let waiting = std::mem::take(&mut self.waiting[s]);
            self.grow(c, true);
            for &w in &waiting {
                self.grow(w, true);
            }
        } else {
            self.grow(c, false);
        }
        self.settle(s);
    }
}

/// Seconds until `work` is done on `slots` job slots (at least as many
/// as run jobs now, at least one).
pub fn makespan(work: &Work, slots: usize) -> f64 {
    let leased = work.runs.iter().filter(|r| r.leased).count();
    let n = work.sweeps.len();
    let mut clock = Clock {
        work,
        now: 0.0,
        free: slots.max(leased).max(1) - leased,
        ends: BinaryHeap::with_capacity(slots.max(leased) + 1),
        queue: VecDeque::new(),
        open: vec![0; work.chains.len()],
        more: work.chains.iter().map(|c| c.more).collect(),
        budget: work.sweeps.iter().map(|s| s.budget).collect(),
        sweep_open: vec![0; n],
        sweep_more: vec![0; n],
        released: vec![false; n],
        waiting: vec![vec![]; n],
        waits: work.chains.iter().map(|c| c.waiting).collect(),
        running_open: vec![0; n],
        asking: vec![0; n],
    };
    // A chain of no sweep is no chain.
    let chain_of = |r: &Run| r.chain.filter(|&c| work.chains.get(c).is_some_and(|ch| ch.sweep < n));
    for (c, chain) in work.chains.iter().enumerate().filter(|(_, ch)| ch.sweep < n) {
        clock.sweep_more[chain.sweep] += chain.more;
        clock.asking[chain.sweep] += u64::from(chain.more > 0);
        if chain.waiting {
            clock.waiting[chain.sweep].push(c);
        }
    }
    for r in &work.runs {
        let chain = chain_of(r);
        if let Some(c) = chain {
            let s = work.chains[c].sweep;
            clock.open[c] += 1;
            clock.sweep_open[s] += 1;
            // A waiting chain has no run open; if it has, it runs.
            clock.waits[c] = false;
            clock.running_open[s] += 1;
        }
        if r.leased {
            clock.start(r.secs, chain);
        } else {
            clock.queue.push_back((r.secs, chain));
        }
    }
    for c in (0..work.chains.len()).filter(|&c| work.chains[c].sweep < n) {
        clock.grow(c, false);
    }
    for s in 0..n {
        clock.release(s);
        clock.settle(s);
    }
    clock.fill();
    while let Some(Reverse((At(end), c))) = clock.ends.pop() {
        clock.now = end;
        clock.free += 1;
        if c != NONE {
            clock.ended(c);
        }
        clock.fill();
    }
    clock.now
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(secs: f64, leased: bool, chain: Option<usize>) -> Run {
        Run { secs, leased, chain }
    }

    #[test]
    fn plain_runs_fill_the_slots_in_lease_order() {
        // Two slots: 10 and 4 run; the 6 queued takes the slot freed at 4
        // (ends at 10), the 5 the next (ends at 15).
        let work = Work {
            runs: vec![run(10.0, true, None), run(4.0, true, None), run(6.0, false, None), run(5.0, false, None)],
            ..Work::default()
        };
        assert_eq!(makespan(&work, 2), 15.0);
        // More slots than work: the longest run.
        assert_eq!(makespan(&work, 8), 10.0);
        // No slot alive: as if one ran, after the jobs running now.
        let queued = Work { runs: vec![run(3.0, false, None), run(4.0, false, None)], ..Work::default() };
        assert_eq!(makespan(&queued, 0), 7.0);
        assert_eq!(makespan(&Work::default(), 2), 0.0);
    }

    #[test]
    fn a_chain_adds_its_runs_one_after_another_and_each_waits_for_a_slot() {
        // Chain 0 has one run (2 s left) and adds two of 10 s; a queued
        // plain run of 20 s and a running one of 20 s hold both slots from
        // 2 s to 20 s: the chain's first run waits until 20, its second
        // starts at 30. Work ÷ slots says 31, the chain alone 22.
        let work = Work {
            runs: vec![run(2.0, true, Some(0)), run(20.0, true, None), run(20.0, false, None)],
            chains: vec![Chain { more: 2, secs: 10.0, sweep: 0, waiting: false }],
            sweeps: vec![Sweep { budget: 2, last: 0, secs: 10.0 }],
        };
        assert_eq!(makespan(&work, 2), 40.0);
        // The sweep's budget caps the chain: one run added, 20 + 10.
        let capped = Work { sweeps: vec![Sweep { budget: 1, last: 0, secs: 10.0 }], ..work.clone() };
        assert_eq!(makespan(&capped, 2), 30.0);
    }

    #[test]
    fn a_sweeps_last_runs_come_at_once_when_its_chains_have_settled() {
        // Chains 0 and 1 of sweep 0: one running each (5 s and 8 s), chain
        // 1 adds one of 10 s (8 to 18). Then 3 refinement runs of 4 s on
        // two slots: 18 to 22, 22 to 26. A budget of 3 leaves 2 of them.
        let work = Work {
            runs: vec![run(5.0, true, Some(0)), run(8.0, true, Some(1))],
            chains: vec![
                Chain { more: 0, secs: 10.0, sweep: 0, waiting: false },
                Chain { more: 1, secs: 10.0, sweep: 0, waiting: false },
            ],
            sweeps: vec![Sweep { budget: 4, last: 3, secs: 4.0 }],
        };
        assert_eq!(makespan(&work, 2), 26.0);
        let less = Work { sweeps: vec![Sweep { budget: 3, last: 3, secs: 4.0 }], ..work.clone() };
        assert_eq!(makespan(&less, 2), 22.0);
        // A chain with nothing open adds its run at once.
        let idle = Work {
            runs: vec![],
            chains: vec![Chain { more: 1, secs: 10.0, sweep: 0, waiting: false }],
            sweeps: vec![Sweep { budget: 1, last: 0, secs: 1.0 }],
        };
        assert_eq!(makespan(&idle, 2), 10.0);
    }

    #[test]
    fn a_waiting_chain_adds_its_run_once_the_running_chains_have_decided() {
        // Sweep 0 may add one run. Chain 1 runs (30 s left) and may add
        // one; chain 0, waiting, adds nothing before 30 s, then chain 1's
        // own run (10 s) takes the last of the budget: 40 s.
        let work = Work {
            runs: vec![run(30.0, true, Some(1))],
            chains: vec![
                Chain { more: 1, secs: 10.0, sweep: 0, waiting: true },
                Chain { more: 1, secs: 10.0, sweep: 0, waiting: false },
            ],
            sweeps: vec![Sweep { budget: 1, last: 0, secs: 10.0 }],
        };
        assert_eq!(makespan(&work, 2), 40.0);
        // Not told to wait, chain 0 still waits: two chains may ask for the
        // one run left.
        let mut contended = work.clone();
        contended.chains[0].waiting = false;
        assert_eq!(makespan(&contended, 2), 40.0);
        // With chain 1 asking for none, chain 0 adds its run at once.
        contended.chains[1].more = 0;
        assert_eq!(makespan(&contended, 2), 30.0);
        // Room for both: the waiting chain's run comes with chain 1's, at 30.
        let room = Work { sweeps: vec![Sweep { budget: 2, last: 0, secs: 10.0 }], ..work };
        assert_eq!(makespan(&room, 2), 40.0);
    }
}
