//! HTTP beside gRPC on the coordinator's own listener: `/healthz` (no
//! token, for probes), `/metrics` ([`metrics`]), the JSON API under
//! `/api/v1/` (`api`) and the dashboard's pages (`dashboard`, with the
//! login and CSRF rules of `login`), all but `/healthz` only for the host
//! names of [`hosts`], with each sweep's aggregate cached per
//! change of its runs (`reports`). Handlers convert, call the scheduler off
//! the async threads, and render with `output`; errors map to HTTP
//! statuses in one place ([`ApiError`]).
//! May use `sched`, `analysis` and `output`; never `rpc`.

use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

use crate::error::CoordError;
use crate::model::ids::{ImplausibleId, MAX_ID};
use crate::runtime::bulk_pool::{BulkPool, BulkThreads};
use crate::runtime::priority::ThreadClass;
use crate::sched::scheduler::Scheduler;

/// The web's thread (our choice): one, at niceness +10. Not idle-class
/// like checkpoint bytes: people wait for pages, and a coordinator busy
/// answering workers should still serve them.
const WEB_THREADS: BulkThreads = BulkThreads { threads: 1, class: ThreadClass::Nice(10) };

mod api;
mod dashboard;
pub mod hosts;
mod login;
pub mod metrics;
mod reports;

pub use hosts::AllowedHosts;

/// The address a request came from, which `rpc` puts in its extensions
/// (the failed-login backoff is by peer).
#[derive(Debug, Clone, Copy)]
pub struct Peer(pub std::net::IpAddr);

/// Put in a response's extensions when the request came from a logged-in
/// browser: `rpc` then counts its connection as proven, as it does one that
/// carried the token (its connection admission).
#[derive(Debug, Clone, Copy)]
pub struct Vouched;

/// Who may reach the routes, and how.
#[derive(Clone)]
pub struct Access {
    /// The bearer token of the API and the login, if any.
    pub token: Option<Arc<Vec<u8>>>,
    /// The bearer rule ([`BearerCheck`]).
    pub check: BearerCheck,
    /// Whether the listener serves TLS (so cookies are `Secure`).
    pub tls: bool,
    /// The `Host` names answered.
    pub hosts: AllowedHosts,
}

/// How an API request's `Authorization` header is checked against the
/// token: the rule gRPC calls meet, which `rpc` hands in (so that the web
/// names no protocol type). `Err` says why, for the 401's body.
pub type BearerCheck = fn(authorization: Option<&[u8]>, token: &[u8]) -> Result<(), String>;

/// What the handlers share.
#[derive(Clone)]
struct Web {
    state: Arc<Scheduler>,
    gate: login::Gate,
    check: BearerCheck,
    metrics: Arc<metrics::Metrics>,
    reports: Arc<reports::Reports>,
    pool: Arc<BulkPool>,
}

/// Why a request failed, as an HTTP status and a JSON body.
#[derive(Debug)]
pub struct ApiError(StatusCode, String);

impl From<CoordError> for ApiError {
    fn from(e: CoordError) -> Self {
        let code = match &e {
            CoordError::NotFound { .. } => StatusCode::NOT_FOUND,
            CoordError::Invalid { .. } | CoordError::Id(_) | CoordError::Sweep(_) => StatusCode::BAD_REQUEST,
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        };
        Self(code, e.to_string())
    }
}

impl From<ImplausibleId> for ApiError {
    fn from(e: ImplausibleId) -> Self {
        Self(StatusCode::BAD_REQUEST, e.to_string())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (self.0, [(header::CONTENT_TYPE, "application/json")], serde_json::json!({"error": self.1}).to_string())
            .into_response()
    }
}

/// The routes: the API and `/metrics` behind the bearer token when one is
/// set, the pages behind a login with it, both for the allowed host names
/// only; `/healthz` open. `metrics` is also what
/// [`metrics::Metrics::layer`] records into.
pub fn router(state: Arc<Scheduler>, access: Access, metrics: Arc<metrics::Metrics>) -> std::io::Result<Router> {
    let pool = Arc::new(BulkPool::start(WEB_THREADS)?);
    let Access { token, check, tls, hosts } = access;
    let web = Web { state, gate: login::Gate::new(token, tls), check, metrics, reports: Default::default(), pool };
    let api = Router::new()
        .route("/metrics", get(api::prometheus))
        .merge(api::routes())
        .route_layer(middleware::from_fn_with_state(web.clone(), bearer));
    let named = Router::new()
        .merge(api)
        .merge(dashboard::routes(web.clone()))
        .route_layer(middleware::from_fn_with_state(Arc::new(hosts), hosts::check));
    Ok(Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .merge(named)
        .layer(middleware::map_response(move |resp: Response| async move { http_headers(resp, tls) }))
        .with_state(web))
}

/// The headers every HTTP answer carries: `nosniff`, so that no browser
/// reads a JSON or text answer as a page or script; and over TLS,
/// `Strict-Transport-Security`, so that a browser that reached the
/// dashboard once over HTTPS never falls back to plain HTTP.
pub fn http_headers(mut resp: Response, tls: bool) -> Response {
    let h = resp.headers_mut();
    h.insert(header::X_CONTENT_TYPE_OPTIONS, header::HeaderValue::from_static("nosniff"));
    if tls {
        // A year (our choice), the usual figure for a host that stays on TLS.
        h.insert(header::STRICT_TRANSPORT_SECURITY, header::HeaderValue::from_static("max-age=31536000"));
    }
    resp
}

/// What no route answers: a gRPC call gets `unimplemented` as gRPC says
/// (a trailers-only answer), anything else a JSON 404 with the headers of
/// every HTTP answer ([`http_headers`]).
pub async fn fallback(req: Request, tls: bool) -> Response {
    if is_grpc(req.headers()) {
        let headers =
            [(header::CONTENT_TYPE, "application/grpc"), (header::HeaderName::from_static("grpc-status"), "12")];
        return (StatusCode::OK, headers).into_response();
    }
    let path: String = req.uri().path().chars().take(MAX_ID).collect();
    http_headers(ApiError(StatusCode::NOT_FOUND, format!("no route {path}")).into_response(), tls)
}

/// Whether a request (or response) is gRPC, by its content type.
pub fn is_grpc(headers: &HeaderMap) -> bool {
    headers.get(header::CONTENT_TYPE).is_some_and(|v| v.as_bytes().starts_with(b"application/grpc"))
}

/// Refuses an API request without the token, in constant time.
async fn bearer(State(web): State<Web>, req: Request, next: Next) -> Response {
    let Some(want) = web.gate.token() else { return next.run(req).await };
    let got = req.headers().get(header::AUTHORIZATION).map(|v| v.as_bytes());
    match (web.check)(got, want) {
        Ok(()) => next.run(req).await,
        Err(e) => ApiError(StatusCode::UNAUTHORIZED, e).into_response(),
    }
}

/// Runs scheduler work off the async threads, on the web's own thread at
/// a lower OS priority: fifty dashboards refreshing a 100-run page (a few
/// ms of rendering each) then wait their turn there, instead of taking CPU
/// from the heartbeats and leases of the async threads.
async fn call<T: Send + 'static>(
    web: &Web,
    f: impl FnOnce(&Scheduler) -> Result<T, CoordError> + Send + 'static,
) -> Result<T, ApiError> {
    let state = web.state.clone();
    let stopped = || CoordError::Panicked("the page thread stopped, or the request's work panicked".into());
    Ok(web.pool.run(move || f(&state)).await.ok_or_else(stopped)??)
}
