//! The gRPC service: each handler converts the request (a missing or
//! malformed field is `invalid_argument`), calls [`Coordinator`], and
//! converts back. Errors become `Status` in one place, [`status_of`].

use std::pin::Pin;
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use proto::v1::coordinator_server::Coordinator as Rpc;
use proto::v1::{self as pb, lease_response::Reply};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use crate::sched::ids::{Attempt, JobId, SweepId, WorkerId};
use crate::sched::jobs::TableError;
use crate::sched::runs::Detail;
use crate::sched::scheduler::{CoordError, Coordinator, LeaseProgress, LeaseReply};
use crate::sched::store::JobResult;

/// Largest checkpoint accepted in one upload.
pub const MAX_CHECKPOINT_BYTES: usize = 1 << 30;

/// Milliseconds since the epoch.
pub fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// Maps every coordinator error to its gRPC status.
pub fn status_of(e: CoordError) -> Status {
    match &e {
        CoordError::Invalid { .. } | CoordError::Sweep(_) => Status::invalid_argument(e.to_string()),
        CoordError::Version { .. } | CoordError::Table(TableError::Stale { .. }) => {
            Status::failed_precondition(e.to_string())
        }
        CoordError::Table(TableError::UnknownJob(_)) | CoordError::NotFound { .. } => Status::not_found(e.to_string()),
        CoordError::Store(_) => Status::internal(e.to_string()),
    }
}

fn required(field: &str, v: &str) -> Result<(), Status> {
    if v.is_empty() {
        Err(Status::invalid_argument(format!("`{field}` is required")))
    } else {
        Ok(())
    }
}

/// A job reference with every field present.
struct JobRef {
    worker: WorkerId,
    job: JobId,
    attempt: Attempt,
}

impl TryFrom<Option<pb::JobRef>> for JobRef {
    type Error = Status;
    fn try_from(r: Option<pb::JobRef>) -> Result<Self, Status> {
        let r = r.ok_or_else(|| Status::invalid_argument("`job` is required"))?;
        required("job.worker_id", &r.worker_id)?;
        required("job.job_id", &r.job_id)?;
        if r.attempt == 0 {
            return Err(Status::invalid_argument("`job.attempt` must be at least 1"));
        }
        Ok(Self { worker: WorkerId(r.worker_id), job: JobId(r.job_id), attempt: Attempt(r.attempt) })
    }
}

fn pb_ref(worker: &WorkerId, job: &JobId, attempt: Attempt) -> pb::JobRef {
    pb::JobRef { worker_id: worker.0.clone(), job_id: job.0.clone(), attempt: attempt.0 }
}

/// The service over shared state.
pub struct Service {
    state: Arc<Coordinator>,
    heartbeat_ms: u64,
}

impl Service {
    /// A service over `state`; workers are told to heartbeat every `heartbeat_ms`.
    pub fn new(state: Arc<Coordinator>, heartbeat_ms: u64) -> Self {
        Self { state, heartbeat_ms }
    }

    /// Runs blocking state work (sled) off the async threads.
    async fn call<T: Send + 'static>(
        &self,
        f: impl FnOnce(&Coordinator) -> Result<T, CoordError> + Send + 'static,
    ) -> Result<T, Status> {
        let state = self.state.clone();
        tokio::task::spawn_blocking(move || f(&state))
            .await
            .map_err(|e| Status::internal(format!("handler panicked: {e}")))?
            .map_err(status_of)
    }
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<pb::CheckpointChunk, Status>> + Send>>;

#[tonic::async_trait]
impl Rpc for Service {
    async fn register(&self, req: Request<pb::RegisterRequest>) -> Result<Response<pb::RegisterResponse>, Status> {
        let r = req.into_inner();
        let (version, host, slots) = (r.protocol_version, r.hostname, r.slots);
        let id = self.call(move |s| s.register(version, &host, slots, now_ms())).await?;
        let ttl = self.state.lease_ttl;
        Ok(Response::new(pb::RegisterResponse { worker_id: id.0, lease_ttl_ms: ttl, heartbeat_ms: self.heartbeat_ms }))
    }

    async fn heartbeat(&self, req: Request<pb::HeartbeatRequest>) -> Result<Response<pb::HeartbeatResponse>, Status> {
        let r = req.into_inner();
        required("worker_id", &r.worker_id)?;
        let worker = WorkerId(r.worker_id);
        let mut leases = Vec::with_capacity(r.leases.len());
        for l in r.leases {
            let job = JobRef::try_from(l.job)?;
            if job.worker != worker {
                return Err(Status::invalid_argument("`leases.job.worker_id` differs from `worker_id`"));
            }
            leases.push(LeaseProgress { job: job.job, attempt: job.attempt, step: l.step, total: l.total });
        }
        // Memory only (no I/O): run inline rather than on the blocking pool.
        let revoked = self.state.heartbeat(&worker, &leases, now_ms()).map_err(status_of)?;
        let revoked = revoked.iter().map(|(j, a)| pb_ref(&worker, j, *a)).collect();
        Ok(Response::new(pb::HeartbeatResponse { revoked }))
    }

    async fn lease(&self, req: Request<pb::LeaseRequest>) -> Result<Response<pb::LeaseResponse>, Status> {
        let r = req.into_inner();
        required("worker_id", &r.worker_id)?;
        let worker = WorkerId(r.worker_id);
        let w = worker.clone();
        let reply = match self.call(move |s| s.lease(&w, now_ms())).await? {
            LeaseReply::Job { job, spec, has_checkpoint } => Reply::Job(pb::LeasedJob {
                job: Some(pb_ref(&worker, &job.id, job.attempt)),
                spec_json: serde_json::to_string(&spec).map_err(|e| Status::internal(e.to_string()))?,
                has_checkpoint,
            }),
            LeaseReply::Wait => Reply::Wait(pb::Empty {}),
            LeaseReply::Done => Reply::Done(pb::Empty {}),
        };
        Ok(Response::new(pb::LeaseResponse { reply: Some(reply) }))
    }

    async fn upload_checkpoint(
        &self,
        req: Request<Streaming<pb::CheckpointChunk>>,
    ) -> Result<Response<pb::Ack>, Status> {
        let mut stream = req.into_inner();
        let mut files: Vec<(String, Vec<u8>)> = Vec::new();
        let (mut job, mut step, mut total, mut complete) = (None, 0, 0usize, false);
        while let Some(chunk) = stream.next().await {
            let c = chunk?;
            if job.is_none() {
                job = Some(JobRef::try_from(c.job)?);
                step = c.step;
            }
            required("file", &c.file)?;
            total += c.data.len();
            if total > MAX_CHECKPOINT_BYTES {
                return Err(Status::resource_exhausted(format!("checkpoint larger than {MAX_CHECKPOINT_BYTES} bytes")));
            }
            match files.last_mut() {
                Some((name, data)) if *name == c.file => data.extend_from_slice(&c.data),
                _ => files.push((c.file, c.data.to_vec())),
            }
            if c.last {
                complete = true;
                break;
            }
        }
        let job = job.ok_or_else(|| Status::invalid_argument("empty checkpoint upload"))?;
        if !complete {
            return Err(Status::invalid_argument("checkpoint upload ended without `last`"));
        }
        self.call(move |s| s.put_checkpoint(&job.worker, &job.job, job.attempt, step, &files)).await?;
        Ok(Response::new(pb::Ack {}))
    }

    type DownloadCheckpointStream = ChunkStream;

    async fn download_checkpoint(&self, req: Request<pb::JobRef>) -> Result<Response<ChunkStream>, Status> {
        let job = JobRef::try_from(Some(req.into_inner()))?;
        let (w, j, a) = (job.worker.clone(), job.job.clone(), job.attempt);
        let ckpt = self
            .call(move |s| s.checkpoint(&w, &j, a))
            .await?
            .ok_or_else(|| Status::not_found(format!("job {} has no checkpoint", job.job)))?;
        let chunks = proto::checkpoint_chunks(pb_ref(&job.worker, &job.job, job.attempt), ckpt.step, &ckpt.files);
        let chunks: Vec<Result<pb::CheckpointChunk, Status>> = chunks.into_iter().map(Ok).collect();
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks))))
    }

    async fn complete(&self, req: Request<pb::CompleteRequest>) -> Result<Response<pb::Ack>, Status> {
        let r = req.into_inner();
        let job = JobRef::try_from(r.job)?;
        let bad = |field: &str, e: serde_json::Error| Status::invalid_argument(format!("`{field}` is not valid: {e}"));
        let result = JobResult {
            metrics: serde_json::from_str(&r.metrics_json).map_err(|e| bad("metrics_json", e))?,
            records: serde_json::from_str(&r.records_json).map_err(|e| bad("records_json", e))?,
            traces_json: r.traces_json,
        };
        self.call(move |s| s.complete(&job.worker, &job.job, job.attempt, &result)).await?;
        Ok(Response::new(pb::Ack {}))
    }

    async fn fail(&self, req: Request<pb::FailRequest>) -> Result<Response<pb::Ack>, Status> {
        let r = req.into_inner();
        let job = JobRef::try_from(r.job)?;
        let (reason, diverged) = (r.reason, r.diverged);
        self.call(move |s| s.fail(&job.worker, &job.job, job.attempt, &reason, diverged)).await?;
        Ok(Response::new(pb::Ack {}))
    }

    async fn release(&self, req: Request<pb::JobRef>) -> Result<Response<pb::Ack>, Status> {
        let job = JobRef::try_from(Some(req.into_inner()))?;
        self.call(move |s| s.release(&job.worker, &job.job, job.attempt)).await?;
        Ok(Response::new(pb::Ack {}))
    }

    async fn submit_sweep(&self, req: Request<pb::SubmitRequest>) -> Result<Response<pb::SubmitResponse>, Status> {
        let text = req.into_inner().sweep_toml;
        let (id, jobs, created) = self.call(move |s| s.submit(&text)).await?;
        Ok(Response::new(pb::SubmitResponse { sweep_id: id.0, jobs: jobs as u32, created }))
    }

    async fn status(&self, req: Request<pb::StatusRequest>) -> Result<Response<pb::StatusResponse>, Status> {
        let id = req.into_inner().sweep_id;
        let filter = (!id.is_empty()).then_some(SweepId(id));
        let snap = self.call(move |s| s.snapshot(filter.as_ref(), now_ms())).await?;
        Ok(Response::new(crate::output::status::to_pb(&snap)))
    }

    async fn cancel_sweep(&self, req: Request<pb::CancelRequest>) -> Result<Response<pb::Ack>, Status> {
        let id = req.into_inner().sweep_id;
        required("sweep_id", &id)?;
        self.call(move |s| s.cancel(&SweepId(id))).await?;
        Ok(Response::new(pb::Ack {}))
    }

    type ResultsStream = Pin<Box<dyn Stream<Item = Result<pb::RunResult, Status>> + Send>>;

    async fn results(&self, req: Request<pb::ResultsRequest>) -> Result<Response<Self::ResultsStream>, Status> {
        let req = req.into_inner();
        let filter = (!req.sweep_id.is_empty()).then_some(SweepId(req.sweep_id));
        let detail = if req.full { Detail::Full } else { Detail::Metrics };
        let data = self.call(move |s| s.results(filter.as_ref(), detail)).await?;
        let msgs = crate::sched::runs::to_pb(&data);
        Ok(Response::new(Box::pin(tokio_stream::iter(msgs.into_iter().map(Ok)))))
    }
}
