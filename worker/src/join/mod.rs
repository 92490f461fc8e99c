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
//!
//! Checkpoint bytes go on a connection of their own ([`Clients`]), so that
//! no heartbeat waits behind them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use proto::auth::BearerToken;
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use tokio::sync::{mpsc, watch};
use tonic::transport::Channel;
use tonic::{Code, Status};

use crate::checkpoint;
use crate::retry::{retry, Patience};
use crate::runner::{run_job_with, JobError, Progress, Threads, ThreadsPerJob};
use crate::JobOutput;
use crate::JobSpec;
use held::Held;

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
    /// Keep a job's directory after the coordinator acknowledged its end.
    pub keep_work: bool,
    /// PEM CA certificate to trust for an https:// coordinator (else the
    /// system's roots).
    pub tls_ca: Option<Vec<u8>>,
    /// Give up when the coordinator cannot be reached to register within
    /// this time (`None`: keep trying).
    pub register_timeout: Option<Duration>,
    /// Threads each job's matrix products use.
    pub threads_per_job: ThreadsPerJob,
}

mod held;
mod transfer;

use transfer::{download, upload_loop};

type Client = proto::auth::Client<Channel>;

/// The clients of this worker's two connections ([`proto::endpoint::Channels`]),
/// both calling as this worker.
#[derive(Clone)]
struct Clients {
    /// Calls that keep and end leases: heartbeat, lease, complete, fail,
    /// release.
    calls: Client,
    /// Checkpoint uploads and downloads.
    bytes: Client,
}

type Leases = Arc<Mutex<HashMap<String, Held>>>;

fn lock(l: &Leases) -> std::sync::MutexGuard<'_, HashMap<String, Held>> {
    l.lock().unwrap_or_else(|p| p.into_inner())
}

fn client(channel: &Channel, credentials: BearerToken) -> Client {
    CoordinatorClient::with_interceptor(channel.clone(), credentials)
        .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES)
}

/// Joins the coordinator until there is no more work (or, with `wait`,
/// until `shutdown` turns true).
pub async fn join(opts: JoinOptions, mut shutdown: watch::Receiver<bool>) -> anyhow::Result<()> {
    let token = BearerToken::new(opts.token.as_deref()).context("the bearer token")?;
    // A lazy channel reconnects by itself after the coordinator restarts.
    let channels = proto::endpoint::Channels::lazy(&proto::endpoint::endpoint(&opts.url, opts.tls_ca.as_deref())?);
    let client = client(&channels.calls, token.clone());
    let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_owned()).unwrap_or_else(|_| "host".into());
    let mut patience = Patience::new(&shutdown, false);
    patience.until = opts.register_timeout.map(|t| tokio::time::Instant::now() + t);
    let reg = retry("register", patience, || {
        let mut c = client.clone();
        let req = pb::RegisterRequest {
            protocol_version: proto::PROTOCOL_VERSION,
            hostname: host.clone(),
            slots: opts.jobs as u32,
        };
        async move { c.register(req).await.map(|r| r.into_inner()) }
    })
    .await;
    let reg = match reg {
        Ok(reg) => reg,
        Err(_) if *shutdown.borrow() => return Ok(()),
        Err(s) if s.code() == Code::Cancelled => {
            let waited = opts.register_timeout.unwrap_or_default();
            anyhow::bail!("could not reach the coordinator at {} within {waited:?}: {}", opts.url, s.message())
        }
        Err(s) => {
            return Err(anyhow::Error::new(s).context(format!("registering with the coordinator at {}", opts.url)))
        }
    };
    tracing::info!(worker = %reg.worker_id, "registered");
    // Every call from now on is made as this worker: it carries the key.
    let session = token.with_session(&reg.session_key).context("the session key from the coordinator")?;
    let clients = Clients {
        calls: self::client(&channels.calls, session.clone()),
        bytes: self::client(&channels.bytes, session),
    };
    let worker_id = reg.worker_id.clone();
    let leases: Leases = Arc::default();

    let heartbeat = tokio::spawn(heartbeats(
        clients.calls.clone(),
        worker_id.clone(),
        leases.clone(),
        Duration::from_millis(reg.heartbeat_ms.max(10)),
    ));
    let mut slots = Vec::new();
    for _ in 0..opts.jobs.max(1) {
        let (c, w, l, o, s) = (clients.clone(), worker_id.clone(), leases.clone(), opts.clone(), shutdown.clone());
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
                episodes: h.episodes,
                recent_episodes: h.undelivered.clone(),
                ..Default::default()
            })
            .collect();
        let sent: Vec<(String, u64)> =
            reports.iter().filter_map(|r| Some((r.job.as_ref()?.job_id.clone(), r.episodes))).collect();
        let mut c = client.clone();
        let req = pb::HeartbeatRequest { worker_id: worker_id.clone(), leases: reports };
        match c.heartbeat(req).await {
            Ok(r) => {
                let mut held = lock(&leases);
                for (id, episodes) in sent {
                    if let Some(h) = held.get_mut(&id) {
                        h.delivered(episodes);
                    }
                }
                drop(held);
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
    clients: Clients,
    worker_id: String,
    leases: Leases,
    opts: JoinOptions,
    shutdown: watch::Receiver<bool>,
) -> anyhow::Result<()> {
    loop {
        if *shutdown.borrow() {
            return Ok(());
        }
        let reply = retry("lease", Patience::new(&shutdown, false), || {
            let mut c = clients.calls.clone();
            let req = pb::LeaseRequest { worker_id: worker_id.clone() };
            async move { c.lease(req).await.map(|r| r.into_inner()) }
        })
        .await;
        let reply = match reply {
            Ok(reply) => reply,
            Err(_) if *shutdown.borrow() => return Ok(()),
            Err(s) => return Err(anyhow::Error::new(s).context("leasing a job")),
        };
        match reply.reply {
            Some(pb::lease_response::Reply::Job(job)) => run_leased(&clients, &leases, &opts, &shutdown, job).await?,
            Some(pb::lease_response::Reply::Done(_)) if !opts.wait => return Ok(()),
            _ => tokio::time::sleep(Duration::from_millis(500)).await,
        }
    }
}

async fn run_leased(
    clients: &Clients,
    leases: &Leases,
    opts: &JoinOptions,
    shutdown: &watch::Receiver<bool>,
    leased: pb::LeasedJob,
) -> anyhow::Result<()> {
    let job = leased.job.context("lease without a job reference")?;
    // A spec this worker cannot run fails its job, not the worker: every
    // other worker would lease it next and die the same way.
    let spec = match spec_of(&leased.spec_json) {
        Ok(spec) => spec,
        Err(reason) => {
            tracing::error!(job = %job.job_id, "refusing the job: {reason}");
            return report(&clients.calls, shutdown, &job, fail(&job, reason, false)).await.map(drop);
        }
    };
    let attempt_dir = opts.work_dir.join(format!("{}-a{}", job.job_id, job.attempt));
    let dir = attempt_dir.join("checkpoints");
    tokio::fs::create_dir_all(&dir).await.with_context(|| format!("creating {}", dir.display()))?;
    if leased.has_checkpoint {
        match download(&clients.bytes, shutdown, &job, &dir).await {
            Ok(()) => {}
            // The lease expires and the job goes to another worker.
            Err(e) if *shutdown.borrow() => {
                tracing::warn!(job = %job.job_id, "shutting down before the checkpoint arrived: {e:#}");
                return Ok(());
            }
            Err(e) => return Err(e),
        }
    }
    tracing::info!(job = %job.job_id, attempt = job.attempt, w_j = spec.w_j, seed = spec.seed, resume = leased.has_checkpoint, "running job");

    let stop = Arc::new(AtomicBool::new(false));
    lock(leases).insert(job.job_id.clone(), Held::new(job.clone(), spec.train_steps + spec.test_steps, stop.clone()));
    let (ckpt_tx, ckpt_rx) = mpsc::unbounded_channel();
    let uploader = tokio::spawn(upload_loop(
        clients.bytes.clone(),
        Patience::new(shutdown, true),
        job.clone(),
        dir.clone(),
        ckpt_rx,
        stop.clone(),
    ));
    let trainer =
        Trainer { leases: leases.clone(), id: job.job_id.clone(), dir: dir.clone(), spec, stop: stop.clone() }.spawn(
            leased.has_checkpoint,
            opts.threads_per_job,
            ckpt_tx,
        )?;
    let outcome = tokio::task::spawn_blocking(move || trainer.join())
        .await?
        .map_err(|_| anyhow::anyhow!("training thread panicked"))?;
    // The trainer dropped its sender: the uploader drains and ends.
    if let Err(s) = uploader.await? {
        tracing::warn!(job = %job.job_id, "last checkpoint not stored: {}", s.message());
    }
    lock(leases).remove(&job.job_id);

    let request = report_of(&job, outcome)?;
    // Once the coordinator has this attempt's end (or has moved on from
    // it), nothing reads its directory again: a later attempt downloads
    // the coordinator's checkpoint into a directory of its own.
    if report(&clients.calls, shutdown, &job, request).await? && !opts.keep_work {
        if let Err(e) = tokio::fs::remove_dir_all(&attempt_dir).await {
            tracing::warn!(job = %job.job_id, "removing {}: {e}", attempt_dir.display());
        }
    }
    Ok(())
}

/// The job a lease names, if this worker can run it; else why not.
fn spec_of(json: &str) -> Result<JobSpec, String> {
    let spec = serde_json::from_str::<JobSpec>(json).map_err(|e| format!("unreadable job spec: {e}"))?;
    spec.validate().map_err(|e| e.to_string())?;
    Ok(spec)
}

/// One leased job's training, on a thread of its own: its progress goes
/// to the job's entry in `leases`, its checkpoints to the uploader.
struct Trainer {
    leases: Leases,
    id: String,
    dir: PathBuf,
    spec: JobSpec,
    stop: Arc<AtomicBool>,
}

impl Trainer {
    fn spawn(
        self,
        resume: bool,
        threads_per_job: ThreadsPerJob,
        ckpt_tx: mpsc::UnboundedSender<(u64, u64)>,
    ) -> std::io::Result<std::thread::JoinHandle<Result<JobOutput, JobError>>> {
        let Self { leases, id, dir, spec, stop } = self;
        std::thread::Builder::new().name(format!("train-{id}")).spawn(move || {
            let train_steps = spec.train_steps;
            let mut on_progress = |p: Progress| {
                if let (Progress::Train { records, .. }, Some(h)) = (p, lock(&leases).get_mut(&id)) {
                    h.trained(records);
                }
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
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            let share = || cores / lock(&leases).len().max(1);
            let threads = match threads_per_job {
                ThreadsPerJob::Fixed(n) => Threads::fixed(n),
                ThreadsPerJob::Auto => Threads { max: cores, now: Some(&share) },
            };
            run_job_with(&spec, Some(&dir), resume, &mut on_progress, &stop, &threads)
        })
    }
}

/// What to tell the coordinator of a job's end.
fn report_of(job: &pb::JobRef, outcome: Result<JobOutput, JobError>) -> anyhow::Result<Report> {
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
        Err(e) => fail(job, e.to_string(), matches!(e, JobError::Diverged { .. })),
    })
}

/// What a job slot tells the coordinator at the end of a job.
enum Report {
    Complete(pb::CompleteRequest),
    Fail(pb::FailRequest),
    Release(pb::JobRef),
}

fn fail(job: &pb::JobRef, reason: String, diverged: bool) -> Report {
    Report::Fail(pb::FailRequest { job: Some(job.clone()), reason, diverged })
}

/// Sends `request`, retrying while the coordinator is away. A refusal
/// because the attempt was superseded is no error: another worker owns the
/// job now. Returns whether the coordinator answered (accepted or refused);
/// false when it could not be reached before exiting.
async fn report(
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
