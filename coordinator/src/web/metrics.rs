//! `/metrics` in the Prometheus text format (prometheus-client): runs by
//! state per sweep, workers alive, leases, the pace of a job's steps and of
//! each sweep's, the store's bytes on disk and its fsync times, read at
//! each scrape; and every request's count and latency by method and code, recorded by [`Metrics::layer`] around all
//! routes, gRPC and HTTP alike.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::{Request, State};
use axum::http::StatusCode;
use axum::middleware::Next;
use axum::response::Response;
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeLabelSet, NoLabelSet};
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::Registry;

use crate::error::CoordError;
use crate::model::jobs::{now_ms, Phase};
use crate::sched::scheduler::Scheduler;
use crate::store::fsync_times::FsyncReading;

/// Longest request path kept as a `method` label; longer ones, and paths
/// no route answers, count as `other`, so clients cannot grow the label
/// set without bound.
const MAX_METHOD: usize = 64;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct Call {
    method: String,
    code: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct SweepState {
    sweep: String,
    state: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct SweepLabel {
    sweep: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct PhaseLabel {
    phase: String,
}

/// The store's fsync times, as read at the latest scrape: a collector,
/// because they are counted by the store and only copied out here.
#[derive(Debug, Default)]
struct Fsyncs(std::sync::Mutex<Option<FsyncReading>>);

impl Collector for Fsyncs {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let Some(r) = self.0.lock().unwrap_or_else(|p| p.into_inner()).clone() else { return Ok(()) };
        let help = "Time of each fsync of the store (sled flush)";
        let mut m = encoder.encode_descriptor("store_fsync_seconds", help, None, MetricType::Histogram)?;
        m.encode_histogram::<NoLabelSet>(r.sum, r.count, &r.buckets, None)
    }
}

/// The registry and the metrics in it.
pub struct Metrics {
    registry: Registry,
    calls: Family<Call, Histogram>,
    runs: Family<SweepState, Gauge>,
    workers: Gauge,
    quarantined: Gauge,
    leases: Gauge,
    pace: Family<PhaseLabel, Gauge<f64, std::sync::atomic::AtomicU64>>,
    sweep_pace: Family<SweepLabel, Gauge<f64, std::sync::atomic::AtomicU64>>,
    store_bytes: Gauge,
    fsyncs: Arc<Fsyncs>,
}

impl Default for Metrics {
    fn default() -> Self {
        // 0.1 ms to about 13 s: a heartbeat to a whole checkpoint upload.
        let calls =
            Family::<Call, Histogram>::new_with_constructor(|| Histogram::new(exponential_buckets(1e-4, 2.0, 18)));
        let mut m = Self {
            registry: Registry::with_prefix("mergesweep"),
            calls,
            runs: Family::default(),
            workers: Gauge::default(),
            quarantined: Gauge::default(),
            leases: Gauge::default(),
            pace: Family::default(),
            sweep_pace: Family::default(),
            store_bytes: Gauge::default(),
            fsyncs: Arc::default(),
        };
        let r = &mut m.registry;
        r.register("request_seconds", "Requests by method and code (gRPC status, or HTTP status)", m.calls.clone());
        r.register("runs", "Runs by sweep and state", m.runs.clone());
        r.register("workers_alive", "Workers heard from within three lease times", m.workers.clone());
        r.register(
            "workers_quarantined",
            "Workers held back from leases after faults of their own",
            m.quarantined.clone(),
        );
        r.register("leases", "Jobs leased to a worker now", m.leases.clone());
        r.register("job_steps_per_second", "One job's pace by phase, from heartbeats", m.pace.clone());
        r.register(
            "sweep_steps_per_second",
            "A sweep's steps per second: its running jobs' paces (each a moving average of its heartbeats), summed",
            m.sweep_pace.clone(),
        );
        r.register("store_bytes", "Bytes the store's databases take on disk", m.store_bytes.clone());
        r.register_collector(Box::new(m.fsyncs.clone()));
        m
    }
}

impl Metrics {
    /// The text exposition, after reading the scheduler's gauges.
    pub fn render(&self, state: &Scheduler) -> Result<String, CoordError> {
        let snap = state.snapshot(None, now_ms())?;
        self.runs.clear();
        self.sweep_pace.clear();
        let paces = state.running_paces();
        for sweep in &snap.sweeps {
            for phase in Phase::ALL {
                let n = snap.jobs.iter().filter(|j| j.in_sweep(&sweep.id) && j.phase == phase).count();
                let labels = SweepState { sweep: sweep.id.0.clone(), state: phase.as_str().to_owned() };
                self.runs.get_or_create(&labels).set(n as i64);
            }
            let pace = snap.jobs.iter().filter(|j| j.in_sweep(&sweep.id)).filter_map(|j| paces.get(&j.id)).sum();
            self.sweep_pace.get_or_create(&SweepLabel { sweep: sweep.id.0.clone() }).set(pace);
        }
        self.workers.set(i64::from(snap.workers_alive));
        self.quarantined.set(snap.quarantined.len() as i64);
        self.leases.set(snap.jobs.iter().filter(|j| j.phase == Phase::Leased).count() as i64);
        self.pace.clear();
        let (train, test) = state.pace();
        for (phase, rate) in [("train", train), ("test", test)] {
            if let Some(r) = rate {
                self.pace.get_or_create(&PhaseLabel { phase: phase.into() }).set(r);
            }
        }
        self.store_bytes.set(i64::try_from(state.store().disk_bytes()).unwrap_or(i64::MAX));
        *self.fsyncs.0.lock().unwrap_or_else(|p| p.into_inner()) = Some(state.store().fsync_times());
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &self.registry)
            .map_err(|e| CoordError::Invalid { field: "metrics".into(), reason: e.to_string() })?;
        Ok(out)
    }

    /// Middleware that times every request to its response head. A gRPC
    /// answer's code is its `grpc-status`: in the head when it failed at
    /// once, else in the trailers, after an OK head, so it counts as `0`
    /// (a streaming call that fails midway is not told apart).
    pub async fn layer(State(m): State<Arc<Metrics>>, req: Request, next: Next) -> Response {
        let path = req.uri().path().to_owned();
        let is_grpc = super::is_grpc(req.headers());
        let start = Instant::now();
        let resp = next.run(req).await;
        let head = resp.headers().get("grpc-status").and_then(|v| v.to_str().ok()).map(str::to_owned);
        let unknown = resp.status() == StatusCode::NOT_FOUND || head.as_deref() == Some("12");
        let method = if unknown || path.len() > MAX_METHOD { "other".to_owned() } else { path };
        let code = match head {
            Some(code) => code,
            None if is_grpc && resp.status() == StatusCode::OK => "0".to_owned(),
            None => resp.status().as_u16().to_string(),
        };
        m.calls.get_or_create(&Call { method, code }).observe(start.elapsed().as_secs_f64());
        resp
    }
}
