//! The connections the server takes: at most [`Limits::max_connections`]
//! at once (a further client waits in the kernel's backlog until one
//! closes, rather than the process running out of file descriptors), each
//! closed when its client sends nothing within [`Limits::first_byte`] of
//! connecting or for [`Limits::idle`] afterwards, with TCP keepalive and no
//! Nagle delay, reading at most [`super::conn::READ_SLICE`] bytes a turn before it lets
//! the other connections go first. Accept errors, such as EMFILE, back off
//! instead of spinning.
//! With TLS, a connection's handshake must end within
//! [`Limits::first_byte`] too.

use std::io;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::{mpsc, Semaphore};
use tokio_rustls::TlsAcceptor;
use tokio_stream::wrappers::ReceiverStream;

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
    /// Time a new connection has to send its first bytes.
    pub first_byte: Duration,
    /// Time a connection may then stay silent.
    pub idle: Duration,
}

impl Limits {
    /// Limits for this process: as many connections as its file descriptor
    /// limit leaves room for; 10 s to start speaking, 5 minutes of silence
    /// (workers heartbeat every few seconds).
    pub fn for_this_process() -> Self {
        let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: getrlimit writes into the struct we own.
        let ok = unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } == 0;
        let fds = if ok { lim.rlim_cur } else { 1024 };
        let max = fds.saturating_sub(RESERVED_FDS).clamp(16, 65_536) as usize;
        Self { max_connections: max, first_byte: Duration::from_secs(10), idle: Duration::from_secs(300) }
    }
}

/// The accepted connections of `listener`, as a stream for tonic; with
/// `tls`, each after its handshake, done off the accept loop so that a
/// slow client holds up no other.
pub fn incoming(listener: TcpListener, limits: Limits, tls: Option<TlsAcceptor>) -> ReceiverStream<io::Result<Stream>> {
    let (tx, rx) = mpsc::channel(16);
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    tokio::spawn(async move {
        loop {
            let accepted = tokio::select! {
                // The server dropped the stream: stop, closing the socket.
                () = tx.closed() => return,
                permit = slots.clone().acquire_owned() => match permit {
                    Ok(permit) => tokio::select! {
                        () = tx.closed() => return,
                        r = listener.accept() => r.map(|(stream, _)| (stream, permit)),
                    },
                    Err(_) => return,
                },
            };
            match accepted {
                Ok((stream, permit)) => {
                    let conn = Conn::new(stream, permit, limits.first_byte, limits.idle);
                    let Some(acceptor) = &tls else {
                        if tx.send(Ok(Stream::Plain(conn))).await.is_err() {
                            return;
                        }
                        continue;
                    };
                    let (acceptor, tx) = (acceptor.clone(), tx.clone());
                    tokio::spawn(async move {
                        match tls::handshake(&acceptor, conn, limits.first_byte).await {
                            Ok(s) => {
                                let _ = tx.send(Ok(s)).await;
                            }
                            Err(e) => tracing::debug!("TLS handshake failed: {e}"),
                        }
                    });
                }
                Err(e) => {
                    // EMFILE and its kind do not clear by retrying at once.
                    tracing::warn!("accept failed: {e}; backing off");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                }
            }
        }
    });
    ReceiverStream::new(rx)
}
