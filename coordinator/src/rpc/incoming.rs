//! The connections the server takes: at most [`Limits::max_connections`]
//! at once (a further client waits in the kernel's backlog until one
//! closes, rather than the process running out of file descriptors), of
//! which strangers' take at most three quarters ([`super::admission`]: a
//! newcomer closes the oldest unproven connection of the peer holding the
//! most, and when every slot is taken, one is closed for it). Each is closed
//! unless it makes a request with the token within
//! [`Limits::first_request`] of connecting (a TLS handshake included), and
//! when its client is silent for [`Limits::idle`] afterwards; with TCP
//! keepalive and no Nagle delay, reading at most
//! [`super::conn::READ_SLICE`] bytes a turn before it lets the other
//! connections go first. Accept errors, such as EMFILE, back off instead
//! of spinning.

use std::io;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::{mpsc, Semaphore};
use tokio_rustls::TlsAcceptor;
use tokio_stream::wrappers::ReceiverStream;

use super::admission::{Admission, Quota};
use super::conn::Conn;
use super::tls::{self, Stream};

/// File descriptors kept back from connections, for the store and the rest.
const RESERVED_FDS: u64 = 64;

/// How long an accept error waits before the next accept.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);

/// Bounds on the connections the server keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Connections open at once.
    pub max_connections: usize,
    /// Time a new connection has to make a request with the token (any
    /// request, without one): a slow or idle stranger holds a slot no longer.
    pub first_request: Duration,
    /// Time a connection may then stay silent.
    pub idle: Duration,
}

impl Limits {
    /// Limits for this process: as many connections as its file descriptor
    /// limit leaves room for; 10 s to make a first proven request (a CLI
    /// or worker makes its first within milliseconds), 5 minutes of
    /// silence (workers heartbeat every few seconds).
    pub fn for_this_process() -> Self {
        let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: getrlimit writes into the struct we own.
        let ok = unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } == 0;
        let fds = if ok { lim.rlim_cur } else { 1024 };
        let max = fds.saturating_sub(RESERVED_FDS).clamp(16, 65_536) as usize;
        Self { max_connections: max, first_request: Duration::from_secs(10), idle: Duration::from_secs(300) }
    }
}

/// The accepted connections of `listener`, as a stream for tonic; with
/// `tls`, each after its handshake, done off the accept loop so that a
/// slow client holds up no other.
pub fn incoming(listener: TcpListener, limits: Limits, tls: Option<TlsAcceptor>) -> ReceiverStream<io::Result<Stream>> {
    let (tx, rx) = mpsc::channel(16);
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let admission = Admission::new(Quota::of(limits.max_connections));
    tokio::spawn(async move {
        loop {
            let accepted = tokio::select! {
                // The server dropped the stream: stop, closing the socket.
                () = tx.closed() => return,
                r = listener.accept() => r,
            };
            let (stream, peer) = match accepted {
                Ok(a) => a,
                Err(e) => {
                    // EMFILE and its kind do not clear by retrying at once.
                    tracing::warn!("accept failed: {e}; backing off");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                    continue;
                }
            };
            // Every slot taken: a stranger's connection makes room, else
            // this one waits (one socket past the limit, of the reserve).
            let permit = match slots.clone().try_acquire_owned() {
                Ok(p) => p,
                Err(_) => {
                    admission.make_room();
                    tokio::select! {
                        () = tx.closed() => return,
                        p = slots.clone().acquire_owned() => match p { Ok(p) => p, Err(_) => return },
                    }
                }
            };
            let standing = admission.admit(peer.ip());
            let conn = Conn::new(stream, permit, standing, limits.first_request, limits.idle);
            let Some(acceptor) = &tls else {
                if tx.send(Ok(Stream::Plain(conn))).await.is_err() {
                    return;
                }
                continue;
            };
            let (acceptor, tx) = (acceptor.clone(), tx.clone());
            tokio::spawn(async move {
                match tls::handshake(&acceptor, conn, limits.first_request).await {
                    Ok(s) => {
                        let _ = tx.send(Ok(s)).await;
                    }
                    Err(e) => tracing::debug!("TLS handshake failed: {e}"),
                }
            });
        }
    });
    ReceiverStream::new(rx)
}
