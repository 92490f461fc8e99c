//! The scheduler on a real sled directory, without a socket: sessions,
//! cancellation, the lock discipline, deletes, the ETA and live curves, and
//! result queries across a restart. Its checkpoints are tested beside
//! them, in `checkpoints/tests.rs`.

use super::*;
use crate::analysis::aggregate::RunState;
use crate::model::jobs::TableError;
use crate::store::{once_released, JobResult};

pub(super) const SWEEP: &str =
    "name = \"t\"\nw_j = [0.0, 0.01]\nseeds = 2\ntrain_steps = 100\ntest_steps = 10\ncheckpoint_every = 50\n";

pub(super) fn dir() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

pub(super) fn by(w: &WorkerId, job: &Job) -> LeaseRef {
    LeaseRef { worker: w.clone(), job: job.id.clone(), attempt: job.attempt }
}

/// Opens the store in `d`, once a dropped handle has let go of its lock.
pub(super) fn open(d: &std::path::Path, now: Millis) -> Scheduler {
    let store = once_released(|| Store::open(d)).unwrap_or_else(|e| panic!("opening {}: {e}", d.display()));
    Scheduler::open(store, 1_000, now).unwrap()
}

pub(super) fn result(collisions: f64) -> JobResult {
    JobResult {
        metrics: sim_core::RunMetrics {
            episodes: 4,
            collision_rate: collisions,
            success_rate: 1.0 - collisions,
            ..Default::default()
        },
        records: vec![],
        traces_json: "[]".into(),
    }
}

#[test]
fn a_session_outlives_a_restart_and_only_its_key_opens_it() {
    let d = dir();
    let (w, key) = {
        let c = open(d.path(), 0);
        c.register("h", 1, 0).unwrap()
    };
    let stored = once_released(|| Store::open_existing(d.path())).unwrap().workers().unwrap();
    assert_eq!(stored[0].session_digest, key.digest(), "the store keeps the digest");
    assert!(!format!("{stored:?}").contains(&key.0), "and never the key");
    let c = open(d.path(), 1);
    c.authenticate(&w, Some(&key.0)).unwrap();
    assert!(matches!(
        c.authenticate(&w, None),
        Err(CoordError::Session(crate::model::worker_keys::SessionError::Missing))
    ));
    assert!(matches!(c.authenticate(&w, Some("nope")), Err(CoordError::Session(_))));
    let unknown = WorkerId("w-unknown".into());
    assert!(matches!(c.authenticate(&unknown, Some(&key.0)), Err(CoordError::NotFound { .. })));
}

#[test]
fn a_session_check_does_not_wait_for_the_table_lock() {
    let d = dir();
    let c = std::sync::Arc::new(open(d.path(), 0));
    let (w, key) = c.register("h", 1, 0).unwrap();
    let held = c.lock();
    let (tx, rx) = std::sync::mpsc::channel();
    let checker = c.clone();
    std::thread::spawn(move || {
        let _ = tx.send(checker.authenticate(&w, Some(&key.0)).is_ok());
    });
    // With the table lock held here, a check that needed it never answers.
    assert_eq!(rx.recv_timeout(std::time::Duration::from_secs(30)), Ok(true));
    drop(held);
}

#[test]
fn cancel_closes_open_jobs_revokes_leases_and_keeps_results() {
    let d = dir();
    let c = open(d.path(), 0);
    let Submitted { sweep, jobs: n, .. } = c.submit(SWEEP).unwrap();
    assert_eq!(n, 4);
    let (w, _) = c.register("h", 2, 0).unwrap();
    let LeaseReply::Job { job: first, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    c.complete(&by(&w, &first), &result(0.25), 9).unwrap();
    let LeaseReply::Job { job: running, .. } = c.lease(&w, 2).unwrap() else { panic!("no job") };

    assert_eq!(c.cancel(&sweep, 3).unwrap(), 3, "the leased job and the two queued ones");
    let progress = LeaseProgress {
        job: running.id.clone(),
        attempt: running.attempt,
        step: 5,
        total: 110,
        episodes: 0,
        recent: vec![],
        first: 1,
    };
    assert_eq!(c.heartbeat(&w, &[progress], 3).unwrap().revoked, vec![(running.id.clone(), running.attempt)]);
    assert_eq!(c.lease(&w, 4).unwrap(), LeaseReply::Done);
    let late = c.complete(&by(&w, &running), &result(0.5), 9);
    assert!(late.is_err(), "a cancelled attempt cannot report");

    let snap = c.snapshot(Some(&sweep), 5).unwrap();
    assert!(snap.sweeps[0].cancelled, "marked cancelled");
    let data = c.results(Some(&sweep), Detail::Metrics).unwrap();
    let states: Vec<RunState> = data.runs.iter().map(|r| r.run.state).collect();
    assert_eq!(states, [RunState::Succeeded, RunState::Failed, RunState::Failed, RunState::Failed]);
    assert_eq!(data.runs[0].run.metrics.unwrap().collision_rate, 0.25);
    assert!(matches!(c.cancel(&SweepId("nope".into()), 5), Err(CoordError::NotFound { .. })));
}

#[test]
fn results_of_a_partial_sweep_survive_a_restart() {
    let d = dir();
    let sweep = {
        let c = open(d.path(), 0);
        let sweep = c.submit(SWEEP).unwrap().sweep;
        let (w, _) = c.register("h", 1, 0).unwrap();
        let LeaseReply::Job { job, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
        c.complete(&by(&w, &job), &result(0.75), 9).unwrap();
        let LeaseReply::Job { .. } = c.lease(&w, 2).unwrap() else { panic!("no job") };
        sweep
    };
    let c = open(d.path(), 10);
    let data = c.results(None, Detail::Full).unwrap();
    assert_eq!(data.id, sweep);
    assert_eq!(data.grid, vec![0.0, 0.01]);
    let states: Vec<RunState> = data.runs.iter().map(|r| r.run.state).collect();
    assert_eq!(states, [RunState::Succeeded, RunState::Pending, RunState::Pending, RunState::Pending]);
    assert_eq!(data.runs[0].run.metrics.unwrap().collision_rate, 0.75);
    assert_eq!(crate::query::runs::from_store(c.store(), Some(&sweep), Detail::Metrics).unwrap().runs.len(), 4);
}

/// Submits [`SWEEP`] and leases three of its jobs to one worker.
pub(super) fn three_leased(c: &Scheduler) -> (WorkerId, Vec<Job>) {
    c.submit(SWEEP).unwrap();
    let (w, _) = c.register("h", 3, 0).unwrap();
    let jobs = (0..3)
        .map(|_| match c.lease(&w, 1).unwrap() {
            LeaseReply::Job { job, .. } => *job,
            other => panic!("{other:?}"),
        })
        .collect();
    (w, jobs)
}

pub(super) fn ckpt(step: u64, tag: u8) -> Vec<(String, Vec<u8>)> {
    use worker::checkpoint::{replay_file_name, FileKind};
    vec![
        (replay_file_name(0, step), vec![tag; 8]),
        (FileKind::Nets { step }.name(), vec![tag; 3]),
        (FileKind::State { step }.name(), vec![tag; 2]),
    ]
}

#[test]
fn heartbeats_and_snapshots_wait_neither_for_store_writes_nor_for_transitions_waiting_their_turn() {
    let d = dir();
    let c = std::sync::Arc::new(open(d.path(), 0));
    c.submit(SWEEP).unwrap();
    let (w, _) = c.register("h", 2, 0).unwrap();
    let LeaseReply::Job { job: beating, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    let LeaseReply::Job { job: released, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    // A slow store write holds its turn...
    let writing = c.writes.wait(c.writes.ticket());
    // ...and a release, written behind it, waits for its own.
    let (c1, by1) = (c.clone(), by(&w, &released));
    let issued = c.writes.issued();
    let waiting = std::thread::spawn(move || c1.release(&by1, 3));
    let start = std::time::Instant::now();
    while c.writes.issued() == issued {
        assert!(start.elapsed() < std::time::Duration::from_secs(10), "the release never took its ticket");
        std::thread::yield_now();
    }
    let (tx, rx) = std::sync::mpsc::channel();
    let c2 = c.clone();
    std::thread::spawn(move || {
        let beat = LeaseProgress {
            job: beating.id.clone(),
            attempt: beating.attempt,
            step: 7,
            total: 110,
            episodes: 0,
            recent: vec![],
            first: 1,
        };
        let revoked = c2.heartbeat(&w, &[beat], 2).unwrap().revoked;
        let step = c2.snapshot(None, 3).unwrap().jobs.iter().map(|j| j.step).max();
        let _ = tx.send((revoked, step));
    });
    let got = rx.recv_timeout(std::time::Duration::from_secs(10)).expect("the heartbeat waited on the store");
    assert_eq!(got, (vec![], Some(7)));
    assert!(!waiting.is_finished(), "the release waits for its turn");
    drop(writing);
    waiting.join().unwrap().unwrap();
}

#[test]
fn an_implausible_result_is_refused_and_nothing_of_it_is_stored() {
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    let (w, _) = c.register("h", 1, 0).unwrap();
    assert!(w.0.starts_with("w-") && w.0.len() == 2 + 32 + 2, "128 random bits, then the host: {w}");
    assert_ne!(w, c.register("h", 1, 0).unwrap().0);
    let LeaseReply::Job { job, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    let mut bad = result(0.25);
    (bad.metrics.collision_rate, bad.metrics.avg_jerk) = (-5.0, 1e308);
    let e = c.complete(&by(&w, &job), &bad, 9).unwrap_err();
    assert!(matches!(&e, CoordError::Invalid { field, .. } if field.starts_with("metrics.")), "{e}");
    assert_eq!(c.store().result(&job.id).unwrap(), None);
    assert!(matches!(c.snapshot(None, 2).unwrap().jobs[0].phase, crate::model::jobs::Phase::Leased), "still running");
    assert_eq!(c.complete(&by(&w, &job), &result(0.25), 9).unwrap(), Completion::Recorded);
}

#[test]
fn status_pages_list_every_job_once_in_order_and_the_sweeps_first() {
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    c.submit(&SWEEP.replace("seeds = 2", "seeds = 3").replace("[0.0, 0.01]", "[0.02, 0.03]").replace("\"t\"", "\"u\""))
        .unwrap();
    let whole = c.snapshot(None, 1).unwrap();
    assert_eq!((whole.jobs.len(), whole.sweeps.len(), whole.next_page.clone()), (10, 2, None));
    let (mut after, mut pages, mut jobs) = (None, 0, vec![]);
    loop {
        let page = c.snapshot_page(None, after.as_ref(), 3, 1).unwrap();
        assert_eq!(page.sweeps.len(), if pages == 0 { 2 } else { 0 }, "sweeps on the first page only");
        assert!(page.jobs.len() <= 3);
        jobs.extend(page.jobs);
        pages += 1;
        match page.next_page {
            Some(next) => after = Some(next),
            None => break,
        }
    }
    assert_eq!((pages, jobs), (4, whole.jobs));
}

#[test]
fn delete_is_refused_while_jobs_run_unless_forced_and_removes_everything_of_the_sweep() {
    let d = dir();
    let c = open(d.path(), 0);
    let sweep = c.submit(SWEEP).unwrap().sweep;
    let (w, _) = c.register("h", 1, 0).unwrap();
    let LeaseReply::Job { job: first, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    c.put_checkpoint(&by(&w, &first), 50, &ckpt(50, 1)).unwrap();
    c.complete(&by(&w, &first), &result(0.25), 9).unwrap();
    let LeaseReply::Job { job: running, .. } = c.lease(&w, 2).unwrap() else { panic!("no job") };
    // Submitted after both leases, so that both are the first sweep's.
    let other = SWEEP.replace("seeds = 2", "seeds = 3").replace("[0.0, 0.01]", "[0.02, 0.03]");
    let keep = c.submit(&other.replace("\"t\"", "\"u\"")).unwrap().sweep;
    let e = c.delete(&sweep, false).unwrap_err();
    assert!(matches!(&e, CoordError::Invalid { reason, .. } if reason.contains("--force")), "{e}");
    assert_eq!(c.delete(&sweep, true).unwrap(), 4);
    assert!(matches!(c.delete(&sweep, true), Err(CoordError::NotFound { .. })));
    let beat = LeaseProgress {
        job: running.id.clone(),
        attempt: running.attempt,
        step: 1,
        total: 110,
        episodes: 0,
        recent: vec![],
        first: 1,
    };
    assert_eq!(c.heartbeat(&w, &[beat], 3).unwrap().revoked.len(), 1, "its worker is told to stop");
    assert!(matches!(c.release(&by(&w, &running), 5), Err(CoordError::Table(TableError::UnknownJob(_)))));
    assert_eq!(c.store().result(&first.id).unwrap(), None);
    assert_eq!(c.store().checkpoint(&first.id).unwrap(), None);
    drop(c);
    let c = open(d.path(), 10);
    let snap = c.snapshot(None, 11).unwrap();
    assert_eq!(snap.sweeps.iter().map(|s| s.id.clone()).collect::<Vec<_>>(), [keep]);
    assert!(snap.jobs.iter().all(|j| j.sweep != sweep) && snap.jobs.len() == 6);
}

#[test]
fn a_long_failure_reason_is_cut() {
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    let (w, _) = c.register("h", 1, 0).unwrap();
    let LeaseReply::Job { job, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    c.fail(&by(&w, &job), &Failure::job("é".repeat(100_000)), 5).unwrap();
    let detail = &c.snapshot(None, 2).unwrap().jobs[0].detail;
    assert!(detail.len() < 2100 && detail.ends_with('…'), "{} bytes", detail.len());
}

#[test]
fn the_eta_follows_the_reported_pace_of_each_phase() {
    let d = dir();
    let c = open(d.path(), 0);
    let (w, jobs) = three_leased(&c);
    assert_eq!(c.snapshot(None, 400).unwrap().eta_seconds, None, "no pace before two heartbeats");
    let beat = |step| LeaseProgress {
        job: jobs[0].id.clone(),
        attempt: jobs[0].attempt,
        step,
        total: 110,
        episodes: 0,
        recent: vec![],
        first: 1,
    };
    c.heartbeat(&w, &[beat(0)], 500).unwrap();
    assert!(c.running_paces().is_empty(), "no pace from one heartbeat");
    c.heartbeat(&w, &[beat(25)], 1_000).unwrap();
    assert_eq!(c.running_paces(), HashMap::from([(jobs[0].id.clone(), 50.0)]), "25 steps in 0.5 s");
    // 50 steps/s, the test phase taken at the same rate: the running job
    // has 75 + 10 steps left (1.7 s), the other three 110 each (2.2 s):
    // the queued one takes the first slot freed, at 1.7 s, and ends at 3.9.
    let eta = c.snapshot(None, 1_000).unwrap().eta_seconds.unwrap();
    assert!((eta - 3.9).abs() < 1e-9, "{eta}");
}

#[test]
fn heartbeats_draw_a_live_curve_until_the_result_and_implausible_episodes_renew_nothing() {
    use crate::sched::live::EpisodeEnd;
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    let (w, _) = c.register("h", 1, 0).unwrap();
    let LeaseReply::Job { job, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    let ep = |end_step, r| EpisodeEnd { end_step, episode_return: r };
    let beat = |episodes, first, recent: Vec<EpisodeEnd>| LeaseProgress {
        job: job.id.clone(),
        attempt: job.attempt,
        step: 60,
        total: 110,
        episodes,
        recent,
        first,
    };
    let held = |b: Beat| b.held;
    assert_eq!(
        held(c.heartbeat(&w, &[beat(3, 1, vec![ep(20, -3.0), ep(45, -1.0)])], 2).unwrap()),
        [(job.id.clone(), 2)]
    );
    // The third again with the second: the answer says from where to send.
    let again = beat(3, 2, vec![ep(45, -1.0), ep(60, 1.0)]);
    assert_eq!(held(c.heartbeat(&w, &[again], 3).unwrap()), [(job.id.clone(), 3)]);
    let curve = c.live_curve(&job.id).unwrap();
    assert_eq!(curve.points().iter().map(|p| p.end_step).collect::<Vec<_>>(), [20, 45, 60]);
    assert_eq!(c.recent_returns([&job.id]).get(&job.id), Some(&-1.0), "(-3 - 1 + 1) / 3");

    // Past the 100 training steps: the whole heartbeat is refused, and the
    // lease is not renewed by it.
    let lease_until = |c: &Scheduler| match c.job(&job.id).unwrap().state {
        JobState::Leased { lease_until, .. } => lease_until,
        other => panic!("{other:?}"),
    };
    let before = lease_until(&c);
    let e = c.heartbeat(&w, &[beat(4, 4, vec![ep(101, 0.0)])], 500).unwrap_err();
    assert!(e.to_string().contains("leases.recent_episodes"), "{e}");
    assert_eq!((lease_until(&c), c.live_curve(&job.id).unwrap().points().len()), (before, 3));

    c.complete(&by(&w, &job), &result(0.0), 9).unwrap();
    assert!(c.live_curve(&job.id).is_none(), "the stored records take over");
    let history = c.job(&job.id).unwrap().history;
    assert_eq!(history.len(), 1);
    assert!(history[0].succeeded() && history[0].seconds(None) == Some(0.008), "{history:?}");
}

#[test]
fn registrations_and_heartbeats_past_their_bounds_are_refused_and_change_nothing() {
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    for (host, slots, field) in [
        ("h", 0, "slots"),
        ("h", MAX_SLOTS + 1, "slots"),
        ("h", u32::MAX, "slots"),
        (&*"x".repeat(254), 1, "hostname"),
        ("a\u{202E}b", 1, "hostname"),
        ("a\nb", 1, "hostname"),
    ] {
        let e = c.register(host, slots, 0).unwrap_err();
        assert!(matches!(&e, CoordError::Invalid { field: f, .. } if f == field), "{e}");
    }
    assert!(c.store().workers().unwrap().is_empty(), "no refused registration is stored");
    assert!(c.register(&"x".repeat(253), MAX_SLOTS, 0).is_ok());
    let (w, _) = c.register("h", 1, 0).unwrap();
    let LeaseReply::Job { job, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    let beat = |step, total| LeaseProgress {
        job: job.id.clone(),
        attempt: job.attempt,
        step,
        total,
        episodes: 0,
        recent: vec![],
        first: 1,
    };
    // SWEEP's runs have 100 + 10 steps.
    for (step, total) in [(1_000_000_000_000_000, 110), (111, 110), (5, 111)] {
        let e = c.heartbeat(&w, &[beat(step, total)], 2).unwrap_err();
        assert!(matches!(&e, CoordError::Invalid { field, .. } if field == "leases.step"), "{e}");
    }
    assert_eq!(c.job(&job.id).unwrap().progress.0, 0, "a refused heartbeat moves nothing");
    assert!(c.heartbeat(&w, &[beat(110, 110)], 3).unwrap().revoked.is_empty());
    assert_eq!(c.job(&job.id).unwrap().progress.0, 110);
}

#[test]
fn a_worker_failing_jobs_with_faults_of_its_own_is_quarantined_and_the_others_work_on() {
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    let (bad, _) = c.register("bad-node", 1, 0).unwrap();
    let (good, _) = c.register("good-node", 1, 0).unwrap();
    for i in 0..crate::sched::quarantine::FAULTS as u64 {
        let LeaseReply::Job { job, .. } = c.lease(&bad, 10 + i).unwrap() else { panic!("no job for fault {i}") };
        c.fail(&by(&bad, &job), &Failure::worker("checkpoint I/O: No space left on device"), 10 + i).unwrap();
        assert_eq!(c.job(&job.id).unwrap().failures, 0, "charged to no job");
    }
    let LeaseReply::Quarantined { for_ms, reason } = c.lease(&bad, 20).unwrap() else {
        panic!("leased while quarantined")
    };
    assert!(for_ms > 0 && reason.contains("No space left"), "{for_ms} {reason}");
    let snap = c.snapshot(None, 20).unwrap();
    assert_eq!(snap.quarantined.len(), 1);
    assert_eq!((snap.quarantined[0].id.clone(), snap.quarantined[0].hostname.as_str()), (bad.clone(), "bad-node"));
    let events = c.store().events().unwrap();
    assert!(events.iter().any(|e| e.starts_with(&format!("worker {bad} quarantined for 10 min"))), "{events:?}");
    assert!(events.iter().any(|e| e.contains("failed, the worker's fault")), "{events:?}");
    // The healthy worker runs every job, the faulted ones included.
    let mut ran = 0;
    while let LeaseReply::Job { job, .. } = c.lease(&good, 30).unwrap() {
        c.complete(&by(&good, &job), &result(0.0), 31).unwrap();
        ran += 1;
    }
    assert_eq!(ran, 4);
    // Registering again is a new worker, with no quarantine.
    let (again, _) = c.register("bad-node", 1, 40).unwrap();
    assert!(!matches!(c.lease(&again, 41).unwrap(), LeaseReply::Quarantined { .. }));
}

#[test]
fn a_worker_gets_no_more_jobs_than_its_slots_and_registrations_are_rate_bounded() {
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    let (one, _) = c.register("one-slot", 1, 0).unwrap();
    let LeaseReply::Job { job, .. } = c.lease(&one, 1).unwrap() else { panic!("no job") };
    assert_eq!(c.lease(&one, 2).unwrap(), LeaseReply::Wait, "a slots = 1 worker holds one job");
    c.complete(&by(&one, &job), &result(0.0), 3).unwrap();
    assert!(matches!(c.lease(&one, 4).unwrap(), LeaseReply::Job { .. }), "its slot is free again");

    *lock(&c.registrations) = crate::sched::registrations::Registrations::drained(10);
    let before = c.store().workers().unwrap().len();
    let e = c.register("flood", 1, 10).unwrap_err();
    assert!(matches!(e, CoordError::Busy { what: "registrations", retry_ms: 10 }), "{e}");
    assert_eq!(c.store().workers().unwrap().len(), before, "nothing stored");
    assert!(c.register("later", 1, 20).is_ok(), "a moment later it is taken");
}

#[test]
fn the_first_tick_after_an_open_gives_every_lease_its_full_time_again() {
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    let (w, _) = c.register("h", 1, 0).unwrap();
    let LeaseReply::Job { job, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    // The store took 5 s to open, say: the lease's 1 s ran out meanwhile.
    c.regrace(5_000);
    assert_eq!(c.tick(5_500).unwrap(), 0, "no lease expires for the coordinator's own time");
    assert_eq!(c.job(&job.id).unwrap().attempt, job.attempt);
    assert_eq!(c.tick(6_001).unwrap(), 1, "a lease its worker does not renew still expires");
}

#[test]
fn a_query_leaves_out_what_of_a_stored_run_does_not_decode_and_names_it() {
    let d = dir();
    let c = open(d.path(), 0);
    let (w, jobs) = three_leased(&c);
    // A result stored before the door checked traces (older builds).
    let bad = JobResult { traces_json: "{this is not json".into(), ..result(0.0) };
    c.complete(&by(&w, &jobs[0]), &bad, 2).unwrap();
    c.complete(&by(&w, &jobs[1]), &result(0.25), 2).unwrap();
    let full = c.results(None, Detail::Full).unwrap();
    let notes: Vec<String> = full.notes().collect();
    assert_eq!(notes.len(), 1, "{notes:?}");
    assert!(notes[0].starts_with(&format!("run {}: its stored traces do not decode", jobs[0].id)), "{notes:?}");
    let run = full.runs.iter().find(|r| r.job_id == jobs[0].id).unwrap();
    assert_eq!(run.run.state, RunState::Succeeded, "its metrics still count");
    assert!(run.run.metrics.is_some() && run.traces.is_empty());
    assert_eq!(full.runs.iter().filter(|r| r.run.state == RunState::Succeeded).count(), 2);
    assert_eq!(c.results(None, Detail::Metrics).unwrap().notes().count(), 0, "metrics alone decode");
}
