//! The dashboard's routes: the pages of [`crate::output::pages`], the
//! login, the one action the CLI has (cancel a sweep, a POST with a CSRF
//! token), and the embedded stylesheet and script. Every page answer
//! carries a Content-Security-Policy that allows only this origin's own
//! script and style files.

use std::collections::HashMap;
use std::time::Instant;

use axum::extract::{DefaultBodyLimit, Extension, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Form, Router};
use serde::Deserialize;

use super::login::{Csrf, Login};
use super::reports::Reports;
use super::{call, ApiError, Peer, Vouched, Web};
use crate::analysis::aggregate::METRICS;
use crate::error::CoordError;
use crate::model::ids::{JobId, SweepId};
use crate::model::jobs::{now_ms, Phase};
use crate::output::pages::curves::{self, RunCurve};
use crate::output::pages::runs::{self, RunsQuery, RunsView};
use crate::output::pages::{self, Frame, RunPage, WorkerRow};
use crate::query::runs::SweepData;
use crate::query::snapshot::{JobStatus, Snapshot};
use crate::sched::scheduler::Scheduler;

/// The header in which `live.js` names the figures its sweep page shows
/// (their `data-tag`), so that the refresh leaves them out when they are
/// still current: they are most of a study's page.
const FIGURES_HEADER: &str = "x-mergesweep-figures";
/// Most event lines a page lists (the newest).
const MAX_EVENTS: usize = 500;
/// Largest form a page posts (a login token, a CSRF token).
const MAX_FORM_BYTES: usize = 8 * 1024;

const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; \
                   form-action 'self'; frame-ancestors 'none'; base-uri 'none'";
const STYLE: &str = include_str!("assets/style.css");
const SCRIPT: &str = include_str!("assets/live.js");
const FAVICON: &str = include_str!("assets/favicon.svg");

/// Why a page failed: an HTML page with the status.
struct PageError(ApiError);

impl<E: Into<ApiError>> From<E> for PageError {
    fn from(e: E) -> Self {
        Self(e.into())
    }
}

impl IntoResponse for PageError {
    fn into_response(self) -> Response {
        let ApiError(code, text) = self.0;
        let main = format!("<h1>{}</h1><p>{}</p>", code, pages::esc(&text));
        (code, Html(pages::page(&Frame::default(), &code.to_string(), &main, false))).into_response()
    }
}

/// The page routes; the ones behind the login when a token is set.
pub(super) fn routes(web: Web) -> Router<Web> {
    let guarded = Router::new()
        .route("/", get(sweeps))
        .route("/sweeps/{id}", get(sweep))
        .route("/sweeps/{id}/cancel", get(confirm_cancel).post(cancel))
        .route("/runs/{id}", get(run))
        .route("/workers", get(workers))
        .route("/events", get(events))
        .route("/logout", post(logout))
        .route_layer(middleware::from_fn_with_state(web, logged_in));
    Router::new()
        .route("/login", get(|| async { Html(pages::login(None)) }).post(login))
        .route("/static/style.css", get(|| async { asset("text/css; charset=utf-8", STYLE) }))
        .route("/static/live.js", get(|| async { asset("text/javascript; charset=utf-8", SCRIPT) }))
        .route("/static/favicon.svg", get(|| async { asset("image/svg+xml", FAVICON) }))
        .route("/favicon.ico", get(|| async { Redirect::permanent("/static/favicon.svg") }))
        .merge(guarded)
        .layer(DefaultBodyLimit::max(MAX_FORM_BYTES))
        .layer(middleware::map_response(secure_headers))
}

fn asset(content_type: &'static str, text: &'static str) -> Response {
    ([(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "max-age=300")], text).into_response()
}

async fn secure_headers(mut resp: Response) -> Response {
    let h = resp.headers_mut();
    h.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CSP));
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    h.insert(header::REFERRER_POLICY, HeaderValue::from_static("no-referrer"));
    resp
}

/// Sends a browser without a live session to the login page (a GET), or
/// refuses it (anything else); hands the pages its session's CSRF token.
async fn logged_in(State(web): State<Web>, mut req: Request, next: Next) -> Response {
    if let Some(csrf) = web.gate.admits(req.headers(), Instant::now()) {
        req.extensions_mut().insert(csrf);
        let mut resp = next.run(req).await;
        resp.extensions_mut().insert(Vouched);
        return resp;
    }
    if req.method() == Method::GET {
        return Redirect::to("/login").into_response();
    }
    PageError(ApiError(StatusCode::FORBIDDEN, "log in first".into())).into_response()
}

fn frame(web: &Web, csrf: Csrf) -> Frame {
    Frame { csrf: csrf.0, login: web.gate.needs_login() }
}

#[derive(Deserialize)]
struct LoginForm {
    token: String,
}

async fn login(State(web): State<Web>, peer: Option<Extension<Peer>>, Form(form): Form<LoginForm>) -> Response {
    let peer = peer.map(|Extension(Peer(ip))| ip);
    match web.gate.login(form.token.trim(), peer, Instant::now()) {
        Login::Admitted(cookie) => {
            let mut resp = Redirect::to("/").into_response();
            if let Ok(v) = HeaderValue::from_str(&cookie) {
                resp.headers_mut().insert(header::SET_COOKIE, v);
            }
            resp.extensions_mut().insert(Vouched);
            resp
        }
        // No token set: nothing to log in to.
        Login::Open => Redirect::to("/").into_response(),
        Login::Wrong => {
            let page = pages::login(Some("That token is not this coordinator's."));
            (StatusCode::UNAUTHORIZED, Html(page)).into_response()
        }
        Login::Wait(wait) => {
            let secs = wait.as_secs_f64().ceil().max(1.0) as u64;
            let text = format!("Too many wrong tokens from this address: try again in {secs} s.");
            let retry = [(header::RETRY_AFTER, secs.to_string())];
            (StatusCode::TOO_MANY_REQUESTS, retry, Html(pages::login(Some(&text)))).into_response()
        }
    }
}

#[derive(Deserialize)]
struct CsrfForm {
    csrf: String,
}

fn checked_form(csrf: &Csrf, form: &CsrfForm) -> Result<(), PageError> {
    if csrf.matches(&form.csrf) {
        Ok(())
    } else {
        Err(ApiError(StatusCode::FORBIDDEN, "the form's CSRF token is stale or missing: reload the page".into()).into())
    }
}

async fn logout(
    State(web): State<Web>,
    Extension(csrf): Extension<Csrf>,
    headers: HeaderMap,
    Form(form): Form<CsrfForm>,
) -> Result<Response, PageError> {
    checked_form(&csrf, &form)?;
    let mut resp = Redirect::to("/login").into_response();
    if let Ok(v) = HeaderValue::from_str(&web.gate.logout(&headers)) {
        resp.headers_mut().insert(header::SET_COOKIE, v);
    }
    Ok(resp)
}

async fn cancel(
    State(web): State<Web>,
    Extension(csrf): Extension<Csrf>,
    Path(id): Path<String>,
    Form(form): Form<CsrfForm>,
) -> Result<Response, PageError> {
    checked_form(&csrf, &form)?;
    let id = SweepId::from_client("sweep", id)?;
    let target = format!("/sweeps/{id}");
    let n = call(&web, move |s| s.cancel(&id, now_ms())).await?;
    tracing::info!(jobs = n, "sweep cancelled from the dashboard");
    Ok(Redirect::to(&target).into_response())
}

async fn confirm_cancel(
    State(web): State<Web>,
    Extension(csrf): Extension<Csrf>,
    Path(id): Path<String>,
) -> Result<Html<String>, PageError> {
    let id = SweepId::from_client("sweep", id)?;
    let snap = call(&web, move |s| s.snapshot(Some(&id), now_ms())).await?;
    Ok(Html(pages::confirm_cancel(&frame(&web, csrf), &snap)))
}

async fn sweeps(State(web): State<Web>, Extension(csrf): Extension<Csrf>) -> Result<Html<String>, PageError> {
    let snap = call(&web, |s| s.snapshot(None, now_ms())).await?;
    Ok(Html(pages::sweeps(&frame(&web, csrf), &snap)))
}

async fn sweep(
    State(web): State<Web>,
    Extension(csrf): Extension<Csrf>,
    Path(id): Path<String>,
    Query(q): Query<RunsQuery>,
    headers: HeaderMap,
) -> Result<Response, PageError> {
    let id = SweepId::from_client("sweep", id)?;
    let view = RunsView::parse(&q).map_err(|e| ApiError(StatusCode::BAD_REQUEST, e.to_string()))?;
    // The tag of the figures the browser shows, if `live.js` names one;
    // longer than a tag is none.
    let has: Option<String> =
        headers.get(FIGURES_HEADER).and_then(|v| v.to_str().ok()).filter(|v| v.len() <= 64).map(str::to_owned);
    let f = frame(&web, csrf);
    let reports = web.reports.clone();
    let html = call(&web, move |s| {
        let snap = s.snapshot(Some(&id), now_ms())?;
        let a = reports.get(s, &id, &snap)?;
        let figures = a.figures.get_or_init(|| pages::figures(&snap, &a.report, &a.shown, &a.groups, &a.comparisons));
        let shown = pages::Shown { figures, tag: &a.tag, kept: has.as_deref() == Some(&*a.tag) };
        let targets = a.targets.as_ref().as_ref();
        // Only the page's rows: a 100,000-run sweep renders 100 of them.
        let metrics = a.data.runs.iter().filter_map(|r| Some((&r.job_id, r.run.metrics.as_ref()?))).collect();
        let (rows, kept) = runs::select(&view, &snap.jobs, &metrics);
        let recent = s.recent_returns(rows.iter().map(|j| &j.id));
        let mut sparks = HashMap::new();
        for j in rows.iter().filter(|j| j.phase == Phase::Succeeded) {
            sparks.insert(j.id.clone(), s.store().spark(&j.id)?);
        }
        let table = pages::Table { view: &view, rows, kept, recent: &recent, sparks: &sparks, metrics: &metrics };
        let curves = training_curves(s, &reports, &snap, &a.shown, &view)?;
        Ok(pages::sweep(&f, &snap, (&a.report, targets), &a.data, &shown, (&table, &curves, now_ms())))
    })
    .await?;
    // The answer depends on the header: no cache may give one for the other.
    Ok(([(header::VARY, FIGURES_HEADER), (header::CACHE_CONTROL, "no-store")], Html(html)).into_response())
}

/// The training curves' section of a sweep page, of the runs `data` shows
/// (a sweep with a [grid]: its first setting group's).
fn training_curves(
    s: &Scheduler,
    reports: &Reports,
    snap: &Snapshot,
    data: &SweepData,
    view: &RunsView,
) -> Result<String, CoordError> {
    if data.runs.len() > curves::MAX_CURVES {
        return Ok(curves::left_out(data.runs.len(), &view.curves, &view.table_inputs()));
    }
    let status: HashMap<&JobId, &JobStatus> = snap.jobs.iter().map(|j| (&j.id, j)).collect();
    let shown: Vec<(&JobStatus, u64)> =
        data.runs.iter().filter_map(|r| Some((*status.get(&r.job_id)?, r.info.train_steps))).collect();
    let runs: Vec<RunCurve> = shown
        .iter()
        .map(|(j, _)| RunCurve { id: &j.id, w_j: j.w_j, seed: j.seed, step: j.step, seconds: j.seconds })
        .collect();
    let binned = reports.curves(s, &shown.iter().map(|(j, total)| (&j.id, j.phase, *total)).collect::<Vec<_>>())?;
    let seeds = pages::seeds(snap);
    Ok(curves::section(&runs, &binned, (&data.grid, &seeds), &view.curves, &view.table_inputs()))
}

async fn run(
    State(web): State<Web>,
    Extension(csrf): Extension<Csrf>,
    Path(id): Path<String>,
) -> Result<Html<String>, PageError> {
    let id = JobId::from_client("run", id)?;
    let f = frame(&web, csrf);
    let html = call(&web, move |s| {
        let job = s.job(&id)?;
        let status = &s.job_status(&id, now_ms())?;
        // The sweep it is listed under, for its name: no job rows needed.
        let snap = s.snapshot_page(Some(&status.sweep), None, 0, now_ms())?;
        let result = s.store().result(&id)?;
        let live = s.live_curve(&id);
        let traces: worker::Traces =
            result.as_ref().and_then(|r| serde_json::from_str(&r.traces_json).ok()).unwrap_or_default();
        let metrics = result
            .as_ref()
            .map(|r| METRICS.iter().map(|m| (m.label, (m.read)(&r.metrics), m.unit)).collect())
            .unwrap_or_default();
        let page = RunPage {
            status,
            sweep_name: snap.sweeps.first().map_or("", |w| w.name.as_str()),
            history: &job.history,
            live: live.as_ref(),
            metrics,
            records: result.as_ref().map_or(&[], |r| r.records.as_slice()),
            traces: &traces,
            checkpoint: s.checkpoint_step(&id),
            final_nets: status.phase == Phase::Succeeded && s.store().has_final_nets(&id)?,
            now: Some(now_ms()),
        };
        Ok(pages::run(&f, &page))
    })
    .await?;
    Ok(Html(html))
}

async fn workers(State(web): State<Web>, Extension(csrf): Extension<Csrf>) -> Result<Html<String>, PageError> {
    let now = now_ms();
    let rows: Vec<WorkerRow> = web
        .state
        .workers(now)
        .into_iter()
        .map(|w| WorkerRow {
            id: w.record.id.0,
            host: w.record.hostname,
            slots: w.record.slots,
            jobs: w.jobs.into_iter().map(|(id, progress, rate)| (id.0, progress, rate)).collect(),
            seen_ago: now.saturating_sub(w.record.last_seen) as f64 / 1000.0,
            alive: w.alive,
            quarantined: w.quarantined.map(|q| (q.until.saturating_sub(now) as f64 / 1000.0, q.reason)),
        })
        .collect();
    Ok(Html(pages::workers(&frame(&web, csrf), &rows)))
}

#[derive(Deserialize)]
struct EventQuery {
    #[serde(default)]
    sweep: String,
}

async fn events(
    State(web): State<Web>,
    Extension(csrf): Extension<Csrf>,
    Query(q): Query<EventQuery>,
) -> Result<Html<String>, PageError> {
    let filter = if q.sweep.is_empty() { None } else { Some(SweepId::from_client("sweep", q.sweep)?) };
    let f = frame(&web, csrf);
    let html = call(&web, move |s| {
        let sweeps: Vec<(String, String)> = s.store().sweeps()?.into_iter().map(|s| (s.id.0, s.file.name)).collect();
        let all = s.store().event_log(None, usize::MAX)?;
        let mut lines: Vec<_> =
            all.into_iter().filter(|e| filter.as_ref().is_none_or(|id| e.text.contains(&id.0))).collect();
        let skip = lines.len().saturating_sub(MAX_EVENTS);
        lines.drain(..skip);
        Ok(pages::events(&f, &lines, filter.as_ref().map(|s| s.0.as_str()), &sweeps))
    })
    .await?;
    Ok(Html(html))
}
