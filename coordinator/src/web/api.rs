//! The JSON API under `/api/v1/`: the bytes the CLI prints (`status
//! --json`, `jobs --json`, `pareto --format json`, `export`), and a run's
//! records and traces, so that `pandas.read_csv(URL)` reads a sweep.

use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

use super::{call, ApiError, Web};
use crate::error::CoordError;
use crate::model::ids::{JobId, SweepId};
use crate::model::jobs::now_ms;
use crate::output::report::{self, Format, TableView};
use crate::output::{clock, status};
use crate::query::runs::{Detail, SweepData};
use crate::store::JobResult;

/// The API's routes.
pub(super) fn routes() -> Router<Web> {
    Router::new()
        .route("/api/v1/sweeps", get(sweeps))
        .route("/api/v1/sweeps/{id}", get(sweep))
        .route("/api/v1/sweeps/{id}/runs", get(runs))
        .route("/api/v1/sweeps/{id}/pareto", get(pareto_json))
        .route("/api/v1/sweeps/{id}/export.csv", get(export_csv))
        .route("/api/v1/sweeps/{id}/export.json", get(export_json))
        .route("/api/v1/runs/{id}/records.csv", get(records_csv))
        .route("/api/v1/runs/{id}/records.json", get(records_json))
        .route("/api/v1/runs/{id}/traces.json", get(traces_json))
        .route("/api/v1/runs/{id}/curve.json", get(curve_json))
        .route("/api/v1/runs/{id}/attempts.json", get(attempts_json))
        .route("/api/v1/events", get(events))
}

/// Most events one `/api/v1/events` page holds.
const EVENTS_PAGE: usize = 1000;

#[derive(serde::Deserialize)]
struct EventQuery {
    /// Events after this one (its `id`); from the first without it.
    since: Option<u64>,
    /// At most this many, up to [`EVENTS_PAGE`].
    limit: Option<usize>,
}

/// The event log, a page at a time, oldest first: each with its `id`, its
/// time (RFC 3339, `null` for events logged before times were kept) and
/// its text; `next` is the `since` of the next page (`null` on the last).
async fn events(State(web): State<Web>, Query(q): Query<EventQuery>) -> Result<Response, ApiError> {
    let limit = q.limit.unwrap_or(EVENTS_PAGE);
    if !(1..=EVENTS_PAGE).contains(&limit) {
        return Err(ApiError(StatusCode::BAD_REQUEST, format!("`limit` {limit} is not in 1..={EVENTS_PAGE}")));
    }
    let page = call(&web, move |s| Ok(s.store().event_log(q.since, limit + 1)?)).await?;
    let more = page.len() > limit;
    let page = &page[..page.len().min(limit)];
    let list: Vec<_> =
        page.iter().map(|e| serde_json::json!({"id": e.id, "time": e.at.map(clock::iso), "text": e.text})).collect();
    let next = page.last().filter(|_| more).map(|e| e.id);
    Ok(json(serde_json::json!({"events": list, "next": next})))
}

/// A running job's live training curve, from its heartbeats.
async fn curve_json(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let job = JobId::from_client("run", id)?;
    let curve = call(&web, move |s| {
        let none = || CoordError::NotFound { what: "live curve (a run training now) of run", id: job.0.clone() };
        s.job(&job)?;
        s.live_curve(&job).ok_or_else(none)
    })
    .await?;
    let episodes = curve.points().last().map_or(0, |p| p.first + p.episodes - 1);
    Ok(json(serde_json::json!({
        "episodes": episodes,
        "recent_return": curve.recent_return(),
        "points": curve.points(),
    })))
}

/// A run's attempts: worker, start, end and why each ended.
async fn attempts_json(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let job = JobId::from_client("run", id)?;
    let row = call(&web, move |s| s.job(&job)).await?;
    Ok(json(serde_json::to_value(&row.history).unwrap_or_default()))
}

/// A run's stored result: its records and traces.
async fn result(web: &Web, id: String) -> Result<JobResult, ApiError> {
    let job = JobId::from_client("run", id)?;
    call(web, move |s| {
        let unknown = || CoordError::NotFound { what: "run result", id: job.0.clone() };
        s.store().result(&job)?.ok_or_else(unknown)
    })
    .await
}

async fn records_csv(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let r = result(&web, id).await?;
    Ok(body("text/csv; charset=utf-8", rendered(report::records_csv(&r.records))?))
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

pub(super) async fn prometheus(State(web): State<Web>) -> Result<Response, ApiError> {
    let m = web.metrics.clone();
    let text = call(&web, move |s| m.render(s)).await?;
    Ok(body("application/openmetrics-text; version=1.0.0; charset=utf-8", text))
}

async fn sweeps(State(web): State<Web>) -> Result<Response, ApiError> {
    let snap = call(&web, |s| s.snapshot(None, now_ms())).await?;
    Ok(json(status::to_json(&snap)["sweeps"].clone()))
}

async fn sweep(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = SweepId::from_client("sweep", id)?;
    let snap = call(&web, move |s| s.snapshot(Some(&id), now_ms())).await?;
    Ok(json(status::to_json(&snap)))
}

async fn runs(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = SweepId::from_client("sweep", id)?;
    let snap = call(&web, move |s| s.snapshot(Some(&id), now_ms())).await?;
    Ok(json(status::jobs_json(&snap)))
}

async fn data(web: &Web, id: String) -> Result<SweepData, ApiError> {
    let id = SweepId::from_client("sweep", id)?;
    call(web, move |s| s.results(Some(&id), Detail::Metrics)).await
}

fn rendered(r: Result<String, report::OutputError>) -> Result<String, ApiError> {
    r.map_err(|e| ApiError(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))
}

async fn pareto_json(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = SweepId::from_client("sweep", id)?;
    // The bootstrap is CPU work: off the async threads (and cached).
    let reports = web.reports.clone();
    let text = call(&web, move |s| {
        let a = reports.get(s, &id, &s.snapshot(Some(&id), now_ms())?)?;
        // The bytes of `pareto --format json`: a sweep with a [grid] gives
        // each setting group's report and the comparisons.
        Ok(match a.groups.is_empty() {
            true => report::pareto(&a.report, a.targets.as_ref().as_ref(), Format::Json, &TableView::default()),
            false => report::pareto_groups(&a.groups, &a.comparisons, Format::Json, &TableView::default()),
        })
    })
    .await?;
    Ok(body("application/json", rendered(text)?))
}

async fn export_csv(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let d = data(&web, id).await?;
    Ok(body("text/csv; charset=utf-8", rendered(report::export(&d, Format::Csv))?))
}

async fn export_json(State(web): State<Web>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let d = data(&web, id).await?;
    Ok(body("application/json", rendered(report::export(&d, Format::Json))?))
}
