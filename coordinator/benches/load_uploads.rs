//! Checkpoint traffic for the load benchmark (`--uploads`): 20 workers
//! upload 150 MB full-replay checkpoints back to back, and 50 upload 10 MB
//! incremental ones, each for a job it leased, while the other workers
//! heartbeat and lease.
//!
//! The uploaders stand for other machines: they run on a runtime of their
//! own whose threads have the lowest OS priority, so that making and
//! encoding their bytes (as much CPU as the coordinator's storing them)
//! does not delay the measured workers' calls on this one. They still send
//! as fast as the CPU left allows, and the report says how fast that was.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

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

/// Lowers the calling thread's priority to the least (nice 19).
fn lowest_priority() {
    // SAFETY: setpriority(2) on the calling thread's own id.
    unsafe {
        libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, 19);
    }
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

/// Starts the uploaders on their own low-priority runtime, sending slices
/// of `payload`; they stop at `deadline`, cutting any upload still in
/// flight, and so does the returned thread. Their heartbeats, which keep
/// their leases, run on the caller's runtime, as on a machine of their own
/// they would not wait for the bytes.
pub fn spawn(
    url: &str,
    deadline: Instant,
    payload: Bytes,
    out: Arc<tokio::sync::Mutex<Uploaded>>,
) -> std::thread::JoinHandle<()> {
    let url = url.to_owned();
    let beats = tokio::runtime::Handle::current();
    std::thread::spawn(move || {
        lowest_priority();
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .on_thread_start(lowest_priority)
            .build()
            .expect("a runtime for the uploaders");
        rt.block_on(async move {
            let mut tasks = Vec::new();
            for k in 0..70 {
                let (url, out, beats) = (url.clone(), out.clone(), beats.clone());
                let (full, payload) =
                    if k < 20 { (true, payload.clone()) } else { (false, payload.slice(..INCREMENTAL)) };
                tasks.push(tokio::spawn(async move {
                    if let Err(e) = upload_until(&url, k, payload, deadline, full, &out, &beats).await {
                        eprintln!("uploader {k}: {e}");
                        out.lock().await.errors += 1;
                    }
                }));
            }
            for t in tasks {
                let _ = t.await;
            }
        });
    })
}

async fn upload_until(
    url: &str,
    k: usize,
    payload: Bytes,
    deadline: Instant,
    full: bool,
    out: &tokio::sync::Mutex<Uploaded>,
    beats: &tokio::runtime::Handle,
) -> anyhow::Result<()> {
    let channel = tonic::transport::Endpoint::from_shared(url.to_owned())?.connect_lazy();
    let req = pb::RegisterRequest { protocol_version: proto::PROTOCOL_VERSION, hostname: format!("up{k}"), slots: 1 };
    let reg = CoordinatorClient::new(channel.clone()).register(req).await?.into_inner();
    let mut c = CoordinatorClient::with_interceptor(channel, BearerToken::default().with_session(&reg.session_key)?)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES);
    let leased = c.lease(pb::LeaseRequest { worker_id: reg.worker_id.clone() }).await?.into_inner();
    let Some(pb::lease_response::Reply::Job(leased)) = leased.reply else { anyhow::bail!("no job to upload for") };
    let job = leased.job.ok_or_else(|| anyhow::anyhow!("no job ref"))?;
    // The job's lease must outlive the run: heartbeat it meanwhile.
    let beat = {
        let (worker, job) = (reg.worker_id.clone(), job.clone());
        let endpoint = tonic::transport::Endpoint::from_shared(url.to_owned())?;
        let session = BearerToken::default().with_session(&reg.session_key)?;
        beats.spawn(async move {
            // A connection of its own, driven by this runtime.
            let mut c = CoordinatorClient::with_interceptor(endpoint.connect_lazy(), session);
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            loop {
                tick.tick().await;
                let leases = vec![pb::LeaseProgress { job: Some(job.clone()), ..Default::default() }];
                let _ = c.heartbeat(pb::HeartbeatRequest { worker_id: worker.clone(), leases }).await;
            }
        })
    };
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
        let Ok(r) = tokio::time::timeout_at(deadline.into(), up).await else { break };
        let took = t.elapsed().as_micros() as u64;
        let mut o = out.lock().await;
        match r {
            Ok(_) if full => o.full.push(took),
            Ok(_) => o.incremental.push(took),
            Err(e) => {
                eprintln!("upload {k}: {e}");
                o.errors += 1;
                continue;
            }
        }
    }
    beat.abort();
    Ok(())
}
