//! Retrying RPCs while the coordinator is away: exponential backoff with
//! full jitter, TLS failures treated as final, and a [`Patience`] that ends
//! the retries on shutdown (at once, or after a grace for the reports a
//! stopping worker still owes) or at a deadline.

use std::time::Duration;

use rand::Rng;
use tokio::sync::watch;
use tonic::{Code, Status};

/// How long a worker that is shutting down keeps trying to reach an absent
/// coordinator (to upload its last checkpoint and release its leases)
/// before it exits anyway; the leases then expire.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);

/// Whether a failed RPC is worth retrying (the coordinator may be away).
/// A TLS failure is not: no retry mends a certificate.
fn transient(s: &Status) -> bool {
    let retryable = matches!(
        s.code(),
        Code::Unavailable | Code::Unknown | Code::DeadlineExceeded | Code::Internal | Code::Cancelled | Code::Aborted
    );
    retryable && !proto::endpoint::is_tls_failure(s)
}

/// When to stop retrying: on shutdown (after [`SHUTDOWN_GRACE`] for the
/// calls that must try to reach the coordinator then), or at a deadline.
#[derive(Clone)]
pub struct Patience {
    shutdown: watch::Receiver<bool>,
    /// Keep trying for a while after shutdown (reports), or stop at once.
    grace: bool,
    /// Give up at this instant, shutdown or not.
    pub until: Option<tokio::time::Instant>,
    /// When the grace after a shutdown ends, once one was seen.
    grace_until: Option<tokio::time::Instant>,
}

impl Patience {
    pub fn new(shutdown: &watch::Receiver<bool>, grace: bool) -> Self {
        Self { shutdown: shutdown.clone(), grace, until: None, grace_until: None }
    }

    /// The instant to give up at now, if any.
    fn limit(&self) -> Option<tokio::time::Instant> {
        match (self.until, self.grace_until) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }
}

/// Retries `f` on transient errors with exponential backoff (100 ms to 5 s)
/// and full jitter; returns the first non-transient error, or `cancelled`
/// once `patience` runs out.
pub async fn retry<T, F, Fut>(what: &str, mut patience: Patience, mut f: F) -> Result<T, Status>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, Status>>,
{
    let mut delay = Duration::from_millis(100);
    loop {
        if *patience.shutdown.borrow() {
            if !patience.grace {
                return Err(Status::cancelled(format!("{what}: shutting down")));
            }
            patience.grace_until.get_or_insert_with(|| tokio::time::Instant::now() + SHUTDOWN_GRACE);
        }
        let err = match f().await {
            Ok(v) => return Ok(v),
            Err(s) if transient(&s) => s,
            Err(s) => return Err(s),
        };
        if patience.limit().is_some_and(|t| tokio::time::Instant::now() >= t) {
            return Err(Status::cancelled(format!("{what}: gave up: {}", err.message())));
        }
        tracing::warn!(what, code = ?err.code(), "coordinator unreachable; retrying: {}", err.message());
        let jitter = rand::rng().random_range(0..=delay.as_millis() as u64);
        let nap = tokio::time::sleep(Duration::from_millis(jitter.max(10)));
        let mut stop = patience.shutdown.clone();
        tokio::select! {
            () = nap => {}
            _ = stop.wait_for(|s| *s), if !*stop.borrow() => {}
        }
        delay = (delay * 2).min(Duration::from_secs(5));
    }
}
