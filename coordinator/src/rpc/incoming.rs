//! The connections the server takes: at most [`Limits::max_connections`]
//! at once (a further client waits in the kernel's backlog until one
//! closes, rather than the process running out of file descriptors), each
//! closed when its client sends nothing within [`Limits::first_byte`] of
//! connecting or for [`Limits::idle`] afterwards, with TCP keepalive and no
//! Nagle delay, reading at most [`READ_SLICE`] bytes a turn before it lets
//! the other connections go first. Accept errors, such as EMFILE, back off
//! instead of spinning.
//! With TLS, a connection's handshake must end within
//! [`Limits::first_byte`] too.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep};
use tokio_rustls::TlsAcceptor;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::{Connected, TcpConnectInfo};

use super::tls::{self, Stream};

/// File descriptors kept back from connections, for the store and the rest.
const RESERVED_FDS: u64 = 64;

/// How long an accept error waits before the next accept.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);

/// Bytes a connection reads in one turn on an async thread before it
/// yields to the others (our choice). The async threads run the
/// connections' tasks first come, first served, and an upload's task
/// otherwise reads up to its HTTP/2 window (1 MiB) per turn: with seventy
/// uploads ready, a heartbeat's connection waited behind all of their
/// turns (measured: the server timed heartbeats at p99 1.6 ms, the clients
/// at 40-90 ms). A slice bounds that wait without shrinking the windows,
/// which a worker across a WAN needs large.
pub const READ_SLICE: usize = 64 * 1024;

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
                    let conn = Conn::new(stream, permit, limits);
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

/// One accepted connection, holding its slot until it closes.
pub struct Conn {
    inner: TcpStream,
    _slot: OwnedSemaphorePermit,
    /// Fires at the latest time the client may stay silent, or earlier:
    /// re-armed lazily from `heard` when it fires, so that a read costs a
    /// clock read rather than a timer-wheel update.
    deadline: Pin<Box<Sleep>>,
    heard: Option<Instant>,
    idle: Duration,
    /// Bytes read in this turn, against [`READ_SLICE`].
    this_turn: usize,
}

impl Conn {
    fn new(inner: TcpStream, slot: OwnedSemaphorePermit, limits: Limits) -> Self {
        // Without TCP_NODELAY, a small response that follows another waits
        // out the peer's delayed ACK (some 40 ms).
        let _ = inner.set_nodelay(true);
        let keepalive = socket2::TcpKeepalive::new().with_time(Duration::from_secs(60));
        let _ = socket2::SockRef::from(&inner).set_tcp_keepalive(&keepalive);
        let deadline = Box::pin(tokio::time::sleep(limits.first_byte));
        Self { inner, _slot: slot, deadline, heard: None, idle: limits.idle, this_turn: 0 }
    }

    /// Whether the client has been silent too long; re-arms the timer when
    /// it fired early.
    fn silent_too_long(&mut self, cx: &mut Context<'_>) -> bool {
        loop {
            if self.deadline.as_mut().poll(cx).is_pending() {
                return false;
            }
            match self.heard {
                Some(at) if at + self.idle > Instant::now() => self.deadline.as_mut().reset(at + self.idle),
                _ => return true,
            }
        }
    }
}

impl Connected for Conn {
    type ConnectInfo = TcpConnectInfo;
    fn connect_info(&self) -> TcpConnectInfo {
        self.inner.connect_info()
    }
}

impl AsyncRead for Conn {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        if self.this_turn >= READ_SLICE {
            // Its slice is used: to the back of the queue, woken at once.
            self.this_turn = 0;
            cx.waker().wake_by_ref();
            return Poll::Pending;
        }
        let before = buf.filled().len();
        match Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Ready(Ok(())) if buf.filled().len() > before => {
                self.heard = Some(Instant::now());
                self.this_turn += buf.filled().len() - before;
                Poll::Ready(Ok(()))
            }
            Poll::Pending => {
                self.this_turn = 0;
                if self.silent_too_long(cx) {
                    Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, "client silent")))
                } else {
                    Poll::Pending
                }
            }
            other => other,
        }
    }
}

impl AsyncWrite for Conn {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, data: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, data)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::task::{Wake, Waker};

    use tokio::io::AsyncWriteExt;

    use super::*;

    /// A waker that counts its wakes.
    struct Count(AtomicUsize);

    impl Wake for Count {
        fn wake(self: Arc<Self>) {
            self.0.fetch_add(1, Ordering::SeqCst);
        }
    }

    #[tokio::test]
    async fn a_connection_yields_after_each_slice_and_loses_no_byte() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let sent: Vec<u8> = (0..4 * READ_SLICE + 123).map(|i| (i * 7 % 251) as u8).collect();
        let writer = {
            let sent = sent.clone();
            tokio::spawn(async move {
                let mut c = TcpStream::connect(addr).await.unwrap();
                c.write_all(&sent).await.unwrap();
                c.shutdown().await.unwrap();
            })
        };
        let (stream, _) = listener.accept().await.unwrap();
        let slot = Arc::new(Semaphore::new(1)).acquire_owned().await.unwrap();
        let limits = Limits { max_connections: 1, first_byte: Duration::from_secs(30), idle: Duration::from_secs(30) };
        let mut conn = Conn::new(stream, slot, limits);
        let count = Arc::new(Count(AtomicUsize::new(0)));
        let waker = Waker::from(count.clone());
        let mut cx = Context::from_waker(&waker);
        let (mut got, mut turn, mut yields, mut buf) = (Vec::new(), 0, 0, vec![0u8; 8192]);
        loop {
            let mut rb = ReadBuf::new(&mut buf);
            let woken = count.0.load(Ordering::SeqCst);
            match Pin::new(&mut conn).poll_read(&mut cx, &mut rb) {
                Poll::Ready(Ok(())) if rb.filled().is_empty() => break,
                Poll::Ready(Ok(())) => {
                    assert!(turn < READ_SLICE, "read on past its slice: {turn} bytes this turn");
                    turn += rb.filled().len();
                    got.extend_from_slice(rb.filled());
                }
                Poll::Ready(Err(e)) => panic!("read failed: {e}"),
                Poll::Pending => {
                    if turn >= READ_SLICE {
                        // The slice's end: woken at once, to read on later.
                        assert_eq!(count.0.load(Ordering::SeqCst), woken + 1, "a slice's end must wake the task");
                        yields += 1;
                    }
                    turn = 0;
                    tokio::task::yield_now().await;
                }
            }
        }
        writer.await.unwrap();
        assert_eq!(got.len(), sent.len());
        assert!(got == sent, "the bytes came out changed or out of order");
        assert!(yields >= 3, "{yields} yields for {} bytes", sent.len());
    }
}
