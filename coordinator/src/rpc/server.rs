//! The transport: `run(listener, ..., shutdown)` serves the coordinator
//! service (behind the bearer-token check when a token is set), the
//! standard health service and reflection, the HTTP routes of
//! [`crate::web`] on the same listener, and expires leases on a timer.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::State;

use proto::v1::coordinator_server::CoordinatorServer;
use tokio::net::TcpListener;
use tonic::{Request, Status};

use super::conn::ConnInfo;
use super::incoming::{self, Limits};
use super::intake::Intake;
use super::service::Service;
use super::tls::{self, TlsError};
use crate::model::jobs::now_ms;
use crate::runtime::priority::Demotion;
use crate::sched::scheduler::Scheduler;
use crate::web::metrics::Metrics;
use crate::web::{Access, AllowedHosts, Peer, Vouched};

/// The default headroom a store's disk keeps beyond checkpoint bytes, MB
/// (our choice): room for some thousands of results and the store's own
/// log segments, where one study's checkpoints take hundreds of MB each.
pub const DEFAULT_MIN_FREE_MB: u64 = 512;

/// Server options.
#[derive(Debug, Clone)]
pub struct Options {
    /// Bearer token every coordinator RPC must carry, if any.
    pub token: Option<String>,
    /// How often workers heartbeat, ms.
    pub heartbeat_ms: u64,
    /// PEM certificate chain and private key: serve TLS (rustls) when set.
    pub tls: Option<(Vec<u8>, Vec<u8>)>,
    /// Bounds on the connections kept.
    pub limits: Limits,
    /// Checkpoint bytes taken in a second, MB; 0 is no limit
    /// ([`super::intake`]).
    pub checkpoint_mb_per_s: u64,
    /// How the background threads are demoted ([`crate::runtime::priority`]).
    pub background: Demotion,
    /// The `Host` names the HTTP routes answer ([`crate::web::hosts`]).
    pub hosts: AllowedHosts,
    /// Checkpoint bytes are refused while the store's disk has less free,
    /// MB; 0 is no limit.
    pub min_free_mb: u64,
}

/// The exit code of a coordinator whose store failed (sysexits'
/// `EX_TEMPFAIL`): a supervisor that restarts it mends it.
pub const STORE_FAILED_EXIT: u8 = 75;

/// How long the calls in flight may take to end once the store failed
/// (our choice): those that can end do so within it, and the rest are
/// stuck in the failed store.
const STORE_FAILED_DRAIN: Duration = Duration::from_secs(5);

/// How often leases are expired and the store's failure looked for (our
/// choice).
const TICK: Duration = Duration::from_millis(250);

/// Why `serve` stopped by itself: its store can write no more.
#[derive(Debug, thiserror::Error)]
#[error("the store can write no more ({0}): exiting with code 75 for a supervisor to restart the coordinator")]
pub struct StoreFailed(pub String);

/// Checks `authorization: Bearer <token>` in constant time.
#[derive(Clone)]
struct Auth(Option<Arc<Vec<u8>>>);

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(want) = &self.0 else { return Ok(req) };
        let got = req.metadata().get("authorization").map(|v| v.as_bytes());
        proto::auth::check_bearer(got, want).map_err(|e| Status::unauthenticated(e.to_string()))?;
        Ok(req)
    }
}

/// Checks what can be checked before anything is stored or announced:
/// that the TLS certificate and key make a server identity.
pub fn check(opts: &Options) -> Result<(), TlsError> {
    acceptor(opts).map(|_| ())
}

fn acceptor(opts: &Options) -> Result<Option<tokio_rustls::TlsAcceptor>, TlsError> {
    opts.tls.as_ref().map(|(cert, key)| tls::acceptor(cert, key)).transpose()
}

/// The bearer rule of every call, gRPC or HTTP ([`crate::web::BearerCheck`]).
fn check_bearer(authorization: Option<&[u8]>, token: &[u8]) -> Result<(), String> {
    proto::auth::check_bearer(authorization, token).map_err(|e| e.to_string())
}

/// Names the peer's address in a request's extensions as the web reads it
/// ([`Peer`]), from the connection's information ([`ConnInfo`]); and
/// proves the connection ([`super::admission`]) when the request carries
/// the token (or no token is set), or the web vouches for it (a logged-in
/// browser).
async fn admit(
    State(token): State<Option<Arc<Vec<u8>>>>,
    mut req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let conn = req.extensions().get::<ConnInfo>().cloned();
    let Some(conn) = conn else { return next.run(req).await };
    if let Some(addr) = conn.tcp.remote_addr() {
        req.extensions_mut().insert(Peer(addr.ip()));
    }
    // A bool, not a closure over `req`: the body is not `Sync`, and a
    // borrow held across the await below would make the future not `Send`.
    let carries_token = token.as_deref().is_none_or(|want| {
        let got = req.headers().get(axum::http::header::AUTHORIZATION).map(|v| v.as_bytes());
        check_bearer(got, want).is_ok()
    });
    if carries_token {
        conn.standing.prove();
    }
    let resp = next.run(req).await;
    if resp.extensions().get::<Vouched>().is_some() {
        conn.standing.prove();
    }
    resp
}

/// Serves until `shutdown` resolves.
pub async fn run(
    listener: TcpListener,
    state: Arc<Scheduler>,
    opts: Options,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<CoordinatorServer<Service>>().await;
    // Reflection in both versions: grpcurl before 1.8.8 and Python's
    // grpcio-reflection client ask v1alpha. It lists the health service too.
    let described = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let (reflection, reflection_v1alpha) = (described().build_v1()?, described().build_v1alpha()?);

    // The coordinator's own downtime must never expire a lease: each
    // lease's time counts again from the first tick (a store may take a
    // while to open), and the ticker stops the moment shutdown begins,
    // since workers cannot renew while the server drains.
    let ticker = {
        let state = state.clone();
        tokio::spawn(async move {
            state.regrace(now_ms());
            let mut every = tokio::time::interval(TICK);
            loop {
                every.tick().await;
                let s = state.clone();
                match tokio::task::spawn_blocking(move || s.tick(now_ms())).await {
                    Ok(Ok(n)) if n > 0 => tracing::info!(expired = n, "leases expired"),
                    Ok(Err(e)) => tracing::error!(error = %e, "lease expiry failed"),
                    _ => {}
                }
            }
        })
    };
    // A store that can write no more (its disk filled) stops the server:
    // only a new process mends it ([`crate::store::Store::failed`]). It is
    // watched apart from the ticks: a tick that writes after sled's I/O
    // error waits in sled for ever, and would hide the failure.
    let (failed_tx, mut failed_rx) = tokio::sync::watch::channel(None::<String>);
    let watcher = {
        let state = state.clone();
        tokio::spawn(async move {
            let mut every = tokio::time::interval(TICK);
            loop {
                every.tick().await;
                if let Some(why) = state.store().failed() {
                    let _ = failed_tx.send(Some(why));
                    return;
                }
            }
        })
    };

    // TLS is ours (`rpc::tls`), for an ALPN that offers HTTP/1.1 too.
    let tls = acceptor(&opts)?;
    let auth = Auth(opts.token.map(|t| Arc::new(t.into_bytes())));
    let intake = Intake::new(opts.checkpoint_mb_per_s).map_err(anyhow::Error::msg)?;
    let svc = Service::new(state.clone(), opts.heartbeat_ms, intake, opts.background.bulk)?
        .with_min_free_mb(opts.min_free_mb);
    let svc = CoordinatorServer::new(svc)
        .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES);
    // HTTP/2 pings find peers that vanished without closing.
    let builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(30)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)));
    // One router for gRPC and HTTP, timed as a whole; HTTP/1.1 too, for the
    // JSON API's clients (curl, pandas, browsers, Prometheus).
    let metrics = Arc::new(Metrics::default());
    let mut grpc = tonic::service::RoutesBuilder::default();
    grpc.add_service(health_service)
        .add_service(tonic::service::interceptor::InterceptedService::new(reflection, auth.clone()))
        .add_service(tonic::service::interceptor::InterceptedService::new(reflection_v1alpha, auth.clone()))
        .add_service(tonic::service::interceptor::InterceptedService::new(svc, auth.clone()));
    let tls_on = opts.tls.is_some();
    let access = Access { token: auth.0.clone(), check: check_bearer, tls: tls_on, hosts: opts.hosts };
    let all = grpc
        .routes()
        .into_axum_router()
        .merge(crate::web::router(state.clone(), access, metrics.clone())?)
        .fallback(move |req| crate::web::fallback(req, tls_on))
        .layer(axum::middleware::from_fn_with_state(metrics, Metrics::layer))
        .layer(axum::middleware::from_fn_with_state(auth.0.clone(), admit));
    let (stop_ticking, stop_watching) = (ticker.abort_handle(), watcher.abort_handle());
    let mut failed_watch = failed_rx.clone();
    let shutdown = async move {
        tokio::select! {
            () = shutdown => {}
            _ = failed_rx.wait_for(Option::is_some) => tracing::error!("the store failed: shutting down"),
        }
        stop_ticking.abort();
        stop_watching.abort();
    };
    let serve = builder
        .accept_http1(true)
        .add_routes(tonic::service::Routes::from(all))
        .serve_with_incoming_shutdown(incoming::incoming(listener, opts.limits, tls), shutdown);
    // A failed store may never answer the calls in flight (sled's writers
    // wait for ever after an I/O error of its log: an upload staging a
    // part when the disk filled), so their drain is bounded; what they
    // would have stored was never acknowledged.
    let stuck = async move {
        let _ = failed_watch.wait_for(Option::is_some).await;
        tokio::time::sleep(STORE_FAILED_DRAIN).await;
        tracing::error!(
            "calls in flight did not end {STORE_FAILED_DRAIN:?} after the store failed: exiting without them"
        );
    };
    let result = tokio::select! {
        r = serve => r,
        () = stuck => Ok(()),
    };
    ticker.abort();
    watcher.abort();
    if let Some(why) = state.store().failed() {
        // Never dropped: sled's drop flushes, and after an I/O error of its
        // write path that flush waits for ever. Everything acknowledged is
        // durable already, and the process is about to exit.
        std::mem::forget(state);
        return Err(StoreFailed(why).into());
    }
    // The rows of leases and renewals since the last tick, then a flush;
    // no expiry, which the next start's first tick decides.
    tokio::task::spawn_blocking(move || -> anyhow::Result<()> {
        state.write_renewals()?;
        Ok(state.store().flush()?)
    })
    .await??;
    result?;
    Ok(())
}
