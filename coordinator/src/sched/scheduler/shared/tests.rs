//! Runs shared across sweeps, on a real sled directory: stored and trained
//! once, shown in every sweep that holds them, across a restart and in the
//! `--data` reads; cancel, retry and delete each keep the other sweep's.

use super::super::tests::{by, dir, open, result, SWEEP};
use super::super::Scheduler;
use crate::error::CoordError;
use crate::model::ids::Millis;
use crate::model::ids::{JobId, SweepId, WorkerId};
use crate::model::jobs::Phase;
use crate::query::runs::{self, Detail};
use crate::query::snapshot;
use crate::sched::requests::{LeaseReply, Revised};

/// `w_j` 0.01 and 0.02 with seeds 1 and 2: the runs at 0.01 are the ones
/// [`SWEEP`] (`w_j` 0 and 0.01) holds.
fn overlapping() -> String {
    SWEEP.replace("[0.0, 0.01]", "[0.01, 0.02]").replace("\"t\"", "\"u\"")
}

fn worker(c: &Scheduler) -> WorkerId {
    c.register("h", 4, 0).unwrap().0
}

/// Leases and completes every queued job, each with collision rate
/// `0.25 * seed` and jerk `100 w_j + seed`; returns their ids in lease
/// order.
fn finish_all(c: &Scheduler, w: &WorkerId, now: Millis) -> Vec<JobId> {
    let mut done = vec![];
    while let LeaseReply::Job { job, spec, .. } = c.lease(w, now).unwrap() {
        let mut done_with = result(0.25 * spec.seed as f64);
        done_with.metrics.avg_jerk = 100.0 * spec.w_j + spec.seed as f64;
        c.complete(&by(w, &job), &done_with, now).unwrap();
        done.push(job.id);
    }
    done
}

/// `(job id, w_j, seed, phase, listed under, also in)` of a sweep's view.
type Row = (JobId, f64, u64, Phase, SweepId, Vec<SweepId>);

fn view(c: &Scheduler, sweep: &SweepId) -> Vec<Row> {
    let jobs = c.snapshot(Some(sweep), 1).unwrap().jobs;
    jobs.into_iter().map(|j| (j.id, j.w_j, j.seed, j.phase, j.sweep, j.also)).collect()
}

/// What both sweeps show once all six runs are done.
fn check_views(c: &Scheduler, a: &SweepId, b: &SweepId) {
    let got = view(c, b);
    let shared: Vec<&Row> = got.iter().filter(|r| &r.4 == a).collect();
    assert_eq!(shared.len(), 2, "{got:?}");
    assert!(shared.iter().all(|r| r.1 == 0.01 && r.3 == Phase::Succeeded && &r.4 == a && r.5 == [b.clone()]));
    assert_eq!(view(c, a).len(), 4);
    assert_eq!(c.snapshot(None, 1).unwrap().jobs.len(), 6, "all sweeps: each run once");
    let run = |s: &SweepId, w_j: f64, seed: u64| {
        let data = c.results(Some(s), Detail::Metrics).unwrap();
        let r = data.runs.iter().find(|r| r.run.w_j == w_j && r.run.seed == seed).unwrap().clone();
        let m = r.run.metrics.unwrap();
        (r.job_id, m.collision_rate, m.avg_jerk)
    };
    assert_eq!(run(a, 0.01, 2), run(b, 0.01, 2), "the same run, the same result");
    assert_eq!((run(b, 0.01, 2).1, run(b, 0.01, 2).2), (0.5, 3.0));
    assert_eq!(run(b, 0.02, 1).2, 3.0, "u's own run at 0.02");
    let data = c.results(Some(b), Detail::Metrics).unwrap();
    let grid: Vec<(f64, u64)> = data.runs.iter().map(|r| (r.run.w_j, r.run.seed)).collect();
    assert_eq!(grid, [(0.01, 1), (0.01, 2), (0.02, 1), (0.02, 2)], "u's grid order");
}

#[test]
fn a_run_two_sweeps_hold_is_trained_once_and_shown_in_both_after_a_restart_too() {
    let d = dir();
    let (a, b, w) = {
        let c = open(d.path(), 0);
        let t = c.submit(SWEEP).unwrap();
        let u = c.submit(&overlapping()).unwrap();
        assert_eq!((t.shared, u.jobs, u.shared), (0, 4, 2), "u's two runs at w_j 0.01 are t's");
        let w = worker(&c);
        assert_eq!(finish_all(&c, &w, 5).len(), 6, "4 of t and 2 of u's own: no run twice");
        check_views(&c, &t.sweep, &u.sweep);
        (t.sweep, u.sweep, w)
    };
    let c = open(d.path(), 10);
    check_views(&c, &a, &b);
    assert!(matches!(c.lease(&w, 11).unwrap(), LeaseReply::Done), "nothing to train after a restart");
    drop(c);
    // A store no coordinator serves reads the same.
    let store = crate::store::once_released(|| crate::store::Store::open_existing(d.path())).unwrap();
    let snap = snapshot::from_store(&store, Some(&b)).unwrap();
    let listed: Vec<(JobId, SweepId, Vec<SweepId>)> = snap.jobs.into_iter().map(|j| (j.id, j.sweep, j.also)).collect();
    assert_eq!(listed.len(), 4);
    assert_eq!(
        listed.iter().filter(|(_, s, also)| s == &a && also == std::slice::from_ref(&b)).count(),
        2,
        "{listed:?}"
    );
    let data = runs::from_store(&store, Some(&b), Detail::Metrics).unwrap();
    assert!(data.runs.iter().all(|r| r.run.metrics.is_some()), "every run of u has its result");
}

#[test]
fn cancel_and_delete_keep_what_another_sweep_shows_and_retry_brings_it_back() {
    let d = dir();
    let c = open(d.path(), 0);
    let a = c.submit(SWEEP).unwrap().sweep;
    let b = c.submit(&overlapping()).unwrap().sweep;
    // Cancelling u closes its own runs; the shared ones go on for t.
    assert_eq!(c.cancel(&b, 1).unwrap(), 2);
    let open_in = |s: &SweepId| view(&c, s).iter().filter(|r| r.3 == Phase::Queued).count();
    assert_eq!((open_in(&a), open_in(&b)), (4, 2));
    // Cancelling t too closes them; retrying u queues its four again.
    assert_eq!(c.cancel(&a, 2).unwrap(), 4);
    let r = c.retry(&b, false, 3).unwrap();
    assert_eq!((r.cancelled, r.total()), (4, 4));
    assert_eq!((open_in(&a), open_in(&b)), (2, 4), "t shows the shared runs queued again");
    // t cannot go while u shows two of its runs; u can, leaving t whole.
    let e = c.delete(&a, true).unwrap_err();
    assert!(matches!(&e, CoordError::Invalid { reason, .. } if reason.contains(&b.0) && reason.starts_with("2 of")));
    assert_eq!(c.delete(&b, false).unwrap(), 2, "u's own runs only");
    assert_eq!(view(&c, &a).len(), 4);
    assert_eq!(c.snapshot(None, 4).unwrap().jobs.len(), 4);
    assert_eq!(c.delete(&a, false).unwrap(), 4);
    // With t gone, a sweep holding those runs trains them itself.
    let again = c.submit(&overlapping()).unwrap();
    assert_eq!((again.jobs, again.shared), (4, 0));
    assert!(view(&c, &again.sweep).iter().all(|r| r.4 == again.sweep && r.5.is_empty()));
}

#[test]
fn a_revision_and_an_unrelated_sweep_share_what_is_stored_and_train_the_rest() {
    let d = dir();
    let c = open(d.path(), 0);
    let a = c.submit(SWEEP).unwrap().sweep;
    let w = worker(&c);
    finish_all(&c, &w, 1);
    // u at w_j 0.02 only, then revised to 0.01 and 0.02: the new runs are t's.
    let b = c.submit(&overlapping().replace("[0.01, 0.02]", "[0.02]")).unwrap().sweep;
    let r = c.submit(&overlapping()).unwrap();
    assert_eq!((r.sweep.clone(), r.shared), (b.clone(), 2));
    assert_eq!(r.revised, Some(Revised { number: 2, added: 2, kept: 2, dropped: 0 }));
    let mut trained = finish_all(&c, &w, 2);
    trained.sort();
    let record = c.store().sweep(&b).unwrap().unwrap();
    let mut own = [record.run_id(0), record.run_id(1)];
    own.sort();
    assert_eq!(trained, own, "only u's own runs at 0.02 train");
    assert_eq!((record.shared.get(&2), record.shared.get(&3)), (Some(&view(&c, &a)[2].0), Some(&view(&c, &a)[3].0)));
    assert!(view(&c, &b).iter().all(|r| r.3 == Phase::Succeeded));
    // A revision dropping the shared runs hides them from u, not from t.
    let r = c.submit(&overlapping().replace("[0.01, 0.02]", "[0.02]")).unwrap();
    assert_eq!(r.revised.map(|v| v.dropped), Some(2));
    assert_eq!((view(&c, &a).len(), view(&c, &b).len()), (4, 2));
    assert!(view(&c, &a).iter().all(|r| r.3 == Phase::Succeeded && r.5.is_empty()));
}
