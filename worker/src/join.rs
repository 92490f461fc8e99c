//! `worker join`: lease `(w_j, seed)` jobs from a coordinator and run them.
//!
//! Each job trains on its own OS thread; heartbeats run on their own task, so
//! a busy trainer never misses one. Every checkpoint the job writes is
//! uploaded (only the replay rows added since the last one), and a job
//! leased with a checkpoint resumes from it exactly. While the coordinator
//! is away, training goes on and every RPC is retried with exponential
//! backoff and jitter. A revoked lease (expired, superseded, cancelled)
//! stops its job. On shutdown every job checkpoints, uploads, and releases
//! its lease.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use proto::auth::BearerToken;
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use rand::Rng;
use tokio::sync::{mpsc, watch};
use tonic::transport::Channel;
use tonic::{Code, Status};

use crate::checkpoint;
use crate::runner::{run_job_until, JobError, Progress};
use crate::JobSpec;

/// How to join.
#[derive(Debug, Clone)]
pub struct JoinOptions {
    /// Coordinator URL.
    pub url: String,
    /// Bearer token, if the coordinator wants one.
    pub token: Option<String>,
    /// Jobs run at once.
    pub jobs: usize,
    /// Keep waiting for work when the coordinator has none.
    pub wait: bool,
    /// Where local checkpoints go.
    pub work_dir: PathBuf,
    /// PEM CA certificate to trust for an https:// coordinator.
    pub tls_ca: Option<Vec<u8>>,
}

type Client = proto::auth::Client<Channel>;

/// A job this worker holds.
struct Held {
    job: pb::JobRef,
    progress: (u64, u64),
    stop: Arc<AtomicBool>,
}

type Leases = Arc<Mutex<HashMap<String, Held>>>;

fn lock(l: &Leases) -> std::sync::MutexGuard<'_, HashMap<String, Held>> {
    l.lock().unwrap_or_else(|p| p.into_inner())
}

/// Whether a failed RPC is worth retrying (the coordinator may be away).
fn transient(s: &Status) -> bool {
    matches!(
        s.code(),
        Code::Unavailable | Code::Unknown | Code::DeadlineExceeded | Code::Internal | Code::Cancelled | Code::Aborted
    )
}

/// Retries `f` on transient errors with exponential backoff (100 ms to 5 s)
/// and full jitter; returns the first non-transient error.
async fn retry<T, F, Fut>(what: &str, mut f: F) -> Result<T, Status>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, Status>>,
{
    let mut delay = Duration::from_millis(100);
    loop {
        match f().await {
            Ok(v) => return Ok(v),
            Err(s) if transient(&s) => {
                tracing::warn!(what, code = ?s.code(), "coordinator unreachable; retrying");
                let jitter = rand::rng().random_range(0..=delay.as_millis() as u64);
                tokio::time::sleep(Duration::from_millis(jitter.max(10))).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            Err(s) => return Err(s),
        }
    }
}

async fn connect(opts: &JoinOptions) -> anyhow::Result<Client> {
    let token = BearerToken::new(opts.token.as_deref()).context("the bearer token")?;
    // A lazy channel reconnects by itself after the coordinator restarts.
    let channel = Channel::from_shared(opts.url.clone())
        .with_context(|| format!("bad coordinator URL `{}`", opts.url))?
        .connect_lazy();
    Ok(CoordinatorClient::with_interceptor(channel, token)
        .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES))
}

/// Joins the coordinator until there is no more work (or, with `wait`,
/// until `shutdown` turns true).
pub async fn join(opts: JoinOptions, mut shutdown: watch::Receiver<bool>) -> anyhow::Result<()> {
    let client = connect(&opts).await?;
    let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_owned()).unwrap_or_else(|_| "host".into());
    let reg = retry("register", || {
        let mut c = client.clone();
        let req = pb::RegisterRequest {
            protocol_version: proto::PROTOCOL_VERSION,
            hostname: host.clone(),
            slots: opts.jobs as u32,
        };
        async move { c.register(req).await.map(|r| r.into_inner()) }
    })
    .await
    .context("registering with the coordinator")?;
    tracing::info!(worker = %reg.worker_id, "registered");
    let worker_id = reg.worker_id.clone();
    let leases: Leases = Arc::default();

    let heartbeat = tokio::spawn(heartbeats(
        client.clone(),
        worker_id.clone(),
        leases.clone(),
        Duration::from_millis(reg.heartbeat_ms.max(10)),
    ));
    let mut slots = Vec::new();
    for _ in 0..opts.jobs.max(1) {
        let (c, w, l, o, s) = (client.clone(), worker_id.clone(), leases.clone(), opts.clone(), shutdown.clone());
        slots.push(tokio::spawn(async move { slot(c, w, l, o, s).await }));
    }
    let stop_all = {
        let leases = leases.clone();
        tokio::spawn(async move {
            while !*shutdown.borrow() {
                if shutdown.changed().await.is_err() {
                    return;
                }
            }
            for h in lock(&leases).values() {
                h.stop.store(true, Ordering::Relaxed);
            }
        })
    };
    let mut result = Ok(());
    for s in slots {
        if let Err(e) = s.await.context("job slot panicked").and_then(|r| r) {
            result = Err(e);
        }
    }
    heartbeat.abort();
    stop_all.abort();
    result
}

async fn heartbeats(client: Client, worker_id: String, leases: Leases, every: Duration) {
    let mut tick = tokio::time::interval(every);
    loop {
        tick.tick().await;
        let reports: Vec<pb::LeaseProgress> = lock(&leases)
            .values()
            .map(|h| pb::LeaseProgress {
                job: Some(h.job.clone()),
                step: h.progress.0,
                total: h.progress.1,
                ..Default::default()
            })
            .collect();
        let mut c = client.clone();
        let req = pb::HeartbeatRequest { worker_id: worker_id.clone(), leases: reports };
        match c.heartbeat(req).await {
            Ok(r) => {
                for gone in r.into_inner().revoked {
                    if let Some(h) = lock(&leases).get(&gone.job_id) {
                        if h.job.attempt == gone.attempt {
                            tracing::warn!(job = %gone.job_id, attempt = gone.attempt, "lease revoked; stopping the job");
                            h.stop.store(true, Ordering::Relaxed);
                        }
                    }
                }
            }
            Err(s) => tracing::warn!(code = ?s.code(), "heartbeat failed: {}", s.message()),
        }
    }
}

/// One job slot: lease, run, report, repeat.
async fn slot(
    client: Client,
    worker_id: String,
    leases: Leases,
    opts: JoinOptions,
    shutdown: watch::Receiver<bool>,
) -> anyhow::Result<()> {
    loop {
        if *shutdown.borrow() {
            return Ok(());
        }
        let reply = retry("lease", || {
            let mut c = client.clone();
            let req = pb::LeaseRequest { worker_id: worker_id.clone() };
            async move { c.lease(req).await.map(|r| r.into_inner()) }
        })
        .await
        .context("leasing a job")?;
        match reply.reply {
            Some(pb::lease_response::Reply::Job(job)) => run_leased(&client, &leases, &opts, job).await?,
            Some(pb::lease_response::Reply::Done(_)) if !opts.wait => return Ok(()),
            _ => tokio::time::sleep(Duration::from_millis(500)).await,
        }
    }
}

async fn run_leased(client: &Client, leases: &Leases, opts: &JoinOptions, leased: pb::LeasedJob) -> anyhow::Result<()> {
    let job = leased.job.context("lease without a job reference")?;
    let spec: JobSpec = serde_json::from_str(&leased.spec_json).context("coordinator sent an unreadable job spec")?;
    let dir = opts.work_dir.join(format!("{}-a{}", job.job_id, job.attempt)).join("checkpoints");
    tokio::fs::create_dir_all(&dir).await.with_context(|| format!("creating {}", dir.display()))?;
    if leased.has_checkpoint {
        download(client, &job, &dir).await?;
    }
    tracing::info!(job = %job.job_id, attempt = job.attempt, w_j = spec.w_j, seed = spec.seed, resume = leased.has_checkpoint, "running job");

    let stop = Arc::new(AtomicBool::new(false));
    lock(leases).insert(
        job.job_id.clone(),
        Held { job: job.clone(), progress: (0, spec.train_steps + spec.test_steps), stop: stop.clone() },
    );
    let (ckpt_tx, ckpt_rx) = mpsc::unbounded_channel();
    let uploader = tokio::spawn(upload_loop(client.clone(), job.clone(), dir.clone(), ckpt_rx, stop.clone()));
    let trainer = {
        let (leases, id, dir, resume) = (leases.clone(), job.job_id.clone(), dir.clone(), leased.has_checkpoint);
        let (train_steps, stop) = (spec.train_steps, stop.clone());
        std::thread::Builder::new().name(format!("train-{id}")).spawn(move || {
            let mut on_progress = |p: Progress| {
                let done = match p {
                    Progress::Train { step, .. } => Some(step),
                    Progress::Test { step, .. } => Some(train_steps + step),
                    Progress::Checkpointed { step, replay_pushed } => {
                        let _ = ckpt_tx.send((step, replay_pushed));
                        None
                    }
                };
                if let (Some(done), Some(h)) = (done, lock(&leases).get_mut(&id)) {
                    h.progress.0 = done;
                }
            };
            run_job_until(&spec, Some(&dir), resume, &mut on_progress, &stop)
        })?
    };
    let outcome = tokio::task::spawn_blocking(move || trainer.join())
        .await?
        .map_err(|_| anyhow::anyhow!("training thread panicked"))?;
    // The trainer dropped its sender: the uploader drains and ends.
    if let Err(s) = uploader.await? {
        tracing::warn!(job = %job.job_id, "last checkpoint not stored: {}", s.message());
    }
    lock(leases).remove(&job.job_id);

    let c = client.clone();
    let report = match outcome {
        Ok(out) => {
            let req = pb::CompleteRequest {
                job: Some(job.clone()),
                metrics_json: serde_json::to_string(&out.metrics)?,
                records_json: serde_json::to_string(&out.records)?,
                traces_json: serde_json::to_string(&out.traces)?,
            };
            retry("complete", || {
                let (mut c, req) = (c.clone(), req.clone());
                async move { c.complete(req).await.map(|_| ()) }
            })
            .await
        }
        // Stopped by shutdown or revocation; a revoked lease refuses the
        // release, which is fine.
        Err(JobError::Stopped { step }) => {
            tracing::info!(job = %job.job_id, step, "stopped; releasing the lease");
            retry("release", || {
                let (mut c, j) = (c.clone(), job.clone());
                async move { c.release(j).await.map(|_| ()) }
            })
            .await
        }
        Err(e) => {
            let diverged = matches!(e, JobError::Diverged { .. });
            let req = pb::FailRequest { job: Some(job.clone()), reason: e.to_string(), diverged };
            retry("fail", || {
                let (mut c, req) = (c.clone(), req.clone());
                async move { c.fail(req).await.map(|_| ()) }
            })
            .await
        }
    };
    match report {
        Ok(()) => Ok(()),
        // A superseded attempt: another worker owns the job now.
        Err(s) if s.code() == Code::FailedPrecondition => {
            tracing::warn!(job = %job.job_id, "report refused: {}", s.message());
            Ok(())
        }
        Err(s) => Err(anyhow::anyhow!("reporting job {}: {}", job.job_id, s.message())),
    }
}

/// Uploads each checkpoint as it appears: the replay chunks not sent yet,
/// then the nets and state. A refused upload (superseded attempt) stops
/// the job.
async fn upload_loop(
    client: Client,
    job: pb::JobRef,
    dir: PathBuf,
    mut rx: mpsc::UnboundedReceiver<(u64, u64)>,
    stop: Arc<AtomicBool>,
) -> Result<(), Status> {
    let mut sent_until = 0u64;
    let mut result = Ok(());
    while let Some((step, pushed)) = rx.recv().await {
        let files = match checkpoint::files_since(&dir, step, sent_until, pushed) {
            Ok(f) => f,
            Err(e) => {
                tracing::error!(job = %job.job_id, "reading checkpoint {step}: {e:#}");
                continue;
            }
        };
        let sent = retry("upload checkpoint", || upload(client.clone(), job.clone(), step, files.clone())).await;
        match sent {
            Ok(()) => sent_until = pushed,
            Err(s) => {
                tracing::warn!(job = %job.job_id, "checkpoint upload refused: {}", s.message());
                stop.store(true, Ordering::Relaxed);
                result = Err(s);
            }
        }
    }
    result
}

async fn upload(mut client: Client, job: pb::JobRef, step: u64, files: Vec<(String, Vec<u8>)>) -> Result<(), Status> {
    let chunks = proto::checkpoint_chunks(job, step, &files);
    client.upload_checkpoint(tokio_stream::iter(chunks)).await.map(|_| ())
}

async fn download(client: &Client, job: &pb::JobRef, dir: &Path) -> anyhow::Result<()> {
    let mut stream = retry("download checkpoint", || {
        let (mut c, j) = (client.clone(), job.clone());
        async move { c.download_checkpoint(j).await.map(|r| r.into_inner()) }
    })
    .await
    .context("downloading the checkpoint")?;
    let mut chunks = proto::ChunkAssembler::new(proto::MAX_CHECKPOINT_BYTES);
    while let Some(chunk) = stream.message().await? {
        chunks.push(chunk)?;
    }
    let ckpt = chunks.finish()?;
    let (dir, step) = (dir.to_owned(), ckpt.step);
    tokio::task::spawn_blocking(move || checkpoint::install(&dir, step, &ckpt.files))
        .await
        .context("checkpoint install panicked")?
        .context("installing the coordinator's checkpoint")?;
    tracing::info!(job = %job.job_id, step, "resuming from the coordinator's checkpoint");
    Ok(())
}
