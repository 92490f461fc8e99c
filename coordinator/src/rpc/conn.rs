//! One accepted connection ([`Conn`]), holding its slot of the server's
//! connection limit until it closes: closed when its client stays silent
//! too long, with TCP keepalive and no Nagle delay, reading at most
//! [`READ_SLICE`] bytes a turn before it lets the other connections go
//! first. The plain and the TLS listener both serve it.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::OwnedSemaphorePermit;
use tokio::time::{Instant, Sleep};
use tonic::transport::server::{Connected, TcpConnectInfo};

/// Bytes a connection reads in one turn on an async thread before it
/// yields to the others (our choice). The async threads run the
/// connections' tasks first come, first served, and an upload's task
/// otherwise reads up to its HTTP/2 window (1 MiB) per turn: with seventy
/// uploads ready, a heartbeat's connection waited behind all of their
/// turns (measured: the server timed heartbeats at p99 1.6 ms, the clients
/// at 40-90 ms). A slice bounds that wait without shrinking the windows,
/// which a worker across a WAN needs large.
pub const READ_SLICE: usize = 64 * 1024;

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
    pub(super) fn new(inner: TcpStream, slot: OwnedSemaphorePermit, first_byte: Duration, idle: Duration) -> Self {
        // Without TCP_NODELAY, a small response that follows another waits
        // out the peer's delayed ACK (some 40 ms).
        let _ = inner.set_nodelay(true);
        let keepalive = socket2::TcpKeepalive::new().with_time(Duration::from_secs(60));
        let _ = socket2::SockRef::from(&inner).set_tcp_keepalive(&keepalive);
        let deadline = Box::pin(tokio::time::sleep(first_byte));
        Self { inner, _slot: slot, deadline, heard: None, idle, this_turn: 0 }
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
    use std::sync::Arc;
    use std::task::{Wake, Waker};

    use tokio::io::AsyncWriteExt;
    use tokio::net::TcpListener;
    use tokio::sync::Semaphore;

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
        let mut conn = Conn::new(stream, slot, Duration::from_secs(30), Duration::from_secs(30));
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
