//! Checkpoint traffic for the load benchmark (`--uploads`): of the bench's
//! 1,000 workers, 20 upload 150 MB full-replay checkpoints back to back and
//! 50 upload 10 MB incremental ones, each for the job it leased, while the
//! others heartbeat and lease. They heartbeat as every worker does, timed
//! with the others, on a connection of their own, as `worker join` does.
//!
//! The uploads stand for other machines: they run on a runtime of their
//! own whose threads have the lowest OS priority (`SCHED_IDLE`: a CPU that
//! runs only them counts as idle for a thread that wakes), so that making
//! and encoding their bytes (as much CPU as the coordinator's storing them)
//! does not delay the measured workers' calls on this one. They still send
//! as fast as the CPU left allows, and the report says how fast that was.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use prost::bytes::Bytes;
use proto::auth::BearerToken;
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use worker::checkpoint::{replay_file_name, FileKind};

/// What the uploaders did.
#[derive(Default)]
pub struct Uploaded {
    /// Wall times of the full uploads, µs.
    pub full: Vec<u64>,
    /// Wall times of the incremental uploads, µs.
    pub incremental: Vec<u64>,
    /// Uploads refused or failed.
    pub errors: u64,
}

/// Chunk bytes handed to the transport, finished uploads or not.
static SENT: AtomicU64 = AtomicU64::new(0);

/// Chunk bytes handed to the transport so far.
pub fn sent() -> u64 {
    SENT.load(Ordering::Relaxed)
}

/// Lowers the calling thread's priority to the least: `SCHED_IDLE`, as the
/// coordinator's background threads.
fn lowest_priority() {
    coordinator::runtime::priority::demote_current(coordinator::runtime::priority::ThreadClass::Idle);
}

/// The bytes of a full replay upload, made before the measured window
/// opens: making them is a worker's work, on another machine. (Made in the
/// window, 3.5 GB of them at the lowest priority, they took the generator's
/// memory map and its CPU while it timed the other workers' calls.) An
/// incremental upload sends its first [`INCREMENTAL`] bytes.
pub fn payload() -> Bytes {
    Bytes::from((0..FULL).map(|i| (i * 31) as u8).collect::<Vec<u8>>())
}

/// A full upload's replay bytes: a 1.5M-step run's.
const FULL: usize = 150_000_000;
/// An incremental upload's.
const INCREMENTAL: usize = 10_000_000;

/// Workers that upload: 20 full, then incremental.
pub const UPLOADERS: usize = 70;
/// Of them, those that upload full replays.
const FULL_UPLOADERS: usize = 20;

/// Which uploader worker `k` of `workers` is in a run with `--uploads`, if
/// any: every `workers / UPLOADERS`-th worker, so that their calls, like
/// everyone's, keep phases spread over the second; at most half of a
/// short run's, which then still leases and completes.
pub fn uploader(k: usize, workers: usize) -> Option<usize> {
    let n = UPLOADERS.min(workers / 2);
    let every = workers / n.max(1);
    (n > 0 && k.is_multiple_of(every) && k / every < n).then_some(k / every)
}

/// The runtime the uploads run on: threads of their own, at the lowest
/// priority. Shut it down with `shutdown_background`.
pub fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("uploader")
        .enable_all()
        .on_thread_start(lowest_priority)
        .build()
}

/// Uploads checkpoints for `job`, leased by uploader `k` with session
/// `session`, one after another from slices of `payload`, until
/// `deadline` (one in flight then is cut there: the figures are the
/// measured window's). As `worker join` does, on a connection of its own:
/// the worker's heartbeats and leases go on theirs meanwhile.
pub async fn upload_until(
    url: String,
    k: usize,
    session: BearerToken,
    job: pb::JobRef,
    payload: Bytes,
    deadline: Instant,
    out: Arc<tokio::sync::Mutex<Uploaded>>,
) {
    let full = k < FULL_UPLOADERS;
    let payload = if full { payload } else { payload.slice(..INCREMENTAL) };
    let channel = match tonic::transport::Endpoint::from_shared(url) {
        Ok(e) => e.connect_lazy(),
        Err(e) => {
            eprintln!("uploader {k}: {e}");
            out.lock().await.errors += 1;
            return;
        }
    };
    let mut c =
        CoordinatorClient::with_interceptor(channel, session).max_encoding_message_size(proto::MAX_MESSAGE_BYTES);
    // Each upload's chunks are slices of the payload, as a worker's are of
    // the files it read.
    let (nets, state) = (Bytes::from(vec![1; 160_000]), Bytes::from(vec![2; 100_000]));
    let mut step = 0u64;
    while Instant::now() < deadline {
        step += 1;
        // A full checkpoint re-sends the replay from push 0; an incremental
        // one only the rows since the last.
        let start = if full { 0 } else { step - 1 };
        let files = vec![
            (replay_file_name(start * 1000, step * 1000), payload.clone()),
            (FileKind::Nets { step: step * 1000 }.name(), nets.clone()),
            (FileKind::State { step: step * 1000 }.name(), state.clone()),
        ];
        let chunks = proto::checkpoint_chunks_of(job.clone(), step * 1000, files);
        let t = Instant::now();
        // One in flight at the deadline is cut there: the figures are the
        // measured window's.
        let counted = chunks.into_iter().inspect(|c| {
            SENT.fetch_add(c.data.len() as u64, Ordering::Relaxed);
        });
        let up = c.upload_checkpoint(tokio_stream::iter(counted));
        let Ok(r) = tokio::time::timeout_at(deadline.into(), up).await else { return };
        let took = t.elapsed().as_micros() as u64;
        let mut o = out.lock().await;
        match r {
            Ok(_) if full => o.full.push(took),
            Ok(_) => o.incremental.push(took),
            Err(e) => {
                eprintln!("upload {k}: {e}");
                o.errors += 1;
            }
        }
    }
}
