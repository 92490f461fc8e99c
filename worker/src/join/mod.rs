//! `worker join`: lease `(w_j, seed)` jobs from a coordinator and run them.
//!
//! Each job trains on its own OS thread; heartbeats run on their own task, so
//! a busy trainer never misses one. Every checkpoint the job writes is
//! uploaded (only the replay rows added since the last one), and a job
//! leased with a checkpoint resumes from it exactly. While the coordinator
//! is away, training goes on and every RPC is retried with exponential
//! backoff and jitter. A revoked lease (expired, superseded, cancelled)
//! stops its job. On shutdown every job checkpoints, uploads, and releases
//! its lease. A job that fails through a fault of this worker's own (a full
//! disk, a local I/O error) is reported as such, charged to no job, and the
//! slot waits before it leases again ([`faults`]); a quarantined worker
//! waits as the coordinator says.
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
use crate::runner::{JobError, ThreadsPerJob};
use crate::JobSpec;
use faults::Backoff;
use held::Held;
use report::{fail, report, report_of, Report};
use trainer::Trainer;

/// How long a run that ended waits for its last checkpoint's upload
/// before it reports anyway (our choice).
const LAST_UPLOAD_WAIT: Duration = Duration::from_secs(10);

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

mod faults;
mod held;
mod report;
mod trainer;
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
            .map(|h| {
                let (first_episode, recent) = h.undelivered();
                pb::LeaseProgress {
                    job: Some(h.job.clone()),
                    step: h.progress.0,
                    total: h.progress.1,
                    episodes: h.finished(),
                    recent_episodes: recent.to_vec(),
                    first_episode,
                    ..Default::default()
                }
            })
            .collect();
        let mut c = client.clone();
        let req = pb::HeartbeatRequest { worker_id: worker_id.clone(), leases: reports };
        match c.heartbeat(req).await {
            Ok(r) => {
                let r = r.into_inner();
                let mut held = lock(&leases);
                for e in &r.held {
                    if let Some(h) = held.get_mut(&e.job_id) {
                        h.held(e.episodes);
                    }
                }
                drop(held);
                for gone in r.revoked {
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

/// One job slot: lease, run, report, repeat; after a fault of this
/// worker's own, wait ([`Backoff`]) before the next lease.
async fn slot(
    clients: Clients,
    worker_id: String,
    leases: Leases,
    opts: JoinOptions,
    shutdown: watch::Receiver<bool>,
) -> anyhow::Result<()> {
    let mut backoff = Backoff::default();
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
        let wait = match reply.reply {
            Some(pb::lease_response::Reply::Job(job)) => {
                match run_leased(&clients, &leases, &opts, &shutdown, job).await? {
                    Ran::Ended => {
                        backoff.reset();
                        continue;
                    }
                    Ran::Faulted => backoff.fault(),
                }
            }
            Some(pb::lease_response::Reply::Done(_)) if !opts.wait => {
                tracing::info!("every sweep is finished: this slot leaves");
                return Ok(());
            }
            Some(pb::lease_response::Reply::Quarantined(q)) => {
                tracing::warn!(for_ms = q.for_ms, "quarantined by the coordinator: {}", q.reason);
                Duration::from_millis(q.for_ms.clamp(500, 30_000))
            }
            _ => Duration::from_millis(500),
        };
        let mut stop = shutdown.clone();
        tokio::select! {
            () = tokio::time::sleep(wait) => {}
            _ = stop.wait_for(|s| *s) => {}
        }
    }
}

/// How a leased job went, for the slot's backoff.
enum Ran {
    /// Reported (or handed on): lease the next.
    Ended,
    /// Failed through a fault of this worker's own, reported as such.
    Faulted,
}

async fn run_leased(
    clients: &Clients,
    leases: &Leases,
    opts: &JoinOptions,
    shutdown: &watch::Receiver<bool>,
    leased: pb::LeasedJob,
) -> anyhow::Result<Ran> {
    let job = leased.job.context("lease without a job reference")?;
    // A spec this worker cannot run fails its job, not the worker: every
    // other worker would lease it next and die the same way.
    let spec = match spec_of(&leased.spec_json) {
        Ok(spec) => spec,
        Err(reason) => {
            tracing::error!(job = %job.job_id, "refusing the job: {reason}");
            report(&clients.calls, shutdown, &job, fail(&job, reason, false, pb::Fault::Job)).await?;
            return Ok(Ran::Ended);
        }
    };
    let attempt_dir = opts.work_dir.join(format!("{}-a{}", job.job_id, job.attempt));
    let request = match train(clients, leases, opts, shutdown, &job, spec, leased.has_checkpoint).await {
        Ok(Some(request)) => request,
        // Shutting down before the checkpoint arrived: the lease expires
        // and the job goes to another worker.
        Ok(None) => return Ok(Ran::Ended),
        Err(e) => {
            let fault = faults::of_local_error(&e);
            tracing::error!(job = %job.job_id, ?fault, "the job failed around its training: {e:#}");
            lock(leases).remove(&job.job_id);
            report(&clients.calls, shutdown, &job, fail(&job, format!("{e:#}"), false, fault).within(&opts.work_dir))
                .await?;
            remove_attempt_dir(&job, &attempt_dir, opts).await;
            return Ok(if fault == pb::Fault::Worker { Ran::Faulted } else { Ran::Ended });
        }
    };
    let faulted = matches!(&request, Report::Fail(f) if f.fault() == pb::Fault::Worker);
    if let Report::Fail(f) = &request {
        tracing::error!(job = %job.job_id, fault = ?f.fault(), "the job failed: {}", f.reason);
    }
    // Once the coordinator has this attempt's end (or has moved on from
    // it), nothing reads its directory again: a later attempt downloads
    // the coordinator's checkpoint into a directory of its own.
    if report(&clients.calls, shutdown, &job, request.within(&opts.work_dir)).await? {
        remove_attempt_dir(&job, &attempt_dir, opts).await;
    }
    Ok(if faulted { Ran::Faulted } else { Ran::Ended })
}

async fn remove_attempt_dir(job: &pb::JobRef, attempt_dir: &Path, opts: &JoinOptions) {
    if opts.keep_work {
        return;
    }
    if let Err(e) = tokio::fs::remove_dir_all(attempt_dir).await {
        if e.kind() != std::io::ErrorKind::NotFound {
            tracing::warn!(job = %job.job_id, "removing {}: {e}", attempt_dir.display());
        }
    }
}

/// Prepares a leased job's directory, fetches its checkpoint, trains it
/// and uploads its checkpoints as they come; what to report of its end
/// (`None`: shutting down before it could start). An error is a fault
/// around the job rather than of it ([`faults::of_local_error`]).
async fn train(
    clients: &Clients,
    leases: &Leases,
    opts: &JoinOptions,
    shutdown: &watch::Receiver<bool>,
    job: &pb::JobRef,
    spec: JobSpec,
    has_checkpoint: bool,
) -> anyhow::Result<Option<Report>> {
    let dir = opts.work_dir.join(format!("{}-a{}", job.job_id, job.attempt)).join("checkpoints");
    tokio::fs::create_dir_all(&dir).await.with_context(|| format!("creating {}", dir.display()))?;
    if has_checkpoint {
        match download(&clients.bytes, shutdown, job, &dir).await {
            Ok(()) => {}
            Err(e) if *shutdown.borrow() => {
                tracing::warn!(job = %job.job_id, "shutting down before the checkpoint arrived: {e:#}");
                return Ok(None);
            }
            Err(e) => return Err(e),
        }
    }
    tracing::info!(job = %job.job_id, attempt = job.attempt, w_j = spec.w_j, seed = spec.seed, resume = has_checkpoint, "running job");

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
            has_checkpoint,
            opts.threads_per_job,
            ckpt_tx,
        )?;
    let outcome = tokio::task::spawn_blocking(move || trainer.join())
        .await?
        .map_err(|_| faults::LocalFault("training thread panicked".into()))?;
    // The trainer dropped its sender: the uploader drains and ends. A job
    // stopped mid-run is handed on from its last checkpoint, so that one
    // is waited for (its retries end with the shutdown's grace); a run
    // that ended has its result, which must not wait behind an upload the
    // coordinator refuses or cannot take (its disk full, say): the upload
    // gets a short while, then the report goes first.
    let handed_on = matches!(outcome, Err(JobError::Stopped { .. }));
    let uploaded = if handed_on {
        Ok(uploader.await?)
    } else {
        let abort = uploader.abort_handle();
        let waited = tokio::time::timeout(LAST_UPLOAD_WAIT, uploader).await;
        if waited.is_err() {
            abort.abort();
        }
        waited.map(|joined| joined.ok().unwrap_or(Ok(())))
    };
    match uploaded {
        Ok(Err(s)) => tracing::warn!(job = %job.job_id, "last checkpoint not stored: {}", s.message()),
        Err(_) => {
            tracing::warn!(job = %job.job_id, "last checkpoint not stored within {LAST_UPLOAD_WAIT:?}: reporting first")
        }
        Ok(Ok(())) => {}
    }
    lock(leases).remove(&job.job_id);
    report_of(job, outcome).map(Some)
}

/// The job a lease names, if this worker can run it; else why not.
fn spec_of(json: &str) -> Result<JobSpec, String> {
    let spec = serde_json::from_str::<JobSpec>(json).map_err(|e| format!("unreadable job spec: {e}"))?;
    spec.validate().map_err(|e| e.to_string())?;
    Ok(spec)
}
