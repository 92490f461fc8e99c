//! Pace: how fast one job moves through each phase, learnt from the steps
//! its heartbeats report, and the time to finish that it implies for the
//! open jobs.
//!
//! Why per phase: a training step takes gradient updates and a test step
//! does not, so one rate over both (steps done ÷ time since start) makes an
//! ETA that is far too long once the jobs reach their tests, and far too
//! short while they are still in the random-action warm-up. Each phase's
//! rate is a moving average of the samples that fall wholly inside it; a
//! heartbeat that crosses from training to testing teaches nothing.

use std::collections::HashMap;

use crate::model::ids::Millis;
use crate::model::ids::{Attempt, JobId};

/// The weight of the newest sample in a phase's moving average: enough to
/// follow a warm-up ending within a few heartbeats, little enough that one
/// slow heartbeat (a checkpoint upload) does not swing the estimate.
pub const NEWEST_WEIGHT: f64 = 0.2;

/// The last heartbeat seen of one job.
#[derive(Debug, Clone, Copy)]
struct Seen {
    attempt: Attempt,
    at: Millis,
    step: u64,
}

/// Steps per second of one job, in training and in testing, and over
/// whole jobs (for jobs too short to heartbeat twice in a phase).
#[derive(Debug, Default)]
pub struct Pace {
    train: Option<f64>,
    test: Option<f64>,
    whole: Option<f64>,
    /// The slowest and the fastest whole job seen, steps per second.
    slowest: Option<f64>,
    fastest: Option<f64>,
    last: HashMap<JobId, Seen>,
    /// Each followed job's steps per second between its last two heartbeats.
    now: HashMap<JobId, f64>,
}

/// What the estimate needs of one open job.
#[derive(Debug, Clone, Copy)]
pub struct OpenJob {
    /// Steps done, training then testing.
    pub step: u64,
    /// The training budget: steps past it are test steps.
    pub train_steps: u64,
    /// Training plus test steps.
    pub total: u64,
    /// Whether a worker runs it now.
    pub leased: bool,
    /// How many such jobs (runs an adaptive sweep may add come as one
    /// entry); 1 for a job of the table.
    pub runs: u64,
}

fn average(old: Option<f64>, sample: f64) -> Option<f64> {
    Some(old.map_or(sample, |o| o + NEWEST_WEIGHT * (sample - o)))
}

impl Pace {
    /// Learns from a heartbeat saying `attempt` of `job` is at `step`.
    /// Samples are taken between heartbeats of the same attempt (a retry
    /// resumes from a checkpoint, so its steps go backwards).
    pub fn observe(&mut self, job: &JobId, attempt: Attempt, step: u64, train_steps: u64, now: Millis) {
        let seen = Seen { attempt, at: now, step };
        let Some(prev) = self.last.insert(job.clone(), seen) else { return };
        if prev.attempt != attempt || step <= prev.step || now <= prev.at {
            return;
        }
        let rate = (step - prev.step) as f64 / ((now - prev.at) as f64 / 1000.0);
        self.now.insert(job.clone(), rate);
        if step <= train_steps {
            self.train = average(self.train, rate);
        } else if prev.step >= train_steps {
            self.test = average(self.test, rate);
        }
    }

    /// Learns from a job that succeeded: `steps` in all in `seconds` of
    /// its attempt, then stops following it.
    pub fn finished(&mut self, job: &JobId, steps: u64, seconds: f64) {
        if steps > 0 && seconds > 0.0 {
            let rate = steps as f64 / seconds;
            self.whole = average(self.whole, rate);
            self.slowest = Some(self.slowest.map_or(rate, |s| s.min(rate)));
            self.fastest = Some(self.fastest.map_or(rate, |f| f.max(rate)));
        }
        self.forget(job);
    }

    /// One job's steps per second in training and in testing, once seen.
    pub fn rates(&self) -> (Option<f64>, Option<f64>) {
        (self.train, self.test)
    }

    /// Stops following `job` (it finished, or left the table).
    pub fn forget(&mut self, job: &JobId) {
        self.last.remove(job);
        self.now.remove(job);
    }

    /// How much faster and slower than the average the fastest and the
    /// slowest job seen ran, as factors on a time (at most 1, at least 1):
    /// an ETA range widened by them holds for jobs as fast and as slow as
    /// those seen. `(1, 1)` before a job has finished.
    pub fn spread(&self) -> (f64, f64) {
        match (self.whole, self.fastest, self.slowest) {
            (Some(avg), Some(fast), Some(slow)) if fast > 0.0 && slow > 0.0 => {
                ((avg / fast).min(1.0), (avg / slow).max(1.0))
            }
            _ => (1.0, 1.0),
        }
    }

    /// `job`'s steps per second between its last two heartbeats.
    pub fn of(&self, job: &JobId) -> Option<f64> {
        self.now.get(job).copied()
    }

    /// Seconds until the open jobs are done, if the pace is known: the
    /// larger of the longest job's time left and the total time left shared
    /// among as many workers as run jobs now (at least one). A phase not yet
    /// seen is taken at the other's rate, so an unseen test phase costs at
    /// most as much as training; with neither seen, both go at the pace of
    /// whole jobs. `None` before any sample.
    pub fn eta(&self, open: impl IntoIterator<Item = OpenJob>) -> Option<f64> {
        self.eta_on(open, 0)
    }

    /// [`Pace::eta`] shared among at least `slots` job slots (those of the
    /// workers alive): between one job's end and the next lease a worker
    /// runs nothing, and the work left is no more its alone for that.
    pub fn eta_on(&self, open: impl IntoIterator<Item = OpenJob>, slots: usize) -> Option<f64> {
        let train = self.train.or(self.test).or(self.whole)?;
        let test = self.test.unwrap_or(train);
        let (mut total, mut longest, mut running) = (0.0f64, 0.0f64, 0usize);
        for j in open {
            let step = j.step.min(j.total);
            let train_left = j.train_steps.saturating_sub(step);
            let test_left = j.total.saturating_sub(step.max(j.train_steps));
            let secs = train_left as f64 / train + test_left as f64 / test;
            total += secs * j.runs as f64;
            if j.runs > 0 {
                longest = longest.max(secs);
            }
            running += usize::from(j.leased);
        }
        Some(longest.max(total / running.max(slots).max(1) as f64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(i: usize) -> JobId {
        JobId(format!("abc-{i:04}"))
    }

    fn open(step: u64, leased: bool) -> OpenJob {
        OpenJob { step, train_steps: 1000, total: 1500, leased, runs: 1 }
    }

    #[test]
    fn the_work_left_is_shared_among_the_slots_alive_even_between_leases() {
        let mut p = Pace::default();
        p.observe(&job(1), Attempt(1), 100, 1000, 0);
        p.observe(&job(1), Attempt(1), 200, 1000, 1_000);
        // 100 steps/s: two fresh jobs of 1,000 training steps and 500 test
        // steps are 15 s each, one leased, the other's worker between jobs.
        let two = [open(0, true), open(0, false)];
        assert_eq!(p.eta(two), Some(30.0), "one running: the work is its alone");
        assert_eq!(p.eta_on(two, 2), Some(15.0), "two slots alive");
        assert_eq!(p.eta_on(two, 8), Some(15.0), "no job runs faster than its own time left");
    }

    #[test]
    fn no_sample_no_eta() {
        let mut p = Pace::default();
        assert_eq!(p.eta([open(0, true)]), None);
        p.observe(&job(0), Attempt(1), 100, 1000, 1_000);
        assert_eq!(p.eta([open(100, true)]), None, "one heartbeat is not a rate");
    }

    #[test]
    fn each_phase_has_its_own_rate() {
        let mut p = Pace::default();
        // Training: 100 steps in 2 s, then 300 in 2 s: 50, then
        // 50 + 0.2 (150 - 50) = 70 steps/s.
        p.observe(&job(0), Attempt(1), 100, 1000, 0);
        p.observe(&job(0), Attempt(1), 200, 1000, 2_000);
        p.observe(&job(0), Attempt(1), 500, 1000, 4_000);
        assert_eq!(p.train, Some(70.0));
        // An unseen test phase goes at the training rate: 500 train steps
        // and 500 test steps left = 1000 / 70 s.
        assert_eq!(p.eta([open(500, true)]), Some(1000.0 / 70.0));
        // Crossing into the test phase teaches nothing; then 1000 test
        // steps/s, hand-worked: 250 steps in 0.25 s.
        p.observe(&job(0), Attempt(1), 1100, 1000, 5_000);
        assert_eq!((p.train, p.test), (Some(70.0), None));
        p.observe(&job(0), Attempt(1), 1350, 1000, 5_250);
        assert_eq!(p.test, Some(1000.0));
        // 150 test steps left at 1000/s.
        assert_eq!(p.eta([open(1350, true)]), Some(0.15));
    }

    #[test]
    fn jobs_too_short_to_heartbeat_twice_teach_the_pace_of_whole_jobs() {
        let mut p = Pace::default();
        p.observe(&job(0), Attempt(1), 100, 1000, 0);
        // 1500 steps in 3 s, then 1500 in 5 s: 500, then 500 + 0.2 (300 - 500).
        p.finished(&job(0), 1500, 3.0);
        p.finished(&job(1), 1500, 5.0);
        assert_eq!(p.whole, Some(460.0));
        assert!(p.last.is_empty(), "a finished job is no longer followed");
        // Two whole jobs left, one running: 3000 / 460 s.
        assert_eq!(p.eta([open(0, true), open(0, false)]), Some(3000.0 / 460.0));
        // A phase's own rate wins once seen.
        p.observe(&job(2), Attempt(1), 0, 1000, 0);
        p.observe(&job(2), Attempt(1), 100, 1000, 1_000);
        assert_eq!(p.eta([open(0, true)]), Some(15.0));
    }

    #[test]
    fn a_retry_or_a_stale_report_is_no_sample() {
        let mut p = Pace::default();
        p.observe(&job(0), Attempt(1), 600, 1000, 0);
        p.observe(&job(0), Attempt(2), 700, 1000, 1_000);
        p.observe(&job(0), Attempt(2), 500, 1000, 2_000);
        p.observe(&job(0), Attempt(2), 500, 1000, 3_000);
        assert_eq!(p.train, None);
        p.forget(&job(0));
        p.observe(&job(0), Attempt(2), 600, 1000, 4_000);
        assert_eq!(p.train, None, "forgotten: the next heartbeat starts afresh");
    }

    #[test]
    fn time_left_is_shared_among_the_running_jobs_but_never_below_the_longest() {
        let mut p = Pace::default();
        p.observe(&job(0), Attempt(1), 0, 1000, 0);
        p.observe(&job(0), Attempt(1), 100, 1000, 1_000);
        p.observe(&job(1), Attempt(1), 1000, 1000, 0);
        p.observe(&job(1), Attempt(1), 1500, 1000, 1_000);
        // 100 train steps/s, 500 test steps/s. Whole jobs: 10 s + 1 s.
        let whole = || open(0, false);
        // Four whole jobs, two running: 44 s of work over 2 = 22 s.
        assert_eq!(p.eta([open(0, true), open(0, true), whole(), whole()]), Some(22.0));
        // One running job with 11 s left and three nearly done: 11 s.
        let nearly = || open(1499, true);
        let eta = p.eta([open(0, true), nearly(), nearly(), nearly()]).unwrap();
        assert!((eta - 11.0).abs() < 1e-12, "{eta}");
        // Nobody running: as if one were.
        assert_eq!(p.eta([whole(), whole()]), Some(22.0));
    }
}
