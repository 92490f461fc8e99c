//! Revisions and retries on a real sled directory: what is queued, kept
//! and dropped, what the views show, and that a restart keeps all of it.

use super::super::tests::{by, dir, open, result, SWEEP};
use super::*;
use crate::model::ids::WorkerId;
use crate::model::jobs::{Completion, Failure, Phase};
use crate::query::runs::Detail;
use crate::sched::requests::{LeaseReply, Revised};

fn worker(c: &Scheduler) -> WorkerId {
    c.register("h", 4, 0).unwrap().0
}

/// Leases and completes every queued job; returns their ids in order.
fn finish_all(c: &Scheduler, w: &WorkerId, now: Millis) -> Vec<JobId> {
    let mut done = vec![];
    while let LeaseReply::Job { job, .. } = c.lease(w, now).unwrap() {
        c.complete(&by(w, &job), &result(0.25), now).unwrap();
        done.push(job.id);
    }
    done
}

fn phases(c: &Scheduler, sweep: &SweepId) -> Vec<(f64, u64, Phase)> {
    c.snapshot(Some(sweep), 1).unwrap().jobs.iter().map(|j| (j.w_j, j.seed, j.phase)).collect()
}

#[test]
fn a_third_seed_trains_only_the_new_runs_and_keeps_every_result() {
    let d = dir();
    let c = open(d.path(), 0);
    let first = c.submit(SWEEP).unwrap();
    let w = worker(&c);
    let old = finish_all(&c, &w, 5);
    assert_eq!(old.len(), 4);
    let before: Vec<_> = old.iter().map(|id| c.store().metrics(id).unwrap()).collect();
    let three = SWEEP.replace("seeds = 2", "seeds = 3");
    let r = c.submit(&three).unwrap();
    assert_eq!((r.sweep.clone(), r.jobs, r.created), (first.sweep.clone(), 6, true));
    assert_eq!(r.revised, Some(Revised { number: 2, added: 2, kept: 4, dropped: 0 }));
    let mut new = finish_all(&c, &w, 6);
    new.sort();
    let record = c.store().sweep(&first.sweep).unwrap().unwrap();
    let mut want = [record.run_id(4), record.run_id(5)];
    want.sort();
    assert_eq!(new, want, "no old run is leased again");
    assert_eq!(old.iter().map(|id| c.store().metrics(id).unwrap()).collect::<Vec<_>>(), before);
    let again = c.submit(&three).unwrap();
    assert_eq!((again.created, again.jobs, again.revised), (false, 6, None), "idempotent");
    let data = c.results(Some(&first.sweep), Detail::Metrics).unwrap();
    let seeds: Vec<(f64, u64)> = data.runs.iter().map(|r| (r.run.w_j, r.run.seed)).collect();
    assert_eq!(seeds, [(0.0, 1), (0.0, 2), (0.0, 3), (0.01, 1), (0.01, 2), (0.01, 3)], "grid order");
    // The revision's own id names the sweep too, and a restart keeps all.
    let events = c.store().events().unwrap();
    let logged = events.iter().find(|e| e.contains("revision 2")).expect("the revision is an event");
    let alias = SweepId(logged.split(['(', ')']).nth(1).unwrap().to_owned());
    assert_eq!(c.resolve(&alias.0).unwrap(), first.sweep);
    drop(c);
    let c = open(d.path(), 10);
    assert_eq!(phases(&c, &alias).len(), 6);
    assert!(phases(&c, &first.sweep).iter().all(|p| p.2 == Phase::Succeeded));
    assert_eq!(c.resolve("t").unwrap(), first.sweep, "known by its name");
    assert!(matches!(c.lease(&w, 11).unwrap(), LeaseReply::Done));
}

#[test]
fn runs_a_revision_drops_leave_the_views_are_cancelled_and_come_back_as_they_were() {
    let d = dir();
    let c = open(d.path(), 0);
    let s = c.submit(SWEEP).unwrap().sweep;
    let w = worker(&c);
    // Finish (0, 1) whatever the lease order: lease all, give back the
    // others.
    let mut leased = vec![];
    while let LeaseReply::Job { job, spec, .. } = c.lease(&w, 1).unwrap() {
        leased.push((job, (spec.w_j, spec.seed)));
    }
    for (job, point) in &leased {
        match point {
            (0.0, 1) => assert_eq!(c.complete(&by(&w, job), &result(0.5), 2).unwrap(), Completion::Recorded),
            _ => c.release(&by(&w, job), 2).unwrap(),
        }
    }
    let one = SWEEP.replace("[0.0, 0.01]", "[0.01]");
    let r = c.submit_with(&one, false, 3).unwrap();
    assert_eq!(r.revised, Some(Revised { number: 2, added: 0, kept: 2, dropped: 2 }));
    assert_eq!(phases(&c, &s), [(0.01, 1, Phase::Queued), (0.01, 2, Phase::Queued)]);
    let dropped = c.job(&c.store().sweep(&s).unwrap().unwrap().run_id(1)).unwrap();
    assert_eq!(
        (dropped.state.clone(), dropped.reasons.last().unwrap().as_str()),
        (JobState::Cancelled, "dropped by revision 2")
    );
    assert_eq!(c.results(Some(&s), Detail::Metrics).unwrap().runs.len(), 2);
    // Back: the finished run keeps its result, the cancelled one is queued.
    let r = c.submit_with(SWEEP, false, 4).unwrap();
    assert_eq!(r.revised, Some(Revised { number: 3, added: 2, kept: 2, dropped: 0 }));
    let shown = phases(&c, &s);
    assert_eq!(shown[0], (0.0, 1, Phase::Succeeded));
    assert_eq!(shown[1], (0.0, 2, Phase::Queued));
    assert_eq!(c.store().sweep(&s).unwrap().unwrap().jobs.len(), 4, "no run stored twice");
}

#[test]
fn a_revision_that_changes_the_budgets_is_refused_and_stores_nothing_unless_asked() {
    let d = dir();
    let c = open(d.path(), 0);
    let s = c.submit(SWEEP).unwrap().sweep;
    let longer = SWEEP.replace("train_steps = 100", "train_steps = 200");
    let e = c.submit(&longer).unwrap_err().to_string();
    assert!(e.contains("train_steps") && e.contains("100 -> 200") && e.contains("--new-revision"), "{e}");
    assert_eq!(c.store().sweep(&s).unwrap().unwrap().jobs.len(), 4);
    assert_eq!(c.store().jobs().unwrap().len(), 4);
    let r = c.submit_with(&longer, true, 1).unwrap();
    assert_eq!(r.revised, Some(Revised { number: 2, added: 4, kept: 0, dropped: 4 }));
    let listed = c.snapshot(Some(&s), 1).unwrap().jobs;
    assert_eq!(listed.len(), 4);
    assert!(listed.iter().all(|j| j.phase == Phase::Queued && j.id >= JobId::of(&s, 4)));
}

#[test]
fn retry_queues_cancelled_and_failed_runs_afresh_and_diverged_ones_only_when_asked() {
    let d = dir();
    let c = open(d.path(), 0);
    let s = c.submit(&SWEEP.replace("checkpoint_every", "max_attempts = 1\ncheckpoint_every")).unwrap().sweep;
    let w = worker(&c);
    let lease = |now| match c.lease(&w, now).unwrap() {
        LeaseReply::Job { job, .. } => job,
        other => panic!("no job: {other:?}"),
    };
    let (a, b) = (lease(1), lease(1));
    c.fail(&by(&w, &a), &Failure::diverged("NaN in the critic"), 2).unwrap();
    c.fail(&by(&w, &b), &Failure::job("out of memory"), 2).unwrap();
    let done = lease(3);
    c.complete(&by(&w, &done), &result(0.0), 3).unwrap();
    assert_eq!(c.cancel(&s, 4).unwrap(), 1);
    assert!(matches!(c.lease(&w, 5).unwrap(), LeaseReply::Done));
    let r = c.retry(&s, false, 6).unwrap();
    assert_eq!(r, Retried { failed: 1, cancelled: 1, diverged: 0 });
    let again = c.job(&b.id).unwrap();
    assert_eq!(
        (again.state.clone(), again.failures, again.reasons.last().unwrap().as_str()),
        (JobState::Queued, 0, "retried at 6")
    );
    let next = lease(7);
    assert_eq!(next.id, b.id);
    assert!(next.attempt > b.attempt, "attempts go on rising, so old reports stay fenced");
    assert!(c.complete(&by(&w, &b), &result(0.0), 7).is_err());
    assert_eq!(c.job(&a.id).unwrap().state, JobState::Failed { diverged: true }, "a divergence is a result");
    let r = c.retry(&c.resolve("t").unwrap(), true, 8).unwrap();
    assert_eq!(r, Retried { failed: 0, cancelled: 0, diverged: 1 });
    assert_eq!(c.job(&a.id).unwrap().progress.0, 0, "it starts afresh");
    assert!(matches!(c.retry(&SweepId("nope".into()), false, 9), Err(CoordError::NotFound { .. })));
    assert_eq!(c.retry(&s, true, 9).unwrap().total(), 0, "nothing left to retry");
}
