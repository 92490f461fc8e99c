//! What a local sweep shows while it runs, on stderr: on a terminal, one
//! bar for the whole sweep and one per running job; elsewhere (a log
//! file, `nohup`, a batch job), where bars draw nothing, a line every
//! `--progress-every` and one at the end ([`status::progress_line`]).

use std::collections::HashMap;
use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

use crate::model::ids::SweepId;
use crate::model::jobs::{now_ms, Phase};
use crate::output::status;
use crate::query::snapshot::Snapshot;
use crate::sched::scheduler::Scheduler;

/// Bars, lines, or nothing.
pub(super) enum Progress {
    Bars(Bars),
    Lines(Lines),
    Quiet,
}

impl Progress {
    /// Bars where stderr is a terminal, else lines every `every` (none
    /// when it is zero); nothing unless `shown`.
    pub(super) fn new(shown: bool, every: Duration) -> Self {
        match (shown, std::io::stderr().is_terminal()) {
            (false, _) => Self::Quiet,
            (true, true) => Self::Bars(Bars::new()),
            (true, false) if every.is_zero() => Self::Quiet,
            (true, false) => Self::Lines(Lines { every, last: None }),
        }
    }

    /// Shows where `sweep` stands now (called every half second).
    pub(super) fn update(&mut self, state: &Scheduler, sweep: &SweepId) {
        let Ok(snap) = state.snapshot(Some(sweep), now_ms()) else { return };
        match self {
            Self::Bars(b) => b.update(&snap),
            Self::Lines(l) => l.update(&snap, sweep, false),
            Self::Quiet => {}
        }
    }

    /// Shows where `sweep` ended: the bars' last state, or a last line.
    pub(super) fn finish(&mut self, state: &Scheduler, sweep: &SweepId) {
        let Ok(snap) = state.snapshot(Some(sweep), now_ms()) else { return };
        match self {
            Self::Bars(b) => {
                b.update(&snap);
                b.finish();
            }
            Self::Lines(l) => l.update(&snap, sweep, true),
            Self::Quiet => {}
        }
    }
}

/// Steps done in a sweep's runs.
fn steps(snap: &Snapshot) -> u64 {
    snap.jobs.iter().map(|j| j.step.min(j.total)).sum()
}

/// A line every `every`, with the pace since the line before.
pub(super) struct Lines {
    every: Duration,
    /// When the last line was written, and the steps done then.
    last: Option<(Instant, u64)>,
}

impl Lines {
    fn update(&mut self, snap: &Snapshot, sweep: &SweepId, last: bool) {
        let (now, done) = (Instant::now(), steps(snap));
        let Some((then, before)) = self.last else {
            // The first line at once: the log says the sweep began.
            self.write(snap, sweep, None, (now, done));
            return;
        };
        let elapsed = now.duration_since(then);
        // The last line is written unless the one before says it already.
        if (elapsed < self.every && !last) || (last && done == before) {
            return;
        }
        let pace = (elapsed.as_secs_f64() > 0.0).then(|| done.saturating_sub(before) as f64 / elapsed.as_secs_f64());
        self.write(snap, sweep, pace, (now, done));
    }

    fn write(&mut self, snap: &Snapshot, sweep: &SweepId, pace: Option<f64>, at: (Instant, u64)) {
        eprintln!("{}", status::progress_line(snap, sweep, pace, now_ms()));
        self.last = Some(at);
    }
}

/// One bar for the whole sweep and one per running job.
pub(super) struct Bars {
    multi: MultiProgress,
    total: ProgressBar,
    jobs: HashMap<String, ProgressBar>,
}

impl Bars {
    fn new() -> Self {
        let multi = MultiProgress::new();
        let style = ProgressStyle::with_template("{prefix:>22} [{bar:40}] {percent:>3}% {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
        let total = multi.add(ProgressBar::new(0).with_style(style).with_prefix("sweep"));
        Self { multi, total, jobs: HashMap::new() }
    }

    fn update(&mut self, snap: &Snapshot) {
        let (mut all, mut finished) = (0, 0);
        let jobs = &mut self.jobs;
        for job in &snap.jobs {
            let (step, total) = (job.step, job.total);
            all += total;
            finished += usize::from(!job.phase.is_open());
            let leased = job.phase == Phase::Leased;
            match (jobs.get(&job.id.0), leased) {
                (Some(bar), true) => bar.set_position(step),
                (None, true) => {
                    let bar = self.multi.add(ProgressBar::new(total).with_style(self.total.style()));
                    bar.set_prefix(format!("w_j={} seed={}", job.w_j, job.seed));
                    bar.set_position(step);
                    jobs.insert(job.id.0.clone(), bar);
                }
                (Some(_), false) => {
                    if let Some(bar) = jobs.remove(&job.id.0) {
                        bar.finish_and_clear();
                        self.multi.remove(&bar);
                    }
                }
                (None, false) => {}
            }
        }
        self.total.set_length(all);
        self.total.set_position(steps(snap));
        let eta = snap.eta_seconds.map_or(String::new(), |s| format!(", eta {}m{:02}s", s as u64 / 60, s as u64 % 60));
        self.total.set_message(format!("{finished}/{} runs done{eta}", snap.jobs.len()));
    }

    fn finish(&self) {
        for bar in self.jobs.values() {
            bar.finish_and_clear();
        }
        self.total.finish();
    }
}
