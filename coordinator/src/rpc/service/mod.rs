//! The gRPC service: each handler converts the request ([`convert`]), calls
//! the [`Scheduler`] off the async threads, and converts back. Errors
//! become `Status` in one place, [`convert::status_of`]. Every call made as
//! a worker is first checked for that worker's session key.

use std::pin::Pin;
use std::sync::Arc;

use proto::v1::coordinator_server::Coordinator as Rpc;
use proto::v1::{self as pb};
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use super::convert::{self, required, status_of};
use super::intake::Intake;
use crate::error::CoordError;
use crate::model::ids::{JobId, SweepId, WorkerId};
use crate::model::jobs::now_ms;
use crate::model::sweep_file::MAX_NAME_BYTES;
use crate::query::runs::Detail;
use crate::runtime::blocking::blocking;
use crate::runtime::bulk_pool::{BulkPool, BulkThreads};
use crate::runtime::priority::ThreadClass;
use crate::sched::requests::LeaseReply;
use crate::sched::scheduler::Scheduler;
use crate::store::StoredCheckpoint;

/// The service over shared state.
pub struct Service {
    state: Arc<Scheduler>,
    heartbeat_ms: u64,
    /// Where checkpoint bytes move.
    bulk: BulkPool,
    /// How fast uploads are taken in.
    intake: Intake,
    /// Free bytes the store's disk must keep beyond checkpoint bytes.
    min_free_bytes: u64,
}

impl Service {
    /// A service over `state`; workers are told to heartbeat every
    /// `heartbeat_ms`, uploads draw on `intake`, and checkpoint bytes move
    /// on a thread of class `bulk`.
    pub fn new(state: Arc<Scheduler>, heartbeat_ms: u64, intake: Intake, bulk: ThreadClass) -> std::io::Result<Self> {
        let threads = BulkThreads { class: bulk, ..BulkThreads::default() };
        Ok(Self { state, heartbeat_ms, bulk: BulkPool::start(threads)?, intake, min_free_bytes: 0 })
    }

    /// The same, refusing checkpoint bytes while the store's disk has less
    /// than `mb` MB free (`serve --min-free-mb`): results, which are small,
    /// keep landing when checkpoints no longer do.
    pub fn with_min_free_mb(mut self, mb: u64) -> Self {
        self.min_free_bytes = mb.saturating_mul(1 << 20);
        self
    }

    /// `resource_exhausted` while the store's disk is below its headroom.
    fn headroom(&self) -> Result<(), Status> {
        if self.min_free_bytes == 0 {
            return Ok(());
        }
        let free = self.state.store().free_bytes().map_err(|e| status_of(e.into()))?;
        if free < self.min_free_bytes {
            let (free_mb, min_mb) = (free >> 20, self.min_free_bytes >> 20);
            return Err(Status::resource_exhausted(format!(
                "coordinator disk: {free_mb} MB free, below --min-free-mb {min_mb}: checkpoint refused, the job goes on"
            )));
        }
        Ok(())
    }

    /// Runs scheduler work that moves checkpoint bytes on the bulk threads,
    /// so that it never takes CPU from heartbeats and leases.
    async fn call_bulk<T: Send + 'static>(
        &self,
        f: impl FnOnce(&Scheduler) -> Result<T, CoordError> + Send + 'static,
    ) -> Result<T, Status> {
        let state = self.state.clone();
        self.bulk
            .run(move || f(&state))
            .await
            .ok_or_else(|| Status::internal("a checkpoint transfer panicked"))?
            .map_err(status_of)
    }

    /// Runs scheduler work that may touch sled off the async threads.
    async fn call<T: Send + 'static>(
        &self,
        f: impl FnOnce(&Scheduler) -> Result<T, CoordError> + Send + 'static,
    ) -> Result<T, Status> {
        let state = self.state.clone();
        blocking(move || f(&state)).await.map_err(status_of)
    }

    /// Refuses a call made as `worker` without its session key. Memory
    /// only: inline.
    fn as_worker(&self, key: &Option<String>, worker: &WorkerId) -> Result<(), Status> {
        self.state.authenticate(worker, key.as_deref()).map_err(status_of)
    }
}

mod upload;

/// The session key a request carries, if any.
fn session_of<T>(req: &Request<T>) -> Option<String> {
    req.metadata().get(proto::SESSION_HEADER).and_then(|v| v.to_str().ok()).map(str::to_owned)
}

/// Most jobs in one page of a status answer.
const STATUS_PAGE: usize = 5_000;

type ChunkStream = Pin<Box<dyn Stream<Item = Result<pb::CheckpointChunk, Status>> + Send>>;

pub(super) fn chunk_status(e: proto::ChunkError) -> Status {
    match e {
        proto::ChunkError::TooLarge { .. } | proto::ChunkError::TooManyChunks { .. } => {
            Status::resource_exhausted(e.to_string())
        }
        _ => Status::invalid_argument(e.to_string()),
    }
}

#[tonic::async_trait]
impl Rpc for Service {
    async fn register(&self, req: Request<pb::RegisterRequest>) -> Result<Response<pb::RegisterResponse>, Status> {
        let r = req.into_inner();
        convert::protocol_version(r.protocol_version)?;
        let (host, slots) = (r.hostname, r.slots);
        let (id, key) = self.call(move |s| s.register(&host, slots, now_ms())).await?;
        let (lease_ttl_ms, heartbeat_ms) = (self.state.lease_ttl, self.heartbeat_ms);
        Ok(Response::new(pb::RegisterResponse { worker_id: id.0, lease_ttl_ms, heartbeat_ms, session_key: key.0 }))
    }

    async fn heartbeat(&self, req: Request<pb::HeartbeatRequest>) -> Result<Response<pb::HeartbeatResponse>, Status> {
        let key = session_of(&req);
        let r = req.into_inner();
        required("worker_id", &r.worker_id)?;
        let worker = WorkerId(r.worker_id);
        self.as_worker(&key, &worker)?;
        let leases = r.leases.into_iter().map(|l| convert::progress(l, &worker)).collect::<Result<Vec<_>, _>>()?;
        // Memory only (the table lock is never held over I/O): inline.
        let beat = self.state.heartbeat(&worker, &leases, now_ms()).map_err(status_of)?;
        let revoked = beat.revoked.iter().map(|(j, a)| convert::pb_ref(&worker, j, *a)).collect();
        let held = beat.held.into_iter().map(|(j, episodes)| pb::EpisodesHeld { job_id: j.0, episodes }).collect();
        Ok(Response::new(pb::HeartbeatResponse { revoked, held }))
    }

    async fn lease(&self, req: Request<pb::LeaseRequest>) -> Result<Response<pb::LeaseResponse>, Status> {
        let key = session_of(&req);
        let r = req.into_inner();
        required("worker_id", &r.worker_id)?;
        let worker = WorkerId(r.worker_id);
        self.as_worker(&key, &worker)?;
        // Memory only, like a heartbeat (leases are not written at once):
        // inline, but for the flush a `Done` needs first.
        let reply = self.state.lease_in_memory(&worker, now_ms()).map_err(status_of)?;
        if reply == LeaseReply::Done {
            self.call(|s| Ok(s.store().flush()?)).await?;
        }
        Ok(Response::new(convert::lease_reply(&worker, reply)?))
    }

    async fn upload_checkpoint(
        &self,
        req: Request<Streaming<pb::CheckpointChunk>>,
    ) -> Result<Response<pb::Ack>, Status> {
        // Stored as it arrives, on the bulk threads (`upload`).
        let key = session_of(&req);
        self.receive(key, req.into_inner()).await?;
        Ok(Response::new(pb::Ack {}))
    }

    type DownloadCheckpointStream = ChunkStream;

    async fn download_checkpoint(&self, req: Request<pb::JobRef>) -> Result<Response<ChunkStream>, Status> {
        let key = session_of(&req);
        let by = convert::lease_ref(Some(req.into_inner()))?;
        self.as_worker(&key, &by.worker)?;
        let (job, reference) = (by.job.clone(), convert::pb_ref(&by.worker, &by.job, by.attempt));
        // The head in memory, inline; the bytes on the bulk threads.
        let head = self.state.checkpoint_head(&by).map_err(status_of)?;
        let head = head.ok_or_else(|| Status::not_found(format!("job {job} has no checkpoint")))?;
        let chunks = self
            .call_bulk(move |s| {
                let files = |c: StoredCheckpoint| c.files.into_iter().map(|(n, d)| (n, d.into())).collect();
                let c = s.store().checkpoint_files(&by.job, head)?;
                Ok(proto::checkpoint_chunks_of(reference, c.step, files(c)))
            })
            .await?;
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks.into_iter().map(Ok)))))
    }

    async fn complete(&self, req: Request<pb::CompleteRequest>) -> Result<Response<pb::Ack>, Status> {
        let key = session_of(&req);
        let (by, result) = convert::job_result(req.into_inner())?;
        self.as_worker(&key, &by.worker)?;
        self.call(move |s| s.complete(&by, &result, now_ms())).await?;
        Ok(Response::new(pb::Ack {}))
    }

    async fn fail(&self, req: Request<pb::FailRequest>) -> Result<Response<pb::Ack>, Status> {
        let key = session_of(&req);
        let r = req.into_inner();
        let (by, failure) = convert::failure(r)?;
        self.as_worker(&key, &by.worker)?;
        self.call(move |s| s.fail(&by, &failure, now_ms())).await?;
        Ok(Response::new(pb::Ack {}))
    }

    async fn release(&self, req: Request<pb::JobRef>) -> Result<Response<pb::Ack>, Status> {
        let key = session_of(&req);
        let by = convert::lease_ref(Some(req.into_inner()))?;
        self.as_worker(&key, &by.worker)?;
        self.call(move |s| s.release(&by, now_ms())).await?;
        Ok(Response::new(pb::Ack {}))
    }

    async fn submit_sweep(&self, req: Request<pb::SubmitRequest>) -> Result<Response<pb::SubmitResponse>, Status> {
        let r = req.into_inner();
        let (text, new_revision) = (r.sweep_toml, r.new_revision);
        let done = self.call(move |s| s.submit_with(&text, new_revision, now_ms())).await?;
        Ok(Response::new(convert::submitted_to_pb(done)))
    }

    async fn retry_sweep(&self, req: Request<pb::RetryRequest>) -> Result<Response<pb::RetryResponse>, Status> {
        let r = req.into_inner();
        required("sweep", &r.sweep)?;
        if r.sweep.len() > MAX_NAME_BYTES {
            let reason = format!("is {} bytes; no sweep id or name is longer than {MAX_NAME_BYTES}", r.sweep.len());
            return Err(Status::invalid_argument(format!("invalid `sweep`: {reason}")));
        }
        let (named, diverged) = (r.sweep, r.diverged);
        let (id, done) = self
            .call(move |s| {
                let id = s.resolve(&named)?;
                s.retry(&id, diverged, now_ms()).map(|done| (id, done))
            })
            .await?;
        Ok(Response::new(convert::retried_to_pb(id, done)))
    }

    async fn status(&self, req: Request<pb::StatusRequest>) -> Result<Response<pb::StatusResponse>, Status> {
        let r = req.into_inner();
        let filter = (!r.sweep_id.is_empty()).then_some(SweepId(r.sweep_id));
        let after = (!r.page_token.is_empty()).then_some(JobId(r.page_token));
        // A job's status is at most a few KiB (failure reasons are cut at
        // 2 KB), so a page of these stays far inside the message limit.
        let limit = match r.page_size {
            0 => STATUS_PAGE,
            n => (n as usize).min(STATUS_PAGE),
        };
        let snap = self.call(move |s| s.snapshot_page(filter.as_ref(), after.as_ref(), limit, now_ms())).await?;
        Ok(Response::new(convert::status_to_pb(&snap)))
    }

    async fn delete_sweep(&self, req: Request<pb::DeleteRequest>) -> Result<Response<pb::DeleteResponse>, Status> {
        let r = req.into_inner();
        required("sweep_id", &r.sweep_id)?;
        let (id, force) = (SweepId(r.sweep_id), r.force);
        let jobs = self.call(move |s| s.delete(&id, force)).await?;
        Ok(Response::new(pb::DeleteResponse { jobs: jobs as u32 }))
    }

    async fn cancel_sweep(&self, req: Request<pb::CancelRequest>) -> Result<Response<pb::Ack>, Status> {
        let id = req.into_inner().sweep_id;
        required("sweep_id", &id)?;
        self.call(move |s| s.cancel(&SweepId(id), now_ms())).await?;
        Ok(Response::new(pb::Ack {}))
    }

    async fn events(&self, req: Request<pb::EventsRequest>) -> Result<Response<pb::EventsResponse>, Status> {
        let r = req.into_inner();
        let limit = convert::events_limit(r.limit)?;
        let page = self.call(move |s| Ok(s.store().event_log(r.since, limit + 1)?)).await?;
        Ok(Response::new(convert::events_to_pb(page, limit)))
    }

    type DownloadRunStream = ChunkStream;

    async fn download_run(&self, req: Request<pb::DownloadRunRequest>) -> Result<Response<ChunkStream>, Status> {
        let job = convert::run_id(req.into_inner().job_id)?;
        let reference = pb::JobRef { job_id: job.0.clone(), ..Default::default() };
        let chunks = self
            .call_bulk(move |s| {
                let files = s.run_files(&job)?.into_iter().map(|(n, b)| (n, b.into())).collect();
                Ok(proto::checkpoint_chunks_of(reference, 0, files))
            })
            .await?;
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks.into_iter().map(Ok)))))
    }

    type ResultsStream = Pin<Box<dyn Stream<Item = Result<pb::RunResult, Status>> + Send>>;

    async fn results(&self, req: Request<pb::ResultsRequest>) -> Result<Response<Self::ResultsStream>, Status> {
        let req = req.into_inner();
        let filter = (!req.sweep_id.is_empty()).then_some(SweepId(req.sweep_id));
        let detail = if req.full { Detail::Full } else { Detail::Metrics };
        let data = self.call(move |s| s.results(filter.as_ref(), detail)).await?;
        let msgs = convert::runs_to_pb(&data);
        Ok(Response::new(Box::pin(tokio_stream::iter(msgs.into_iter().map(Ok)))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::Store;

    #[tokio::test]
    async fn a_worker_of_another_protocol_version_is_refused_and_not_stored() {
        let d = tempfile::tempdir().unwrap();
        let state = Arc::new(Scheduler::open(Store::open(d.path()).unwrap(), 1_000, 0).unwrap());
        let svc = Service::new(state.clone(), 1_000, Intake::new(0).unwrap(), ThreadClass::Nice(0)).unwrap();
        let ask =
            |protocol_version| Request::new(pb::RegisterRequest { protocol_version, hostname: "h".into(), slots: 1 });
        let e = svc.register(ask(proto::PROTOCOL_VERSION + 1)).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::FailedPrecondition);
        let want = format!("{}", proto::PROTOCOL_VERSION);
        let got = format!("{}", proto::PROTOCOL_VERSION + 1);
        assert!(e.message().contains(&want) && e.message().contains(&got), "{}", e.message());
        assert!(state.store().workers().unwrap().is_empty());
        assert!(svc.register(ask(proto::PROTOCOL_VERSION)).await.is_ok());
    }
}
