//! HTTP beside gRPC on the coordinator's own listener: `/healthz` (no
//! token, for probes), `/metrics` ([`metrics`]) and the JSON API under
//! `/api/v1/`, which serves the
//! bytes the CLI prints (`status --json`, `jobs --json`, `pareto --format
//! json`, `export`), so that `pandas.read_csv(URL)` reads a sweep. Handlers
//! convert, call the scheduler off the async threads, and render with
//! `output`; errors map to HTTP statuses in one place ([`ApiError`]).
//! May use `sched`, `analysis` and `output`; never `rpc`.

use std::sync::Arc;

use axum::extract::{Path, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use subtle::ConstantTimeEq;

use crate::analysis::aggregate;
use crate::analysis::stats::Bootstrap;
use crate::output::pareto::{self, Format, TableView};
use crate::output::status;
use crate::sched::error::CoordError;
use crate::sched::ids::{plausible_id, JobId, SweepId, MAX_ID};
use crate::sched::jobs::now_ms;
use crate::sched::runs::{Detail, SweepData};
use crate::sched::scheduler::Scheduler;
use crate::sched::store::JobResult;

pub mod metrics;

/// What the handlers share.
#[derive(Clone)]
struct Web {
    state: Arc<Scheduler>,
    token: Option<Arc<Vec<u8>>>,
    metrics: Arc<metrics::Metrics>,
}

/// Why a request failed, as an HTTP status and a JSON body.
#[derive(Debug)]
pub struct ApiError(StatusCode, String);

impl From<CoordError> for ApiError {
    fn from(e: CoordError) -> Self {
        let code = match &e {
            CoordError::NotFound { .. } => StatusCode::NOT_FOUND,
            CoordError::Invalid { .. } | CoordError::Sweep(_) => StatusCode::BAD_REQUEST,
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        };
        Self(code, e.to_string())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (self.0, [(header::CONTENT_TYPE, "application/json")], serde_json::json!({"error": self.1}).to_string())
            .into_response()
    }
}

/// The routes, behind the bearer token when one is set (`/healthz` aside).
/// `metrics` is also what [`metrics::Metrics::layer`] records into.
pub fn router(state: Arc<Scheduler>, token: Option<Arc<Vec<u8>>>, metrics: Arc<metrics::Metrics>) -> Router {
    let web = Web { state, token, metrics };
    let api = Router::new()
        .route("/metrics", get(prometheus))
        .route("/api/v1/sweeps", get(sweeps))
        .route("/api/v1/sweeps/{id}", get(sweep))
        .route("/api/v1/sweeps/{id}/runs", get(runs))
        .route("/api/v1/sweeps/{id}/pareto", get(pareto_json))
        .route("/api/v1/sweeps/{id}/export.csv", get(export_csv))
        .route("/api/v1/sweeps/{id}/export.json", get(export_json))
        .route("/api/v1/runs/{id}/records.csv", get(records_csv))
        .route("/api/v1/runs/{id}/records.json", get(records_json))
        .route("/api/v1/runs/{id}/traces.json", get(traces_json))
        .route_layer(middleware::from_fn_with_state(web.clone(), bearer));
    Router::new().route("/healthz", get(|| async { "ok\n" })).merge(api).with_state(web)
}

/// What no route answers: a gRPC call gets `unimplemented` as gRPC says
/// (a trailers-only answer), anything else a JSON 404.
pub async fn fallback(req: Request) -> Response {
    let grpc = req.headers().get(header::CONTENT_TYPE).is_some_and(|v| v.as_bytes().starts_with(b"application/grpc"));
    if grpc {
        let headers =
            [(header::CONTENT_TYPE, "application/grpc"), (header::HeaderName::from_static("grpc-status"), "12")];
        return (StatusCode::OK, headers).into_response();
    }
    ApiError(StatusCode::NOT_FOUND, format!("no route {}", req.uri().path().chars().take(MAX_ID).collect::<String>()))
        .into_response()
}

/// Refuses an API request without the token, in constant time.
async fn bearer(State(web): State<Web>, req: Request, next: Next) -> Response {
    let Some(want) = &web.token else { return next.run(req).await };
    let got = req.headers().get(header::AUTHORIZATION).and_then(|v| v.to_str().ok());
    match got.and_then(|v| v.strip_prefix("Bearer ")) {
        Some(got) if bool::from(got.as_bytes().ct_eq(want)) => next.run(req).await,
        Some(_) => ApiError(StatusCode::UNAUTHORIZED, "wrong bearer token".into()).into_response(),
        None => ApiError(StatusCode::UNAUTHORIZED, "missing bearer token (Authorization: Bearer ...)".into())
            .into_response(),
    }
}

/// Runs scheduler work that may touch sled off the async threads.
async fn call<T: Send + 'static>(
    web: &Web,
    f: impl FnOnce(&Scheduler) -> Result<T, CoordError> + Send + 'static,
) -> Result<T, ApiError> {
    let state = web.state.clone();
    tokio::task::spawn_blocking(move || f(&state))
        .await
        .map_err(|e| ApiError(StatusCode::INTERNAL_SERVER_ERROR, format!("handler panicked: {e}")))?
        .map_err(ApiError::from)
}

/// An id from a path, checked before it is looked up.
fn checked(id: String, what: &str) -> Result<String, ApiError> {
    if !plausible_id(&id) {
        let shown: String = id.chars().take(MAX_ID).collect();
        return Err(ApiError(StatusCode::BAD_REQUEST, format!("{shown:?} is no {what} id")));
    }
    Ok(id)
}

fn sweep_id(id: String) -> Result<SweepId, ApiError> {
    checked(id, "sweep").map(SweepId)
}

/// A run's stored result: its records and traces.
async fn result(web: &Web, id: String) -> Result<JobResult, ApiError> {
    let job = JobId(checked(id, "run")?);
    call(web, move |s| {
        let unknown = || CoordError::NotFound { what: "run result", id: job.0.clone() };
        s.store().result(&job)?.ok_or_else(unknown)
    })
    .await
}

async fn records_csv(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let r = result(&web, id).await?;
    Ok(body("text/csv; charset=utf-8", rendered(pareto::records_csv(&r.records))?))
}

async fn records_json(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let r = result(&web, id).await?;
    Ok(json(serde_json::to_value(&r.records).unwrap_or_default()))
}

async fn traces_json(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let r = result(&web, id).await?;
    Ok(body("application/json", r.traces_json + "\n"))
}

fn body(content_type: &'static str, text: String) -> Response {
    ([(header::CONTENT_TYPE, HeaderValue::from_static(content_type))], text).into_response()
}

fn json(v: serde_json::Value) -> Response {
    body("application/json", v.to_string() + "\n")
}

async fn prometheus(State(web): State<Web>) -> Result<Response, ApiError> {
    let m = web.metrics.clone();
    let text = call(&web, move |s| m.render(s)).await?;
    Ok(body("application/openmetrics-text; version=1.0.0; charset=utf-8", text))
}

async fn sweeps(State(web): State<Web>) -> Result<Response, ApiError> {
    let snap = call(&web, |s| s.snapshot(None, now_ms())).await?;
    Ok(json(status::to_json(&snap)["sweeps"].clone()))
}

async fn sweep(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = sweep_id(id)?;
    let snap = call(&web, move |s| s.snapshot(Some(&id), now_ms())).await?;
    Ok(json(status::to_json(&snap)))
}

async fn runs(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = sweep_id(id)?;
    let snap = call(&web, move |s| s.snapshot(Some(&id), now_ms())).await?;
    Ok(json(status::jobs_json(&snap)))
}

async fn data(web: &Web, id: String) -> Result<SweepData, ApiError> {
    let id = sweep_id(id)?;
    call(web, move |s| s.results(Some(&id), Detail::Metrics)).await
}

fn rendered(r: Result<String, pareto::OutputError>) -> Result<String, ApiError> {
    r.map_err(|e| ApiError(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))
}

async fn pareto_json(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let d = data(&web, id).await?;
    // The bootstrap is CPU work: off the async threads, like sled.
    let text = tokio::task::spawn_blocking(move || {
        let report = aggregate::report(&d.id.0, &d.name, &d.grid, &d.plain_runs(), Bootstrap::default());
        pareto::pareto(&report, Format::Json, &TableView::default())
    })
    .await
    .map_err(|e| ApiError(StatusCode::INTERNAL_SERVER_ERROR, format!("handler panicked: {e}")))?;
    Ok(body("application/json", rendered(text)?))
}

async fn export_csv(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let d = data(&web, id).await?;
    Ok(body("text/csv; charset=utf-8", rendered(pareto::export(&d, Format::Csv))?))
}

async fn export_json(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let d = data(&web, id).await?;
    Ok(body("application/json", rendered(pareto::export(&d, Format::Json))?))
}
