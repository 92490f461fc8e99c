//! Every conversion between protobuf messages and the scheduler's domain
//! types, and the one mapping of [`CoordError`] to a gRPC status. A missing
//! or malformed field is `invalid_argument`, named.

use proto::v1 as pb;
use tonic::Status;

use crate::analysis::adaptive::outlook::Outlook;
use crate::analysis::aggregate::{Run, RunState};
use crate::error::CoordError;
use crate::model::attempts::Blame;
use crate::model::grid::Grid;
use crate::model::ids::{Attempt, JobId, SweepId, WorkerId};
use crate::model::jobs::{Failure, TableError};
use crate::model::quoted::bounded;
use crate::model::worker_keys::SessionError;
use crate::query::run_info::RunInfo;
use crate::query::runs::{RunData, SweepData};
use crate::query::snapshot::{JobStatus, QuarantinedWorker, Snapshot, SweepStatus};
use crate::sched::live::EpisodeEnd;
use crate::sched::requests::{LeaseProgress, LeaseRef, LeaseReply, Revised, Submitted};
use crate::sched::scheduler::Retried;
use crate::store::Event;
use crate::store::JobResult;

/// Maps every coordinator error to its gRPC status, its message bounded
/// ([`bounded`]): gRPC carries it in a header, which a long quote of the
/// input would overflow.
pub fn status_of(e: CoordError) -> Status {
    use tonic::Code;
    let code = match &e {
        CoordError::Invalid { .. } | CoordError::Id(_) | CoordError::Sweep(_) => Code::InvalidArgument,
        CoordError::Version { .. } | CoordError::Table(TableError::Stale { .. }) => Code::FailedPrecondition,
        CoordError::Table(TableError::UnknownJob(_)) | CoordError::NotFound { .. } => Code::NotFound,
        CoordError::Session(_) => Code::Unauthenticated,
        CoordError::Store(_) | CoordError::Panicked(_) => Code::Internal,
        // Workers retry `unavailable` with backoff.
        CoordError::Busy { .. } => Code::Unavailable,
    };
    let msg = match &e {
        CoordError::Session(SessionError::Missing) => {
            format!("no worker session key (metadata `{}`): register first", proto::SESSION_HEADER)
        }
        _ => e.to_string(),
    };
    Status::new(code, bounded(msg))
}

/// `failed_precondition` unless a worker speaks this build's protocol.
pub fn protocol_version(got: u32) -> Result<(), Status> {
    match got == proto::PROTOCOL_VERSION {
        true => Ok(()),
        false => Err(status_of(CoordError::Version { got, want: proto::PROTOCOL_VERSION })),
    }
}

fn invalid(field: impl Into<String>, reason: impl ToString) -> CoordError {
    CoordError::Invalid { field: field.into(), reason: reason.to_string() }
}

/// `Err(invalid_argument)` naming `field` when `v` is empty.
pub fn required(field: &str, v: &str) -> Result<(), Status> {
    if v.is_empty() {
        Err(Status::invalid_argument(format!("`{field}` is required")))
    } else {
        Ok(())
    }
}

/// A run named by a client: present, short and plain.
pub fn run_id(id: String) -> Result<JobId, Status> {
    required("job_id", &id)?;
    JobId::from_client("job_id", id).map_err(|e| status_of(e.into()))
}

/// A job reference with every field present.
pub fn lease_ref(r: Option<pb::JobRef>) -> Result<LeaseRef, Status> {
    let r = r.ok_or_else(|| Status::invalid_argument("`job` is required"))?;
    required("job.worker_id", &r.worker_id)?;
    required("job.job_id", &r.job_id)?;
    if r.attempt == 0 {
        return Err(Status::invalid_argument("`job.attempt` must be at least 1"));
    }
    Ok(LeaseRef { worker: WorkerId(r.worker_id), job: JobId(r.job_id), attempt: Attempt(r.attempt) })
}

/// One lease's progress in a heartbeat of `worker`'s, its episodes no more
/// than [`proto::MAX_EPISODES_PER_BEAT`].
pub fn progress(l: pb::LeaseProgress, worker: &WorkerId) -> Result<LeaseProgress, Status> {
    let by = lease_ref(l.job)?;
    if &by.worker != worker {
        return Err(Status::invalid_argument("`leases.job.worker_id` differs from `worker_id`"));
    }
    if l.recent_episodes.len() > proto::MAX_EPISODES_PER_BEAT {
        return Err(Status::invalid_argument(format!(
            "`leases.recent_episodes` has {} episodes; at most {} per heartbeat",
            l.recent_episodes.len(),
            proto::MAX_EPISODES_PER_BEAT
        )));
    }
    let recent = l
        .recent_episodes
        .iter()
        .map(|e| EpisodeEnd { end_step: e.end_step, episode_return: e.episode_return })
        .collect();
    // Before `first_episode`, workers sent the newest: the last is `episodes`.
    let first = match l.first_episode {
        0 => (l.episodes + 1).saturating_sub(l.recent_episodes.len() as u64).max(1),
        n => n,
    };
    Ok(LeaseProgress {
        job: by.job,
        attempt: by.attempt,
        step: l.step,
        total: l.total,
        episodes: l.episodes,
        recent,
        first,
    })
}

/// Most events an `Events` answer holds.
pub const EVENTS_PAGE: u32 = 1000;

/// An `Events` request's limit: 0 is a full page.
pub fn events_limit(limit: u32) -> Result<usize, Status> {
    match limit {
        0 => Ok(EVENTS_PAGE as usize),
        n if n <= EVENTS_PAGE => Ok(n as usize),
        n => Err(Status::invalid_argument(format!("`limit` {n} is not in 1..={EVENTS_PAGE}"))),
    }
}

/// A page of events on the wire, from `page` (up to one more than `limit`,
/// which says that more follow).
pub fn events_to_pb(mut page: Vec<Event>, limit: usize) -> pb::EventsResponse {
    let more = page.len() > limit;
    page.truncate(limit);
    let events = page.into_iter().map(|e| pb::Event { id: e.id, at_ms: e.at.unwrap_or(0), text: e.text }).collect();
    pb::EventsResponse { events, more }
}

/// Events from the wire.
pub fn events_from_pb(r: pb::EventsResponse) -> (Vec<Event>, bool) {
    let events =
        r.events.into_iter().map(|e| Event { id: e.id, at: (e.at_ms > 0).then_some(e.at_ms), text: e.text }).collect();
    (events, r.more)
}

/// A job reference on the wire.
pub fn pb_ref(worker: &WorkerId, job: &JobId, attempt: Attempt) -> pb::JobRef {
    pb::JobRef { worker_id: worker.0.clone(), job_id: job.0.clone(), attempt: attempt.0 }
}

/// A worker's failure report, its fault named ([`Blame`]); a fault this
/// build does not know is refused.
pub fn failure(r: pb::FailRequest) -> Result<(LeaseRef, Failure), Status> {
    let blame = match pb::Fault::try_from(r.fault) {
        Ok(pb::Fault::Job) => Blame::Job,
        Ok(pb::Fault::Worker) => Blame::Worker,
        Ok(pb::Fault::Coordinator) => Blame::Coordinator,
        Err(_) => return Err(Status::invalid_argument(format!("`fault` {} is none this coordinator knows", r.fault))),
    };
    if r.diverged && blame != Blame::Job {
        return Err(Status::invalid_argument("a divergence is the job's result: `fault` must be FAULT_JOB"));
    }
    Ok((lease_ref(r.job)?, Failure { reason: r.reason, diverged: r.diverged, blame }))
}

/// A lease answer on the wire.
pub fn lease_reply(worker: &WorkerId, reply: LeaseReply) -> Result<pb::LeaseResponse, Status> {
    use pb::lease_response::Reply;
    let reply = match reply {
        LeaseReply::Job { job, spec, has_checkpoint } => Reply::Job(pb::LeasedJob {
            job: Some(pb_ref(worker, &job.id, job.attempt)),
            spec_json: serde_json::to_string(&spec).map_err(|e| Status::internal(e.to_string()))?,
            has_checkpoint,
        }),
        LeaseReply::Wait => Reply::Wait(pb::Empty {}),
        LeaseReply::Done => Reply::Done(pb::Empty {}),
        LeaseReply::Quarantined { for_ms, reason } => Reply::Quarantined(pb::Quarantined { for_ms, reason }),
    };
    Ok(pb::LeaseResponse { reply: Some(reply) })
}

/// The result a worker reports. Every field is decoded here, at the door:
/// traces are stored as the worker sent them, so a text that does not
/// decode would otherwise be stored and break every later query of it.
pub fn job_result(r: pb::CompleteRequest) -> Result<(LeaseRef, JobResult), Status> {
    let by = lease_ref(r.job)?;
    let bad = |field: &str, e: serde_json::Error| Status::invalid_argument(format!("`{field}` is not valid: {e}"));
    serde_json::from_str::<worker::Traces>(&r.traces_json).map_err(|e| bad("traces_json", e))?;
    let result = JobResult {
        metrics: serde_json::from_str(&r.metrics_json).map_err(|e| bad("metrics_json", e))?,
        records: serde_json::from_str(&r.records_json).map_err(|e| bad("records_json", e))?,
        traces_json: r.traces_json,
    };
    Ok((by, result))
}

/// The snapshot on the wire.
pub fn submitted_to_pb(done: Submitted) -> pb::SubmitResponse {
    let r = done.revised.unwrap_or(Revised { number: 0, added: 0, kept: 0, dropped: 0 });
    pb::SubmitResponse {
        sweep_id: done.sweep.0,
        jobs: done.jobs as u32,
        created: done.created,
        revision: r.number,
        added: r.added as u32,
        kept: r.kept as u32,
        dropped: r.dropped as u32,
        shared: done.shared as u32,
    }
}

pub fn submitted_from_pb(r: pb::SubmitResponse) -> Submitted {
    let revised = (r.revision > 0).then_some(Revised {
        number: r.revision,
        added: r.added as usize,
        kept: r.kept as usize,
        dropped: r.dropped as usize,
    });
    let shared = r.shared as usize;
    Submitted { sweep: SweepId(r.sweep_id), jobs: r.jobs as usize, created: r.created, revised, shared }
}

pub fn retried_to_pb(sweep: SweepId, r: Retried) -> pb::RetryResponse {
    pb::RetryResponse {
        sweep_id: sweep.0,
        failed: r.failed as u32,
        cancelled: r.cancelled as u32,
        diverged: r.diverged as u32,
    }
}

pub fn retried_from_pb(r: &pb::RetryResponse) -> Retried {
    Retried { failed: r.failed as usize, cancelled: r.cancelled as usize, diverged: r.diverged as usize }
}

pub fn status_to_pb(s: &Snapshot) -> pb::StatusResponse {
    pb::StatusResponse {
        sweeps: s
            .sweeps
            .iter()
            .map(|w| pb::SweepStatus {
                sweep_id: w.id.0.clone(),
                name: w.name.clone(),
                cancelled: w.cancelled,
                note: w.note.clone(),
                more_runs_likely: w.outlook.map(|o| o.likely),
                more_runs_most: w.outlook.map(|o| o.most),
                started_ms: w.started.unwrap_or(0),
                ended_ms: w.ended.unwrap_or(0),
            })
            .collect(),
        jobs: s
            .jobs
            .iter()
            .map(|j| pb::JobStatus {
                job_id: j.id.0.clone(),
                sweep_id: j.sweep.0.clone(),
                also_in: j.also.iter().map(|s| s.0.clone()).collect(),
                w_j: j.w_j,
                seed: j.seed,
                state: j.phase.as_str().to_owned(),
                attempt: j.attempt.0,
                worker_id: j.worker.as_ref().map(|w| w.0.clone()).unwrap_or_default(),
                step: j.step,
                total: j.total,
                detail: j.detail.clone(),
                wall_seconds: j.seconds,
                group: j.group.clone(),
            })
            .collect(),
        workers_alive: s.workers_alive,
        eta_seconds: s.eta_seconds.unwrap_or(-1.0),
        eta_low_seconds: s.eta_range.map_or(-1.0, |r| r.0),
        eta_high_seconds: s.eta_range.map_or(-1.0, |r| r.1),
        next_page_token: s.next_page.as_ref().map(|j| j.0.clone()).unwrap_or_default(),
        quarantined: s
            .quarantined
            .iter()
            .map(|q| pb::QuarantinedWorker {
                worker_id: q.id.0.clone(),
                hostname: q.hostname.clone(),
                for_ms: q.for_ms,
                reason: q.reason.clone(),
            })
            .collect(),
    }
}

/// A snapshot from the wire; an unknown state name is refused.
pub fn status_from_pb(s: pb::StatusResponse) -> Result<Snapshot, CoordError> {
    let sweeps = s
        .sweeps
        .into_iter()
        .map(|w| SweepStatus {
            id: SweepId(w.sweep_id),
            name: w.name,
            cancelled: w.cancelled,
            note: w.note,
            outlook: w.more_runs_likely.zip(w.more_runs_most).map(|(likely, most)| Outlook { likely, most }),
            started: (w.started_ms > 0).then_some(w.started_ms),
            ended: (w.ended_ms > 0).then_some(w.ended_ms),
        })
        .collect();
    let jobs = s
        .jobs
        .into_iter()
        .map(|j| {
            Ok(JobStatus {
                phase: j.state.parse().map_err(|e| invalid("jobs.state", e))?,
                id: JobId(j.job_id),
                sweep: SweepId(j.sweep_id),
                also: j.also_in.into_iter().map(SweepId).collect(),
                w_j: j.w_j,
                seed: j.seed,
                attempt: Attempt(j.attempt),
                worker: (!j.worker_id.is_empty()).then_some(WorkerId(j.worker_id)),
                step: j.step,
                total: j.total,
                detail: j.detail,
                seconds: j.wall_seconds.filter(|s| s.is_finite() && *s >= 0.0),
                group: j.group,
            })
        })
        .collect::<Result<_, CoordError>>()?;
    let eta_seconds = (s.eta_seconds >= 0.0).then_some(s.eta_seconds);
    let next_page = (!s.next_page_token.is_empty()).then_some(JobId(s.next_page_token));
    let quarantined = s
        .quarantined
        .into_iter()
        .map(|q| QuarantinedWorker {
            id: WorkerId(q.worker_id),
            hostname: q.hostname,
            for_ms: q.for_ms,
            reason: q.reason,
        })
        .collect();
    let known = |x: f64| x.is_finite() && x >= 0.0;
    let eta_range = Some((s.eta_low_seconds, s.eta_high_seconds)).filter(|&(lo, hi)| known(lo) && known(hi) && hi > lo);
    Ok(Snapshot { sweeps, jobs, workers_alive: s.workers_alive, eta_seconds, eta_range, next_page, quarantined })
}

fn to_json<T: serde::Serialize>(v: &T, empty: bool) -> String {
    if empty {
        String::new()
    } else {
        serde_json::to_string(v).unwrap_or_default()
    }
}

/// The runs on the wire, one message each.
pub fn runs_to_pb(data: &SweepData) -> Vec<pb::RunResult> {
    data.runs
        .iter()
        .map(|r| pb::RunResult {
            sweep_id: data.id.0.clone(),
            sweep_name: data.name.clone(),
            grid: data.grid.clone(),
            job_id: r.job_id.0.clone(),
            w_j: r.run.w_j,
            seed: r.run.seed,
            state: r.run.state.as_str().into(),
            metrics_json: r.run.metrics.as_ref().map(|m| to_json(m, false)).unwrap_or_default(),
            records_json: to_json(&r.records, r.records.is_empty()),
            traces_json: to_json(&r.traces, r.traces.is_empty()),
            info_json: to_json(&r.info, false),
            adaptive_json: data.adaptive.as_ref().map(|a| to_json(a, false)).unwrap_or_default(),
            grid_json: to_json(&data.settings, data.settings.is_empty()),
            note: r.note.clone(),
        })
        .collect()
}

fn json<T: serde::de::DeserializeOwned + Default>(what: &str, job: &str, text: &str) -> Result<T, CoordError> {
    if text.is_empty() {
        return Ok(T::default());
    }
    serde_json::from_str(text).map_err(|e| invalid(format!("{what} of {job}"), e))
}

/// Rebuilds a sweep from the messages of the `Results` RPC.
pub fn runs_from_pb(msgs: Vec<pb::RunResult>) -> Result<SweepData, CoordError> {
    let first = msgs.first().ok_or_else(|| CoordError::NotFound { what: "runs of sweep", id: String::new() })?;
    let (id, name, grid) = (SweepId(first.sweep_id.clone()), first.sweep_name.clone(), first.grid.clone());
    let adaptive = (!first.adaptive_json.is_empty())
        .then(|| serde_json::from_str(&first.adaptive_json).map_err(|e| invalid("adaptive_json", e)))
        .transpose()?;
    let settings: Grid = (!first.grid_json.is_empty())
        .then(|| serde_json::from_str(&first.grid_json).map_err(|e| invalid("grid_json", e)))
        .transpose()?
        .unwrap_or_default();
    let mut runs = Vec::with_capacity(msgs.len());
    for m in msgs {
        let state: RunState = m.state.parse().map_err(|e| invalid("state", e))?;
        let metrics = (!m.metrics_json.is_empty())
            .then(|| serde_json::from_str(&m.metrics_json).map_err(|e| invalid(format!("metrics of {}", m.job_id), e)))
            .transpose()?;
        let info: RunInfo = json("run info", &m.job_id, &m.info_json)?;
        if u64::from(info.group) >= settings.groups() {
            let reason = format!("group {} of a grid of {} groups", info.group, settings.groups());
            return Err(invalid(format!("run info of {}", m.job_id), reason));
        }
        runs.push(RunData {
            records: json("records", &m.job_id, &m.records_json)?,
            traces: json("traces", &m.job_id, &m.traces_json)?,
            info,
            job_id: JobId(m.job_id),
            run: Run { w_j: m.w_j, seed: m.seed, state, metrics },
            note: m.note,
        });
    }
    Ok(SweepData { id, name, grid, runs, adaptive, settings })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::jobs::Phase;
    use crate::query::run_info::RunInfo;

    #[test]
    fn a_completion_whose_traces_do_not_decode_is_refused_naming_the_field() {
        let report = |traces_json: &str| pb::CompleteRequest {
            job: Some(pb::JobRef { worker_id: "w".into(), job_id: "j".into(), attempt: 1 }),
            metrics_json: serde_json::to_string(&sim_core::RunMetrics::default()).unwrap(),
            records_json: "[]".into(),
            traces_json: traces_json.into(),
        };
        for bad in ["{this is not json", "{}", "[[\"collision\", 3]]"] {
            let e = job_result(report(bad)).unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{bad}");
            assert!(e.message().starts_with("`traces_json` is not valid"), "{bad}: {}", e.message());
        }
        let (_, ok) = job_result(report("[[\"collision\",[]]]")).unwrap();
        assert_eq!(ok.traces_json, "[[\"collision\",[]]]", "stored as sent");
    }

    #[test]
    fn a_snapshot_survives_the_wire_and_an_unknown_state_is_refused() {
        let snap = Snapshot {
            sweeps: vec![SweepStatus {
                id: SweepId("s".into()),
                name: "n".into(),
                cancelled: true,
                note: "adaptive, 4 of at most 8 runs".into(),
                outlook: Some(Outlook { likely: 2, most: 4 }),
                started: Some(1_798_104_234_099),
                ended: None,
            }],
            jobs: vec![JobStatus {
                also: vec![SweepId("5beb16f83e32".into())],
                id: JobId("s-0000".into()),
                sweep: SweepId("s".into()),
                w_j: 0.015,
                seed: 3,
                phase: Phase::Leased,
                attempt: Attempt(2),
                worker: Some(WorkerId("w1".into())),
                step: 5,
                total: 10,
                seconds: Some(12.5),
                detail: "attempt 1 on w0: lease expired".into(),
                group: "ddpg.algorithm=td3".into(),
            }],
            workers_alive: 1,
            eta_seconds: Some(90.0),
            eta_range: Some((60.0, 240.0)),
            next_page: Some(JobId("s-0000".into())),
            quarantined: vec![QuarantinedWorker {
                id: WorkerId("w-9".into()),
                hostname: "node9".into(),
                for_ms: 540_000,
                reason: "3 faults of its own within 10 min; the last: disk full".into(),
            }],
        };
        assert_eq!(status_from_pb(status_to_pb(&snap)).unwrap(), snap);
        let mut wire = status_to_pb(&snap);
        wire.jobs[0].state = "cancelled".into();
        assert!(matches!(status_from_pb(wire), Err(CoordError::Invalid { field, .. }) if field == "jobs.state"));
    }

    #[test]
    fn runs_survive_the_wire() {
        let run = |state, metrics| RunData {
            job_id: JobId("s-0000".into()),
            run: Run { w_j: 0.5, seed: 1, state, metrics },
            records: vec![],
            traces: vec![],
            note: "its stored traces do not decode (x): left out".into(),
            info: RunInfo {
                train_steps: 3000,
                attempts: 2,
                worker: Some(WorkerId("w-1".into())),
                host: "node-1".into(),
                wall_seconds: Some(12.5),
                settings: [("ddpg.batch_size".to_owned(), serde_json::json!(256))].into(),
                ..Default::default()
            },
        };
        let m = sim_core::RunMetrics { episodes: 2, avg_jerk: 1.25, ..Default::default() };
        let data = SweepData {
            id: SweepId("s".into()),
            name: "n".into(),
            grid: vec![0.5],
            runs: vec![run(RunState::Succeeded, Some(m)), run(RunState::Pending, None)],
            adaptive: None,
            settings: Default::default(),
        };
        assert_eq!(runs_from_pb(runs_to_pb(&data)).unwrap(), data);
        // A grid travels, and a run's group must be one of it.
        let grid =
            Grid([("ddpg.algorithm".to_owned(), vec![serde_json::json!("ddpg"), serde_json::json!("td3")])].into());
        let mut gridded = SweepData { settings: grid, ..data.clone() };
        gridded.runs[1].info.group = 1;
        assert_eq!(runs_from_pb(runs_to_pb(&gridded)).unwrap(), gridded);
        gridded.runs[1].info.group = 2;
        let e = runs_from_pb(runs_to_pb(&gridded)).unwrap_err();
        assert!(matches!(&e, CoordError::Invalid { reason, .. } if reason.contains("group 2 of a grid of 2")), "{e:?}");
        let adaptive = crate::analysis::adaptive::Adaptive {
            min_seeds: 2,
            max_seeds: 5,
            ci_width: [("avg_jerk".to_owned(), 0.5)].into(),
            refine_front: 1,
            max_runs: 9,
        };
        let data = SweepData { adaptive: Some(adaptive), ..data };
        assert_eq!(runs_from_pb(runs_to_pb(&data)).unwrap(), data);
        let mut wire = runs_to_pb(&data);
        wire[0].adaptive_json = "{".into();
        assert!(matches!(runs_from_pb(wire), Err(CoordError::Invalid { field, .. }) if field == "adaptive_json"));
    }
}
