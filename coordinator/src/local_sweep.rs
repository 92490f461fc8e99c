//! `coordinator sweep`: the whole product on one machine. A coordinator on a
//! loopback port and `N` in-process workers (the real gRPC path, so a local
//! sweep behaves exactly like a distributed one), with progress bars.
//!
//! The data directory holds the sled store (`store/`), the workers' job
//! directories (`work/`) and the figures (`plots/`). Running the same file
//! again on the same directory resumes: finished runs stay finished, and
//! interrupted ones continue from their last checkpoint.

use std::collections::HashMap;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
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

/// How to run a local sweep.
#[derive(Debug, Clone)]
pub struct LocalOptions {
    /// The data directory.
    pub data: PathBuf,
    /// Jobs run at once.
    pub workers: usize,
    /// Lease time to live, ms.
    pub lease_ttl_ms: u64,
    /// Draw progress bars (they hide themselves when stderr is no terminal).
    pub progress: bool,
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
    let mut bars = Bars::new(opts.progress);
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
            _ = tick.tick() => bars.update(&state, &sweep),
        }
    };
    bars.update(&state, &sweep);
    bars.finish();
    let _ = server_stop_tx.send(());
    let served = server.await;
    joined.context("worker task panicked")?.context("local workers")?;
    served.context("server task panicked")?.context("local coordinator")?;
    state.store().flush()?;
    let complete = !state.snapshot(Some(&sweep), now_ms())?.any_open();
    let results = state.results(Some(&sweep), Detail::Full)?;
    Ok(LocalOutcome { sweep, complete, results })
}

/// One bar for the whole sweep and one per running job.
struct Bars {
    multi: MultiProgress,
    total: ProgressBar,
    jobs: HashMap<String, ProgressBar>,
}

impl Bars {
    fn new(visible: bool) -> Self {
        let multi = MultiProgress::new();
        if !visible {
            multi.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        let style = ProgressStyle::with_template("{prefix:>22} [{bar:40}] {percent:>3}% {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
        let total = multi.add(ProgressBar::new(0).with_style(style).with_prefix("sweep"));
        Self { multi, total, jobs: HashMap::new() }
    }

    fn update(&mut self, state: &Scheduler, sweep: &SweepId) {
        let Ok(snap) = state.snapshot(Some(sweep), now_ms()) else { return };
        let (mut done, mut all, mut finished) = (0, 0, 0);
        let jobs = &mut self.jobs;
        for job in &snap.jobs {
            let (step, total) = (job.step, job.total);
            done += step.min(total);
            all += total;
            finished += usize::from(!job.phase.is_open());
            let leased = job.phase == Phase::Leased;
            match (jobs.get(&job.id.0), leased) {
                (Some(bar), true) => bar.set_position(step),
                (None, true) => {
                    let bar = self.multi.add(ProgressBar::new(total).with_style(self.total.style()));
                    bar.set_prefix(format!("w_j={} seed={}", job.w_j, job.seed));
                    bar.set_position(step);
                    jobs.insert(job.id.0.clone(), bar);
                }
                (Some(_), false) => {
                    if let Some(bar) = jobs.remove(&job.id.0) {
                        bar.finish_and_clear();
                        self.multi.remove(&bar);
                    }
                }
                (None, false) => {}
            }
        }
        self.total.set_length(all);
        self.total.set_position(done);
        let eta = snap.eta_seconds.map_or(String::new(), |s| format!(", eta {}m{:02}s", s as u64 / 60, s as u64 % 60));
        self.total.set_message(format!("{finished}/{} runs done{eta}", snap.jobs.len()));
    }

    fn finish(&self) {
        for bar in self.jobs.values() {
            bar.finish_and_clear();
        }
        self.total.finish();
    }
}
