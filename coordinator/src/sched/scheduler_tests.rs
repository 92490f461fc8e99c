//! The coordinator's state on a real sled directory, without a socket:
//! protocol versions, cancellation, and result queries across a restart.

use super::*;
use crate::analysis::aggregate::RunState;
use crate::sched::store::JobResult;

const SWEEP: &str =
    "name = \"t\"\nw_j = [0.0, 0.01]\nseeds = 2\ntrain_steps = 100\ntest_steps = 10\ncheckpoint_every = 50\n";

fn dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("state-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Opens the store in `d`, waiting (up to 10 s) for a previous handle's
/// background threads to release sled's file lock.
fn open(d: &std::path::Path, now: Millis) -> Coordinator {
    let start = std::time::Instant::now();
    loop {
        match Store::open(d) {
            Ok(store) => return Coordinator::open(store, 1_000, now).unwrap(),
            Err(_) if start.elapsed() < std::time::Duration::from_secs(10) => {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            Err(e) => panic!("opening {}: {e}", d.display()),
        }
    }
}

fn result(collisions: f64) -> JobResult {
    JobResult {
        metrics: sim_core::RunMetrics { episodes: 4, collision_rate: collisions, ..Default::default() },
        records: vec![],
        traces_json: "[]".into(),
    }
}

#[test]
fn a_worker_of_another_protocol_version_is_refused_and_not_stored() {
    let d = dir("version");
    let c = open(&d, 0);
    let e = c.register(proto::PROTOCOL_VERSION + 1, "h", 1, 0).unwrap_err();
    assert!(matches!(e, CoordError::Version { got, want } if got == want + 1 && want == proto::PROTOCOL_VERSION));
    assert!(c.store().workers().unwrap().is_empty());
    assert!(c.register(proto::PROTOCOL_VERSION, "h", 1, 0).is_ok());
}

#[test]
fn cancel_closes_open_jobs_revokes_leases_and_keeps_results() {
    let d = dir("cancel");
    let c = open(&d, 0);
    let (sweep, n, _) = c.submit(SWEEP).unwrap();
    assert_eq!(n, 4);
    let w = c.register(proto::PROTOCOL_VERSION, "h", 2, 0).unwrap();
    let LeaseReply::Job { job: first, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    c.complete(&w, &first.id, first.attempt, &result(0.25)).unwrap();
    let LeaseReply::Job { job: running, .. } = c.lease(&w, 2).unwrap() else { panic!("no job") };

    assert_eq!(c.cancel(&sweep).unwrap(), 3, "the leased job and the two queued ones");
    let progress = LeaseProgress { job: running.id.clone(), attempt: running.attempt, step: 5, total: 110 };
    assert_eq!(c.heartbeat(&w, &[progress], 3).unwrap(), vec![(running.id.clone(), running.attempt)]);
    assert_eq!(c.lease(&w, 4).unwrap(), LeaseReply::Done);
    let late = c.complete(&w, &running.id, running.attempt, &result(0.5));
    assert!(late.is_err(), "a cancelled attempt cannot report");

    let snap = c.snapshot(Some(&sweep), 5).unwrap();
    assert!(snap.sweeps[0].2, "marked cancelled");
    let data = c.results(Some(&sweep), Detail::Metrics).unwrap();
    let states: Vec<RunState> = data.runs.iter().map(|r| r.run.state).collect();
    assert_eq!(states, [RunState::Succeeded, RunState::Failed, RunState::Failed, RunState::Failed]);
    assert_eq!(data.runs[0].run.metrics.unwrap().collision_rate, 0.25);
    assert!(matches!(c.cancel(&SweepId("nope".into())), Err(CoordError::NotFound { .. })));
}

#[test]
fn results_of_a_partial_sweep_survive_a_restart() {
    let d = dir("restart");
    let sweep = {
        let c = open(&d, 0);
        let (sweep, ..) = c.submit(SWEEP).unwrap();
        let w = c.register(proto::PROTOCOL_VERSION, "h", 1, 0).unwrap();
        let LeaseReply::Job { job, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
        c.complete(&w, &job.id, job.attempt, &result(0.75)).unwrap();
        let LeaseReply::Job { .. } = c.lease(&w, 2).unwrap() else { panic!("no job") };
        sweep
    };
    let c = open(&d, 10);
    let data = c.results(None, Detail::Full).unwrap();
    assert_eq!(data.id, sweep);
    assert_eq!(data.grid, vec![0.0, 0.01]);
    let states: Vec<RunState> = data.runs.iter().map(|r| r.run.state).collect();
    assert_eq!(states, [RunState::Succeeded, RunState::Pending, RunState::Pending, RunState::Pending]);
    assert_eq!(data.runs[0].run.metrics.unwrap().collision_rate, 0.75);
    assert_eq!(crate::sched::runs::from_store(c.store(), Some(&sweep), Detail::Metrics).unwrap().runs.len(), 4);
}
