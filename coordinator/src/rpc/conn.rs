//! One accepted connection ([`Conn`]), holding its slot of the server's
//! connection limit until it closes: closed when it makes no proven
//! request in time, when [`super::admission`] closes it to make room, or
//! when its client stays silent too long; with TCP keepalive and no Nagle
//! delay, reading at most [`READ_SLICE`] bytes a turn before it lets the
//! other connections go first. The plain and the TLS listener both serve
//! it, and its standing travels with each request ([`ConnInfo`]).

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::OwnedSemaphorePermit;
use tokio::time::{Instant, Sleep};
use tonic::transport::server::{Connected, TcpConnectInfo};

use super::admission::Standing;

/// Bytes a connection reads in one turn on an async thread before it
/// yields to the others (our choice). The async threads run the
/// connections' tasks first come, first served, and an upload's task
/// otherwise reads up to its HTTP/2 window (1 MiB) per turn: with seventy
/// uploads ready, a heartbeat's connection waited behind all of their
/// turns (measured: the server timed heartbeats at p99 1.6 ms, the clients
/// at 40-90 ms). A slice bounds that wait without shrinking the windows,
/// which a worker across a WAN needs large.
pub const READ_SLICE: usize = 64 * 1024;

/// What a request knows of its connection: the peer's address, and the
/// standing that a request with the token proves.
#[derive(Clone)]
pub struct ConnInfo {
    pub tcp: TcpConnectInfo,
    pub standing: Arc<Standing>,
}

/// One accepted connection, holding its slot until it closes.
pub struct Conn {
    inner: TcpStream,
    _slot: OwnedSemaphorePermit,
    standing: Arc<Standing>,
    /// Fires at the latest time the connection may live unproven, then at
    /// the latest its client may stay silent, or earlier: re-armed lazily
    /// from `heard` when it fires, so that a read costs a clock read
    /// rather than a timer-wheel update.
    deadline: Pin<Box<Sleep>>,
    born: Instant,
    heard: Option<Instant>,
    idle: Duration,
    /// Bytes read in this turn, against [`READ_SLICE`].
    this_turn: usize,
}

impl Conn {
    /// A connection that must be proven within `first_request` and then
    /// speak at least every `idle`.
    pub(super) fn new(
        inner: TcpStream,
        slot: OwnedSemaphorePermit,
        standing: Standing,
        first_request: Duration,
        idle: Duration,
    ) -> Self {
        // Without TCP_NODELAY, a small response that follows another waits
        // out the peer's delayed ACK (some 40 ms).
        let _ = inner.set_nodelay(true);
        let keepalive = socket2::TcpKeepalive::new().with_time(Duration::from_secs(60));
        let _ = socket2::SockRef::from(&inner).set_tcp_keepalive(&keepalive);
        let deadline = Box::pin(tokio::time::sleep(first_request));
        let standing = Arc::new(standing);
        Self { inner, _slot: slot, standing, deadline, born: Instant::now(), heard: None, idle, this_turn: 0 }
    }

    /// Whether the connection is past its time: still unproven when the
    /// first deadline fires, or silent too long; re-arms the timer when it
    /// fired early.
    fn past_its_time(&mut self, cx: &mut Context<'_>) -> bool {
        loop {
            if self.deadline.as_mut().poll(cx).is_pending() {
                return false;
            }
            if !self.standing.is_proven() {
                return true;
            }
            let since = self.heard.unwrap_or(self.born);
            if since + self.idle <= Instant::now() {
                return true;
            }
            self.deadline.as_mut().reset(since + self.idle);
        }
    }
}

impl Connected for Conn {
    type ConnectInfo = ConnInfo;
    fn connect_info(&self) -> ConnInfo {
        ConnInfo { tcp: self.inner.connect_info(), standing: self.standing.clone() }
    }
}

impl AsyncRead for Conn {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        // Only an unproven connection is ever told to close.
        if !self.standing.is_proven() && self.standing.closed(cx.waker()) {
            return Poll::Ready(Err(io::Error::new(io::ErrorKind::ConnectionAborted, "closed to make room")));
        }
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
                if self.past_its_time(cx) {
                    Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, "no proven request, or silent")))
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
    use std::sync::Arc;
    use std::task::{Wake, Waker};

    use tokio::io::AsyncWriteExt;
    use tokio::net::TcpListener;
    use tokio::sync::Semaphore;

    use super::*;
    use crate::rpc::admission::{Admission, Quota};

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
        let standing = Admission::new(Quota::of(4)).admit(addr.ip());
        let mut conn = Conn::new(stream, slot, standing, Duration::from_secs(30), Duration::from_secs(30));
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

    /// A connection accepted from a client on loopback, admitted by
    /// `admission`, with the client's end.
    async fn accepted(admission: &Admission, first_request: Duration) -> (Conn, TcpStream) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let client = TcpStream::connect(listener.local_addr().unwrap()).await.unwrap();
        let (stream, peer) = listener.accept().await.unwrap();
        let slot = Arc::new(Semaphore::new(1)).acquire_owned().await.unwrap();
        let standing = admission.admit(peer.ip());
        (Conn::new(stream, slot, standing, first_request, Duration::from_secs(30)), client)
    }

    /// Reads `conn` to its end: the bytes, or the error that ended it.
    async fn drain(mut conn: Conn) -> Result<usize, io::Error> {
        use tokio::io::AsyncReadExt;
        let (mut n, mut buf) = (0, [0u8; 64]);
        loop {
            match conn.read(&mut buf).await? {
                0 => return Ok(n),
                k => n += k,
            }
        }
    }

    /// A byte every 20 ms for `for_ms`, then the end.
    async fn trickle(mut client: TcpStream, for_ms: u64) {
        let until = Instant::now() + Duration::from_millis(for_ms);
        while Instant::now() < until {
            if client.write_all(b"x").await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let _ = client.shutdown().await;
    }

    #[tokio::test]
    async fn an_unproven_connection_ends_at_its_deadline_though_its_client_trickles() {
        let admission = Admission::new(Quota::of(8));
        let (conn, client) = accepted(&admission, Duration::from_millis(300)).await;
        let writer = tokio::spawn(trickle(client, 5_000));
        let start = Instant::now();
        let err = drain(conn).await.expect_err("an unproven connection must end");
        assert_eq!(err.kind(), io::ErrorKind::TimedOut);
        let took = start.elapsed();
        assert!(took >= Duration::from_millis(290) && took < Duration::from_secs(3), "ended after {took:?}");
        writer.abort();
    }

    #[tokio::test]
    async fn a_proven_connection_outlives_that_deadline() {
        let admission = Admission::new(Quota::of(8));
        let (conn, client) = accepted(&admission, Duration::from_millis(100)).await;
        conn.connect_info().standing.prove();
        let writer = tokio::spawn(trickle(client, 600));
        let n = drain(conn).await.expect("a proven connection reads on to its end");
        assert!(n >= 10, "{n} bytes");
        writer.await.unwrap();
    }

    #[tokio::test]
    async fn a_connection_closed_to_make_room_ends_its_pending_read() {
        let admission = Admission::new(Quota { unproven: 8, per_peer: 1 });
        let (conn, _client) = accepted(&admission, Duration::from_secs(60)).await;
        let reader = tokio::spawn(drain(conn));
        tokio::task::yield_now().await;
        // A second connection from the same peer, past its share of one.
        let (_newer, _newer_client) = accepted(&admission, Duration::from_secs(60)).await;
        let ended = tokio::time::timeout(Duration::from_secs(5), reader).await.expect("the read ends at once");
        assert_eq!(ended.unwrap().expect_err("closed").kind(), io::ErrorKind::ConnectionAborted);
    }
}
