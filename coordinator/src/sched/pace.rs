//! Pace: how fast jobs move through each phase, learnt from the steps
//! their heartbeats report and from the runs that finished, and the time
//! to finish that it implies for the open jobs.
//!
//! Three things are learnt, each for what it predicts best:
//! - **A fresh run** (not yet started) takes as long as the whole runs seen
//!   took, on average, per step: warm-up, training, tests, uploads and all.
//!   An average over every such run, not a moving one, because which runs
//!   happen to be running says nothing of the runs to come, and run times
//!   spread by a quarter either way.
//! - **A running job** goes on at its own pace in the phase it is in. Jobs
//!   differ by that much, and a job that has been slow stays slow.
//! - **Each phase** (training, testing) has a rate of its own, a moving
//!   average over all jobs: a training step takes gradient updates and a
//!   test step does not, so one rate over both is far off at the switch. A
//!   running job's phase to come goes at that phase's rate, scaled by how
//!   fast the job is against the others in the phase it is in. A heartbeat
//!   that crosses from training to testing teaches nothing.

use std::collections::HashMap;

use statrs::distribution::{ContinuousCDF, StudentsT};

use crate::model::ids::Millis;
use crate::model::ids::{Attempt, JobId};

/// The weight of the newest sample in a moving average: enough to follow
/// a change of pace within a few heartbeats, little enough that one slow
/// heartbeat (a checkpoint upload) does not swing the estimate.
pub const NEWEST_WEIGHT: f64 = 0.2;

/// The coverage of the interval a run's time is taken to lie in, for the
/// ETA's range (our choice): 90%, so that a range holds through the
/// readings of a sweep rather than one in ten missing at each.
pub const PREDICTION: f64 = 0.9;

/// The last heartbeat seen of one job.
#[derive(Debug, Clone, Copy)]
struct Seen {
    attempt: Attempt,
    at: Millis,
    step: u64,
}

/// One running job's own pace: steps per second in the phase it is in.
#[derive(Debug, Clone, Copy)]
struct Own {
    testing: bool,
    rate: f64,
}

/// Whole runs' seconds per step: count, mean and spread (Welford's
/// running sums, so that none is kept).
#[derive(Debug, Default, Clone, Copy)]
struct Whole {
    n: u64,
    mean: f64,
    m2: f64,
    slowest: f64,
    fastest: f64,
}

impl Whole {
    fn add(&mut self, per_step: f64) {
        self.n += 1;
        let d = per_step - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (per_step - self.mean);
        self.slowest = if self.n == 1 { per_step } else { self.slowest.max(per_step) };
        self.fastest = if self.n == 1 { per_step } else { self.fastest.min(per_step) };
    }

    fn mean(&self) -> Option<f64> {
        (self.n > 0).then_some(self.mean)
    }
}

/// Steps per second of jobs in training and in testing, and seconds per
/// step of whole runs.
#[derive(Debug, Default)]
pub struct Pace {
    train: Option<f64>,
    test: Option<f64>,
    whole: Whole,
    last: HashMap<JobId, Seen>,
    own: HashMap<JobId, Own>,
    /// The attempts leased without a checkpoint: the time such an attempt
    /// takes to succeed is a whole run's.
    fresh: HashMap<JobId, Attempt>,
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
    /// Its own steps per second in the phase it is in, if it runs and has
    /// been seen ([`Pace::of`]).
    pub rate: Option<f64>,
}

impl OpenJob {
    /// A job not started.
    pub fn fresh(train_steps: u64, total: u64) -> OpenJob {
        OpenJob { step: 0, train_steps, total, leased: false, rate: None }
    }
}

fn average(old: Option<f64>, sample: f64) -> Option<f64> {
    Some(old.map_or(sample, |o| o + NEWEST_WEIGHT * (sample - o)))
}

impl Pace {
    /// Learns that `attempt` of `job` was leased, from its checkpoint
    /// (`resumes`) or from the start.
    pub fn leased(&mut self, job: &JobId, attempt: Attempt, resumes: bool) {
        self.forget(job);
        if !resumes {
            self.fresh.insert(job.clone(), attempt);
        }
    }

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
        let testing = if step <= train_steps {
            self.train = average(self.train, rate);
            false
        } else if prev.step >= train_steps {
            self.test = average(self.test, rate);
            true
        } else {
            // Across the switch: its pace in neither phase.
            self.own.remove(job);
            return;
        };
        let old = self.own.get(job).filter(|o| o.testing == testing).map(|o| o.rate);
        self.own.insert(job.clone(), Own { testing, rate: average(old, rate).unwrap_or(rate) });
    }

    /// Learns from `attempt` of `job` succeeding: `steps` in all in
    /// `seconds` of that attempt, a whole run's time if the attempt began
    /// at the start; then stops following the job.
    pub fn finished(&mut self, job: &JobId, attempt: Attempt, steps: u64, seconds: f64) {
        if self.fresh.get(job) == Some(&attempt) && steps > 0 && seconds > 0.0 {
            self.whole.add(seconds / steps as f64);
        }
        self.forget(job);
    }

    /// Whether anything has been learnt yet.
    pub fn known(&self) -> bool {
        self.train.is_some() || self.test.is_some() || self.whole.n > 0
    }

    /// Jobs' steps per second in training and in testing, once seen.
    pub fn rates(&self) -> (Option<f64>, Option<f64>) {
        (self.train, self.test)
    }

    /// Stops following `job` (it finished, or left the table).
    pub fn forget(&mut self, job: &JobId) {
        self.last.remove(job);
        self.own.remove(job);
        self.fresh.remove(job);
    }

    /// How much faster and slower than the average a run may go, as
    /// factors on a time (at most 1, at least 1): the fastest and slowest
    /// whole run seen, widened to a [`PREDICTION`] prediction interval of
    /// one more run's time, `mean ± t(n - 1) · sd · sqrt(1 + 1/n)`. The
    /// interval matters while few runs have finished: the slowest of four
    /// is no bound on the twelve to come. `(1, 1)` before a run has
    /// finished; the runs seen alone before two have.
    pub fn spread(&self) -> (f64, f64) {
        let w = &self.whole;
        if w.n == 0 || w.mean <= 0.0 {
            return (1.0, 1.0);
        }
        let (mut fast, mut slow) = (w.fastest / w.mean, w.slowest / w.mean);
        if let Some(t) = (w.n >= 2).then(|| StudentsT::new(0.0, 1.0, (w.n - 1) as f64).ok()).flatten() {
            let sd = (w.m2 / (w.n - 1) as f64).sqrt();
            let half = t.inverse_cdf(0.5 + PREDICTION / 2.0) * sd * (1.0 + 1.0 / w.n as f64).sqrt() / w.mean;
            if half.is_finite() {
                (fast, slow) = (fast.min(1.0 - half), slow.max(1.0 + half));
            }
        }
        (fast.clamp(0.0, 1.0), slow.max(1.0))
    }

    /// `job`'s own steps per second in the phase it is in.
    pub fn of(&self, job: &JobId) -> Option<f64> {
        self.own.get(job).map(|o| o.rate)
    }

    /// Seconds until one open job is done, if the pace is known (module
    /// docs): a fresh one as whole runs went, once one has finished; else
    /// each phase left at its rate, scaled by the job's own. A phase not
    /// yet seen goes at the other's rate (an unseen test phase costs at
    /// most as much as training); with neither seen, at whole runs' pace.
    pub fn left(&self, j: &OpenJob) -> Option<f64> {
        let step = j.step.min(j.total);
        if let (0, Some(per_step)) = (step, self.whole.mean()) {
            return Some(per_step * j.total as f64);
        }
        let whole = self.whole.mean().filter(|&p| p > 0.0).map(|p| 1.0 / p);
        let train = self.train.or(self.test).or(whole)?;
        let test = self.test.unwrap_or(train);
        let (train, test) = match j.rate.filter(|&r| r > 0.0) {
            Some(r) if step >= j.train_steps => (train, r),
            Some(r) => (r, test * r / train),
            None => (train, test),
        };
        let train_left = j.train_steps.saturating_sub(step);
        let test_left = j.total.saturating_sub(step.max(j.train_steps));
        Some(train_left as f64 / train + test_left as f64 / test)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(i: usize) -> JobId {
        JobId(format!("abc-{i:04}"))
    }

    fn open(step: u64, leased: bool) -> OpenJob {
        OpenJob { step, leased, ..OpenJob::fresh(1000, 1500) }
    }

    #[test]
    fn no_sample_no_eta() {
        let mut p = Pace::default();
        assert_eq!(p.left(&open(0, true)), None);
        p.observe(&job(0), Attempt(1), 100, 1000, 1_000);
        assert_eq!(p.left(&open(100, true)), None, "one heartbeat is not a rate");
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
        assert_eq!(p.left(&open(500, true)), Some(1000.0 / 70.0));
        // Crossing into the test phase teaches nothing; then 1000 test
        // steps/s, hand-worked: 250 steps in 0.25 s.
        p.observe(&job(0), Attempt(1), 1100, 1000, 5_000);
        assert_eq!((p.train, p.test), (Some(70.0), None));
        p.observe(&job(0), Attempt(1), 1350, 1000, 5_250);
        assert_eq!(p.test, Some(1000.0));
        // 150 test steps left at 1000/s.
        assert_eq!(p.left(&open(1350, true)), Some(0.15));
    }

    #[test]
    fn a_fresh_run_takes_the_mean_time_of_the_whole_runs_seen() {
        let mut p = Pace::default();
        for i in 0..3 {
            p.leased(&job(i), Attempt(1), false);
        }
        p.observe(&job(0), Attempt(1), 100, 1000, 0);
        // 1500 steps in 3 s, then in 5 s: 4 s a run on average (an EMA
        // would say 3.4 s).
        p.finished(&job(0), Attempt(1), 1500, 3.0);
        p.finished(&job(1), Attempt(1), 1500, 5.0);
        assert!(p.last.is_empty() && p.fresh.len() == 1, "a finished job is no longer followed");
        let fresh = OpenJob::fresh(1000, 1500);
        let near = |a: Option<f64>, b: f64| a.is_some_and(|a| (a - b).abs() < 1e-12);
        assert!(near(p.left(&fresh), 4.0));
        // Two runs, 3 s and 5 s: mean 4, sd sqrt(2); a 90% prediction
        // interval of one more is 4 ± t(1, 0.95) sqrt(2) sqrt(1.5), with
        // t = 6.3138: ± 10.94 s, past the 3 and 5 seen and past 0.
        let (fast, slow) = p.spread();
        let half = 6.313_751_514_675_05 * 2f64.sqrt() * 1.5f64.sqrt() / 4.0;
        assert!(fast == 0.0 && (slow - (1.0 + half)).abs() < 1e-9, "{fast} {slow}");
        // A resumed attempt's time is no whole run's.
        p.leased(&job(2), Attempt(2), true);
        p.finished(&job(2), Attempt(2), 1500, 0.5);
        assert!(near(p.left(&fresh), 4.0));
        // Nor is an attempt leased before this pace was (a restart).
        p.finished(&job(7), Attempt(1), 1500, 0.5);
        assert!(p.whole.n == 2 && near(p.left(&fresh), 4.0));
        // A started run goes at the phases' rates, the whole runs' pace
        // (375 steps/s) standing in for both before either is seen.
        assert!(near(p.left(&open(750, true)), 2.0));
    }

    #[test]
    fn a_running_job_goes_on_at_its_own_pace_and_its_tests_at_as_much_of_theirs() {
        let mut p = Pace::default();
        // Two jobs in training, at 100 and then 50 steps/s: the phase's
        // moving average is 100 + 0.2 (50 - 100) = 90; each job's own is
        // its own.
        p.observe(&job(0), Attempt(1), 0, 1000, 0);
        p.observe(&job(0), Attempt(1), 100, 1000, 1_000);
        p.observe(&job(1), Attempt(1), 0, 1000, 0);
        p.observe(&job(1), Attempt(1), 50, 1000, 1_000);
        assert_eq!((p.train, p.of(&job(0)), p.of(&job(1))), (Some(90.0), Some(100.0), Some(50.0)));
        // A job that tests at 450 steps/s: the test phase's rate.
        p.observe(&job(2), Attempt(1), 1000, 1000, 0);
        p.observe(&job(2), Attempt(1), 1450, 1000, 1_000);
        assert_eq!(p.test, Some(450.0));
        // The slow job, at step 50: 950 training steps at 50/s, then 500
        // test steps at 450 x 50 / 90 = 250/s: 19 + 2 s.
        let slow = OpenJob { step: 50, rate: p.of(&job(1)), ..open(50, true) };
        assert_eq!(p.left(&slow), Some(21.0));
        // In its tests, a job goes at its own test pace: 50 steps at 450/s.
        let testing = OpenJob { step: 1450, rate: p.of(&job(2)), ..open(1450, true) };
        assert!((p.left(&testing).unwrap() - 50.0 / 450.0).abs() < 1e-12);
        // Across the switch, a job's own training pace no longer holds.
        p.observe(&job(0), Attempt(1), 1100, 1000, 2_000);
        assert_eq!(p.of(&job(0)), None);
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
}
