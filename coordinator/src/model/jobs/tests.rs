//! The job state machine by hand: leases, fencing, expiry, failures,
//! release, cancellation and its older rows, state names.

use super::*;
use crate::model::attempts::{Blame, Ended};

const TTL: Millis = 15_000;

fn table(n: usize, max_attempts: u32) -> JobTable {
    let sweep = SweepId::from("s");
    JobTable::from_jobs((0..n).map(|i| Job {
        id: JobId::of(&sweep, i),
        sweep: sweep.clone(),
        state: JobState::Queued,
        attempt: Attempt(0),
        failures: 0,
        max_attempts,
        reasons: vec![],
        progress: (0, 100),
        history: Vec::new(),
    }))
}

fn w(s: &str) -> WorkerId {
    WorkerId::from(s)
}

#[test]
fn lease_heartbeat_complete_once() {
    let mut t = table(2, 3);
    let a = t.lease(&w("a"), 0, TTL, || false).unwrap();
    let b = t.lease(&w("b"), 0, TTL, || false).unwrap();
    assert_ne!(a.id, b.id);
    assert!(t.lease(&w("c"), 0, TTL, || false).is_none());
    assert_eq!(a.attempt, Attempt(1));
    t.heartbeat(&a.id, &w("a"), Attempt(1), (50, 100), 10_000, TTL).unwrap();
    // Renewed to 25 s: not expired at 20 s.
    assert!(t.expire(20_000).iter().all(|j| j != &a.id));
    assert_eq!(t.complete(&a.id, &w("a"), Attempt(1), 21_500), Ok(Completion::Recorded));
    assert_eq!(t.complete(&a.id, &w("a"), Attempt(1), 30_000), Ok(Completion::Duplicate));
    let done = t.get(&a.id).unwrap();
    assert_eq!(done.state, JobState::Succeeded { attempt: Attempt(1) });
    // Who ran it and for how long outlive the lease: leased at 0, its
    // result at 21.5 s (the duplicate changes nothing).
    let ran = done.latest().unwrap();
    assert_eq!((&ran.worker, ran.started), (&w("a"), 0));
    assert_eq!(ran.ended, Some(Ended { at: 21_500, how: Ending::Succeeded }));
    assert_eq!(ran.seconds(Some(99_000)), Some(21.5));
    // The other worker may not complete a job it never held.
    assert!(matches!(t.complete(&a.id, &w("b"), Attempt(2), 9), Err(TableError::Stale { .. })));
}

#[test]
fn expiry_requeues_with_a_new_attempt_and_fences_the_zombie() {
    let mut t = table(1, 3);
    let j = t.lease(&w("a"), 0, TTL, || false).unwrap();
    assert_eq!(t.expire(TTL + 1), vec![j.id.clone()]);
    assert_eq!(t.get(&j.id).unwrap().state, JobState::Queued);
    let again = t.lease(&w("b"), TTL + 2, TTL, || false).unwrap();
    assert_eq!(again.attempt, Attempt(2));
    // The new attempt's run, still going: 1 s so far at TTL + 1002.
    let ran = again.latest().unwrap();
    assert_eq!((&ran.worker, &ran.ended, ran.seconds(Some(TTL + 1_002))), (&w("b"), &None, Some(1.0)));
    assert_eq!(ran.seconds(None), None, "no clock, no time so far");
    // The zombie (attempt 1) wakes up: every report is refused.
    let before = t.clone();
    assert!(t.heartbeat(&j.id, &w("a"), Attempt(1), (99, 100), TTL + 3, TTL).is_err());
    assert!(t.complete(&j.id, &w("a"), Attempt(1), 9).is_err());
    assert!(t.fail(&j.id, &w("a"), Attempt(1), &Failure::job("x"), 9).is_err());
    assert!(t.release(&j.id, &w("a"), Attempt(1), 9).is_err());
    assert_eq!(t, before, "stale reports change nothing");
    assert_eq!(t.complete(&j.id, &w("b"), Attempt(2), 9), Ok(Completion::Recorded));
}

#[test]
fn max_attempts_then_failed_with_every_reason_and_divergence_is_final() {
    let mut t = table(2, 2);
    let j = t.lease(&w("a"), 0, TTL, || false).unwrap();
    t.fail(&j.id, &w("a"), Attempt(1), &Failure::job("disk full"), 1).unwrap();
    let j2 = t.lease(&w("a"), 1, TTL, || false).unwrap();
    assert_eq!(j2.id, j.id);
    assert_eq!(t.expire(1 + TTL + 1), vec![j.id.clone()]);
    let job = t.get(&j.id).unwrap();
    assert_eq!(job.state, JobState::Failed { diverged: false });
    assert_eq!(job.reasons.len(), 2);
    assert!(job.reasons[0].contains("disk full") && job.reasons[1].contains("lease expired"));

    let d = t.lease(&w("a"), 2, TTL, || false).unwrap();
    t.fail(&d.id, &w("a"), d.attempt, &Failure::diverged("training diverged"), 3).unwrap();
    assert_eq!(t.get(&d.id).unwrap().state, JobState::Failed { diverged: true });
    assert!(!t.any_open());
}

#[test]
fn release_requeues_without_a_failure_and_regrace_extends_leases() {
    let mut t = table(1, 1);
    let j = t.lease(&w("a"), 0, TTL, || false).unwrap();
    t.release(&j.id, &w("a"), Attempt(1), 5).unwrap();
    assert_eq!(t.get(&j.id).unwrap().failures, 0);
    let j = t.lease(&w("a"), 0, TTL, || false).unwrap();
    // Coordinator down for a minute, then restarted: leases get a grace.
    t.regrace(60_000, TTL);
    assert!(t.expire(60_000 + TTL - 1).is_empty());
    assert_eq!(t.expire(60_000 + TTL + 1), vec![j.id]);
}

#[test]
fn expiry_skips_its_scan_until_the_earliest_lease_ends_whatever_moved_it_sooner() {
    let mut t = table(4, 3);
    let a = t.lease(&w("a"), 10_000, TTL, || false).unwrap();
    // The scan finds the earliest end, 25 s; until then there is none.
    assert!(t.expire(11_000).is_empty());
    assert!(t.expire(25_000).is_empty());
    // A lease that ends sooner (its leaser's clock behind) is found,
    let b = t.lease(&w("b"), 0, TTL, || false).unwrap();
    assert_eq!(t.expire(15_001), vec![b.id.clone()]);
    // and so is a renewal by a clock set back (to end at 16 s),
    t.heartbeat(&a.id, &w("a"), a.attempt, (1, 100), 1_000, TTL).unwrap();
    assert_eq!(t.expire(16_001), vec![a.id.clone()]);
    // and a restart's grace that shortens a lease (45 s to 35 s),
    let c = t.lease(&w("c"), 30_000, TTL, || false).unwrap();
    assert!(t.expire(31_000).is_empty());
    t.regrace(20_000, TTL);
    assert!(t.expire(35_000).is_empty());
    assert_eq!(t.expire(35_001), vec![c.id.clone()]);
    // and a leased row added after a scan that found no lease at all.
    assert!(t.expire(40_000).is_empty());
    let sweep = SweepId::from("s");
    let d = Job {
        id: JobId::of(&sweep, 99),
        sweep,
        state: JobState::Leased { worker: w("d"), attempt: Attempt(1), lease_until: 41_000 },
        attempt: Attempt(1),
        failures: 0,
        max_attempts: 3,
        reasons: vec![],
        progress: (0, 100),
        history: Vec::new(),
    };
    t.insert(d.clone());
    assert_eq!(t.expire(41_001), vec![d.id]);
}

#[test]
fn cancel_closes_open_jobs_of_the_sweep() {
    let mut t = table(3, 3);
    let j = t.lease(&w("a"), 0, TTL, || false).unwrap();
    t.complete(&j.id, &w("a"), j.attempt, 9).unwrap();
    let all: Vec<JobId> = t.jobs().map(|j| j.id.clone()).collect();
    assert_eq!(t.close(&all, CANCELLED, 10).len(), 2, "the finished job stays as it was");
    assert!(!t.any_open());
    assert!(t.lease(&w("a"), 0, TTL, || false).is_none());
    let phases: Vec<Phase> = t.jobs().map(|j| j.state.phase()).collect();
    assert_eq!(phases, [Phase::Succeeded, Phase::Failed, Phase::Failed], "cancelled jobs show as failed");
    assert!(t.jobs().skip(1).all(|j| j.state == JobState::Cancelled && j.reasons == [CANCELLED]));
}

#[test]
fn every_attempt_is_kept_with_its_worker_start_end_and_ending() {
    let mut t = table(1, 3);
    let id = t.lease(&w("a"), 100, TTL, || false).unwrap().id;
    t.fail(&id, &w("a"), Attempt(1), &Failure::job("disk full"), 200).unwrap();
    t.lease(&w("b"), 300, TTL, || false).unwrap();
    t.release(&id, &w("b"), Attempt(2), 400).unwrap();
    t.lease(&w("c"), 500, TTL, || false).unwrap();
    t.expire(500 + TTL + 1);
    t.lease(&w("d"), 20_000, TTL, || false).unwrap();
    t.close(std::slice::from_ref(&id), CANCELLED, 21_000);
    type Row<'a> = (u32, &'a str, Millis, Option<(Millis, String)>);
    let got: Vec<Row> = t
        .get(&id)
        .unwrap()
        .history
        .iter()
        .map(|a| (a.attempt.0, a.worker.0.as_str(), a.started, a.ended.as_ref().map(|e| (e.at, e.how.describe()))))
        .collect();
    let want = [
        (1, "a", 100, Some((200, "failed: disk full".to_owned()))),
        (2, "b", 300, Some((400, "given back".to_owned()))),
        (3, "c", 500, Some((500 + TTL + 1, "lease expired".to_owned()))),
        (4, "d", 20_000, Some((21_000, "cancelled".to_owned()))),
    ];
    assert_eq!(got, want);
}

#[test]
fn rows_stored_before_the_history_keep_their_latest_attempt() {
    let sweep = SweepId::from("s");
    let old = format!(
        r#"{{"id":"{}","sweep":"s","state":{{"Succeeded":{{"attempt":2}}}},"attempt":2,"failures":1,"max_attempts":3,"reasons":["attempt 1 on a: lease expired"],"progress":[10,10],"ran":{{"worker":"b","started":5,"ended":70}}}}"#,
        JobId::of(&sweep, 0)
    );
    let job: Job = serde_json::from_str(&old).unwrap();
    let a = job.succeeded().unwrap();
    assert_eq!((a.attempt, a.worker.0.as_str(), a.seconds(None)), (Attempt(2), "b", Some(0.065)));
    // Written back, the row has a history and no `ran`, and reads the same.
    let text = serde_json::to_string(&job).unwrap();
    assert!(text.contains("\"history\"") && !text.contains("\"ran\""), "{text}");
    assert_eq!(serde_json::from_str::<Job>(&text).unwrap(), job);
}

#[test]
fn rows_cancelled_before_the_state_existed_are_upgraded() {
    let mut t = table(3, 3);
    let rows: Vec<Job> = t.jobs().cloned().collect();
    let mut old = rows.clone();
    old[0].state = JobState::Failed { diverged: false };
    old[0].reasons = vec![CANCELLED.into()];
    old[1].state = JobState::Failed { diverged: false };
    old[1].reasons = vec!["attempt 3 on w: lease expired".into()];
    let mut t2 = JobTable::from_jobs(old);
    assert_eq!(t2.upgrade_cancelled(), vec![rows[0].id.clone()]);
    assert_eq!(t2.get(&rows[0].id).unwrap().state, JobState::Cancelled);
    assert_eq!(t2.get(&rows[1].id).unwrap().state, JobState::Failed { diverged: false });
    assert!(t.upgrade_cancelled().is_empty());
}

#[test]
fn phase_names_round_trip() {
    for p in Phase::ALL {
        assert_eq!(p.as_str().parse::<Phase>(), Ok(p));
    }
    assert_eq!("cancelled".parse::<Phase>(), Err(UnknownPhase("cancelled".into())));
}

#[test]
fn jobs_are_leased_in_the_order_they_were_added_or_ranked_whatever_their_ids() {
    let row = |id: &str| Job {
        id: JobId::from(id),
        sweep: SweepId::from("s"),
        state: JobState::Queued,
        attempt: Attempt(0),
        failures: 0,
        max_attempts: 1,
        reasons: vec![],
        progress: (0, 1),
        history: Vec::new(),
    };
    let leases = |t: &mut JobTable| {
        std::iter::from_fn(|| t.lease(&w("a"), 0, TTL, || false).map(|j| j.id.0)).collect::<Vec<_>>()
    };
    let mut t = JobTable::from_jobs(["ff", "aa", "cc"].map(row));
    assert_eq!(leases(&mut t.clone()), ["ff", "aa", "cc"], "as added, not by id");
    // A restart ranks by the grids; ids it does not name keep their order
    // after them, and a job added later goes last.
    t.rank([JobId::from("cc"), JobId::from("zz"), JobId::from("ff")].iter());
    t.insert(row("00"));
    let first = t.lease(&w("a"), 0, TTL, || false).unwrap();
    t.release(&first.id, &w("a"), first.attempt, 1).unwrap();
    assert_eq!(first.id.0, "cc");
    assert_eq!(leases(&mut t), ["cc", "ff", "aa", "00"], "a released job keeps its place");
}

#[test]
fn a_workers_own_fault_counts_no_failure_until_the_job_faulted_on_max_attempts_workers() {
    let mut t = table(1, 2);
    let j = t.lease(&w("a"), 0, TTL, || false).unwrap();
    t.fail(&j.id, &w("a"), j.attempt, &Failure::worker("disk full"), 1).unwrap();
    let row = t.get(&j.id).unwrap();
    assert_eq!((row.state.clone(), row.failures), (JobState::Queued, 0), "a worker's fault spends no retry");
    assert_eq!(row.reasons, ["attempt 1 on a: worker fault: disk full"]);
    // Again on the same worker: still one worker, still not the job's.
    let j = t.lease(&w("a"), 2, TTL, || false).unwrap();
    t.fail(&j.id, &w("a"), j.attempt, &Failure::worker("disk full"), 3).unwrap();
    assert_eq!(t.get(&j.id).unwrap().failures, 0);
    // On a second worker too: two of max_attempts = 2 workers, so the job
    // is the common cause and the fault counts.
    let j = t.lease(&w("b"), 4, TTL, || false).unwrap();
    t.fail(&j.id, &w("b"), j.attempt, &Failure::worker("disk full"), 5).unwrap();
    assert_eq!(t.get(&j.id).unwrap().failures, 1);
    let j = t.lease(&w("c"), 6, TTL, || false).unwrap();
    t.fail(&j.id, &w("c"), j.attempt, &Failure { blame: Blame::Coordinator, ..Failure::worker("lost") }, 7).unwrap();
    assert_eq!(t.get(&j.id).unwrap().state, JobState::Failed { diverged: false });
}

#[test]
fn a_job_that_failed_on_a_worker_goes_to_another_while_one_is_alive() {
    let mut t = table(2, 3);
    let first = t.lease(&w("a"), 0, TTL, || true).unwrap();
    t.fail(&first.id, &w("a"), first.attempt, &Failure::worker("disk full"), 1).unwrap();
    // `a` asks again: the job it failed is first in line, but another
    // worker is alive, so `a` gets the other job...
    let next = t.lease(&w("a"), 2, TTL, || true).unwrap();
    assert_ne!(next.id, first.id);
    // ...and nothing more while only its failed job is queued.
    assert!(t.lease(&w("a"), 3, TTL, || true).is_none());
    // With no other worker alive, it gets it back rather than nobody.
    assert_eq!(t.lease(&w("a"), 4, TTL, || false).unwrap().id, first.id);
    let mut t = table(1, 3);
    let j = t.lease(&w("a"), 0, TTL, || true).unwrap();
    t.fail(&j.id, &w("a"), j.attempt, &Failure::worker("disk full"), 1).unwrap();
    assert_eq!(t.lease(&w("b"), 2, TTL, || panic!("not asked for another worker")).unwrap().id, j.id);
}
