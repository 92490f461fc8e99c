//! What a job slot tells the coordinator at the end of a job
//! ([`Report`]): a result, a failure with whose fault it was, or the lease
//! given back; and sending it, retried while the coordinator is away.

use std::path::Path;

use proto::v1 as pb;
use tokio::sync::watch;
use tonic::Code;

use super::{faults, Client};
use crate::retry::{retry, Patience};
use crate::runner::JobError;
use crate::JobOutput;

/// What to tell the coordinator of a job's end.
pub(super) fn report_of(job: &pb::JobRef, outcome: Result<JobOutput, JobError>) -> anyhow::Result<Report> {
    Ok(match outcome {
        Ok(out) => Report::Complete(pb::CompleteRequest {
            job: Some(job.clone()),
            metrics_json: serde_json::to_string(&out.metrics)?,
            records_json: serde_json::to_string(&out.records)?,
            traces_json: serde_json::to_string(&out.traces)?,
        }),
        // Stopped by shutdown or revocation; a revoked lease refuses the
        // release, which is fine.
        Err(JobError::Stopped { step }) => {
            tracing::info!(job = %job.job_id, step, "stopped; releasing the lease");
            Report::Release(job.clone())
        }
        Err(e) => fail(job, e.to_string(), matches!(e, JobError::Diverged { .. }), faults::of_job_error(&e)),
    })
}

/// What a job slot tells the coordinator at the end of a job.
pub(super) enum Report {
    Complete(pb::CompleteRequest),
    Fail(pb::FailRequest),
    Release(pb::JobRef),
}

pub(super) fn fail(job: &pb::JobRef, reason: String, diverged: bool, fault: pb::Fault) -> Report {
    Report::Fail(pb::FailRequest { job: Some(job.clone()), reason, diverged, fault: fault.into() })
}

impl Report {
    /// A failure's reason with the paths in `work_dir` named relative to it.
    pub(super) fn within(self, work_dir: &Path) -> Self {
        match self {
            Report::Fail(mut f) => {
                f.reason = faults::relative(&f.reason, work_dir);
                Report::Fail(f)
            }
            other => other,
        }
    }
}

/// Sends `request`, retrying while the coordinator is away. A refusal
/// because the attempt was superseded is no error: another worker owns the
/// job now. Returns whether the coordinator answered (accepted or refused);
/// false when it could not be reached before exiting.
pub(super) async fn report(
    client: &Client,
    shutdown: &watch::Receiver<bool>,
    job: &pb::JobRef,
    request: Report,
) -> anyhow::Result<bool> {
    let sent = retry("report", Patience::new(shutdown, true), || {
        let (mut c, request) = (client.clone(), &request);
        async move {
            match request {
                Report::Complete(r) => c.complete(r.clone()).await.map(|_| ()),
                Report::Fail(r) => c.fail(r.clone()).await.map(|_| ()),
                Report::Release(j) => c.release(j.clone()).await.map(|_| ()),
            }
        }
    })
    .await;
    match sent {
        Ok(()) => Ok(true),
        // Superseded, or its sweep deleted: another worker owns the job,
        // or nobody does.
        Err(s) if matches!(s.code(), Code::FailedPrecondition | Code::NotFound) => {
            tracing::warn!(job = %job.job_id, "report refused: {}", s.message());
            Ok(true)
        }
        // Shutting down with the coordinator away: the lease will expire.
        Err(s) if *shutdown.borrow() => {
            tracing::warn!(job = %job.job_id, "not reported before exiting: {}", s.message());
            Ok(false)
        }
        Err(s) => Err(anyhow::anyhow!("reporting job {}: {}", job.job_id, s.message())),
    }
}
