//! `coordinator sweep`: the whole product on one machine. A coordinator on a
//! loopback port and `N` in-process workers (the real gRPC path, so a local
//! sweep behaves exactly like a distributed one), with its progress
//! ([`progress`]).
//!
//! The data directory holds the sled store (`store/`), the workers' job
//! directories (`work/`) and the figures (`plots/`). Running the same file
//! again on the same directory resumes: finished runs stay finished, and
//! interrupted ones continue from their last checkpoint.

use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use tokio::sync::watch;
use worker::join::{join, JoinOptions};

use crate::model::ids::SweepId;
use crate::model::jobs::{now_ms, Phase};
use crate::query::runs::{Detail, SweepData};
use crate::rpc::incoming::Limits;
use crate::rpc::server::{self, Options};
use crate::sched::requests::LeaseRef;
use crate::sched::scheduler::Scheduler;
use crate::store::Store;
use progress::Progress;

/// How to run a local sweep.
#[derive(Debug, Clone)]
pub struct LocalOptions {
    /// The data directory.
    pub data: PathBuf,
    /// Jobs run at once.
    pub workers: usize,
    /// Lease time to live, ms.
    pub lease_ttl_ms: u64,
    /// Show progress on stderr: bars on a terminal, else a line every
    /// `progress_every` ([`progress`]).
    pub progress: bool,
    /// How often a line of progress is written where stderr is no
    /// terminal (a log file, `nohup`, a batch job).
    pub progress_every: Duration,
    /// Where the loopback coordinator listens (port 0: any free one).
    pub listen: std::net::SocketAddr,
}

/// How a local sweep ended.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalOutcome {
    /// The sweep.
    pub sweep: SweepId,
    /// Whether every run is final (false after an interruption).
    pub complete: bool,
    /// Its runs as stored at the end, records and traces included.
    pub results: SweepData,
}

mod progress;

/// Where the store of a local sweep lives.
fn store_dir(data: &Path) -> PathBuf {
    data.join("store")
}

/// Runs (or resumes) the sweep in `toml_text` until it is done or `stop`
/// resolves; on `stop`, running jobs checkpoint and release first.
pub async fn run_local(
    toml_text: &str,
    opts: &LocalOptions,
    stop: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<LocalOutcome> {
    // A sweep file that will be refused makes no data directory.
    crate::model::sweep_file::SweepFile::parse(toml_text)?.into_sweep()?;
    std::fs::create_dir_all(&opts.data).with_context(|| format!("creating {}", opts.data.display()))?;
    let store_path = store_dir(&opts.data);
    let store = Store::open(&store_path).with_context(|| format!("opening {}", store_path.display()))?;
    let state = Arc::new(Scheduler::open(store, opts.lease_ttl_ms, now_ms())?);
    let submitted = state.submit(toml_text)?;
    let sweep = submitted.sweep;
    tracing::info!(%sweep, jobs = submitted.jobs, resumed = !submitted.created, "local sweep");
    // The sled lock makes this process the directory's only user, so any
    // lease still held is left from an interrupted run: requeue it now
    // rather than after its time to live.
    for job in state.snapshot(Some(&sweep), now_ms())?.jobs {
        if let (Phase::Leased, Some(worker)) = (job.phase, job.worker) {
            state.release(&LeaseRef { worker, job: job.id, attempt: job.attempt }, now_ms())?;
        }
    }

    let listener = tokio::net::TcpListener::bind(opts.listen)
        .await
        .with_context(|| format!("binding --listen {}", opts.listen))?;
    let url = format!("http://{}", listener.local_addr()?);
    // Other terminals can watch it: `coordinator status --coordinator URL`.
    eprintln!("local coordinator on {url}");
    eprintln!("dashboard on {url}/ (HTTP API: {url}/api/v1/sweeps)");
    let (server_stop_tx, server_stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server_opts = Options {
        token: None,
        heartbeat_ms: (opts.lease_ttl_ms / 3).max(50),
        tls: None,
        limits: Limits::for_this_process(),
        checkpoint_mb_per_s: crate::rpc::intake::DEFAULT_MB_PER_S,
        // The workers train in this process, on every CPU.
        background: crate::runtime::priority::Demotion::SHARED,
        hosts: crate::web::AllowedHosts::defaults(),
        min_free_mb: crate::rpc::server::DEFAULT_MIN_FREE_MB,
    };
    let server = tokio::spawn(server::run(listener, state.clone(), server_opts, async {
        let _ = server_stop_rx.await;
    }));

    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let join_opts = JoinOptions {
        url,
        token: None,
        jobs: opts.workers.max(1),
        wait: false,
        work_dir: opts.data.join("work"),
        keep_work: false,
        tls_ca: None,
        register_timeout: None,
        threads_per_job: Default::default(),
    };
    let mut workers = tokio::spawn(join(join_opts, shutdown_rx));
    let mut shown = Progress::new(opts.progress, opts.progress_every);
    let mut stop = Box::pin(stop);
    let mut tick = tokio::time::interval(Duration::from_millis(500));
    let joined = loop {
        tokio::select! {
            r = &mut workers => break r,
            () = &mut stop => {
                tracing::info!("stopping: running jobs checkpoint and release");
                let _ = shutdown_tx.send(true);
                break (&mut workers).await;
            }
            _ = tick.tick() => shown.update(&state, &sweep),
        }
    };
    shown.finish(&state, &sweep);
    let _ = server_stop_tx.send(());
    let served = server.await;
    joined.context("worker task panicked")?.context("local workers")?;
    served.context("server task panicked")?.context("local coordinator")?;
    state.store().flush()?;
    let complete = !state.snapshot(Some(&sweep), now_ms())?.any_open();
    let results = state.results(Some(&sweep), Detail::Full)?;
    Ok(LocalOutcome { sweep, complete, results })
}
