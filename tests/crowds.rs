//! Crowds of connections that make no request, against a real `serve`
//! whose file descriptor limit is 256: idle sockets past the limit, and
//! strangers from other loopback addresses that trickle an HTTP/1.1 head
//! or sit idle after an HTTP/2 preface, connecting again each time they
//! are closed. `status` still answers within 2 s, and the coordinator
//! does not spin.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::util::{announced, tmp, wait_until, COORDINATOR};

/// `coordinator serve` with `extra` flags, its file descriptor limit
/// `nofile`; its address.
fn serve_with_nofile(data: &std::path::Path, nofile: u64, extra: &[&str]) -> (Child, String) {
    let mut serve = Command::new(COORDINATOR);
    serve
        .args(["serve", "--listen", "127.0.0.1:0", "--data", data.to_str().unwrap()])
        .args(extra)
        .env("RUST_LOG", "error")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    // SAFETY: setrlimit is async-signal-safe; the struct lives on this stack.
    unsafe {
        serve.pre_exec(move || {
            let lim = libc::rlimit { rlim_cur: nofile, rlim_max: nofile };
            if libc::setrlimit(libc::RLIMIT_NOFILE, &lim) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
    let mut child = serve.spawn().unwrap();
    let addr = announced(child.stderr.take().unwrap(), "listening on ");
    (child, addr)
}

/// User plus system CPU seconds of process `pid` so far.
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the parenthesised name; utime and stime are 14 and 15.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap();
    // SAFETY: sysconf has no preconditions.
    ticks / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64
}

/// `coordinator status` against `addr` with `extra` flags: whether it
/// succeeded, and how long it took.
fn timed_status(addr: &str, extra: &[&str]) -> (std::process::Output, Duration) {
    let t0 = Instant::now();
    let o = Command::new(COORDINATOR)
        .args(["status", "--coordinator", &format!("http://{addr}")])
        .args(extra)
        .output()
        .unwrap();
    (o, t0.elapsed())
}

#[test]
fn idle_connections_past_the_fd_limit_neither_spin_the_coordinator_nor_lock_out_status() {
    let tmp_dir = tmp("idle");
    let (mut child, addr) = serve_with_nofile(&tmp_dir.path().join("data"), 256, &[]);
    // More idle connections than the process has file descriptors.
    let idle: Vec<std::net::TcpStream> = (0..300).filter_map(|_| std::net::TcpStream::connect(&addr).ok()).collect();
    assert!(idle.len() >= 250, "only {} connections opened", idle.len());
    let (cpu0, t0) = (cpu_seconds(child.id()), Instant::now());
    let (o, waited) = timed_status(&addr, &[]);
    let cpu = cpu_seconds(child.id()) - cpu0;
    let _ = child.kill();
    let _ = child.wait();
    assert!(o.status.success(), "status failed after {waited:?}: {}", String::from_utf8_lossy(&o.stderr));
    assert!(waited < Duration::from_secs(2), "status took {waited:?}");
    let waited = t0.elapsed().as_secs_f64();
    assert!(cpu < 0.5 * waited + 0.5, "the coordinator spun: {cpu:.2} s of CPU in {waited:.2} s");
    drop(idle);
}

/// The client preface of HTTP/2 and an empty SETTINGS frame: a connection
/// that then says nothing holds its place as an idle HTTP/2 client does.
const H2_PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00";

/// Strangers holding connections without ever finishing a request, on a
/// thread of their own; each connects again when the server closes it.
struct Crowd {
    stop: Arc<AtomicBool>,
    connected: Arc<AtomicUsize>,
    closed: Arc<AtomicUsize>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Crowd {
    /// `n` strangers to `addr` from `peers` addresses 127.0.1.x, every
    /// other one trickling an HTTP/1.1 head (a header line each 500 ms),
    /// the others idle after an HTTP/2 preface.
    fn start(addr: SocketAddr, n: usize, peers: u8) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let (connected, closed) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
        let (s, c, k) = (stop.clone(), connected.clone(), closed.clone());
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            rt.block_on(async move {
                let tasks: Vec<_> = (0..n)
                    .map(|i| {
                        let from = IpAddr::V4(Ipv4Addr::new(127, 0, 1, 1 + (i % peers as usize) as u8));
                        tokio::spawn(stranger(addr, from, i % 2 == 0, s.clone(), c.clone(), k.clone()))
                    })
                    .collect();
                for t in tasks {
                    let _ = t.await;
                }
            });
        });
        Self { stop, connected, closed, thread: Some(thread) }
    }
}

impl Drop for Crowd {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// One stranger: connect from `from`, start a request and never finish
/// it; when the server closes the connection, count it and start over.
async fn stranger(
    addr: SocketAddr,
    from: IpAddr,
    slow_h1: bool,
    stop: Arc<AtomicBool>,
    connected: Arc<AtomicUsize>,
    closed: Arc<AtomicUsize>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    while !stop.load(Ordering::SeqCst) {
        let sock = tokio::net::TcpSocket::new_v4().unwrap();
        sock.bind(SocketAddr::new(from, 0)).unwrap();
        let Ok(mut s) = sock.connect(addr).await else { continue };
        connected.fetch_add(1, Ordering::SeqCst);
        let first: &[u8] = if slow_h1 { b"GET /api/v1/sweeps HTTP/1.1\r\nHost: localhost\r\n" } else { H2_PREFACE };
        let mut buf = [0u8; 1024];
        let mut alive = s.write_all(first).await.is_ok();
        while alive && !stop.load(Ordering::SeqCst) {
            tokio::select! {
                // Whatever the server says (its SETTINGS) is ignored; its
                // end of the connection is counted.
                r = s.read(&mut buf) => alive = matches!(r, Ok(n) if n > 0),
                () = tokio::time::sleep(Duration::from_millis(500)) => {
                    if slow_h1 {
                        alive = s.write_all(b"X-Slow: 1\r\n").await.is_ok();
                    }
                }
            }
        }
        if !alive {
            closed.fetch_add(1, Ordering::SeqCst);
        }
    }
}

/// 300 slow strangers from 20 addresses, beyond the 192 connections that
/// a limit of 256 file descriptors leaves: before, they held every slot
/// and `status` timed out; now they share the unproven three quarters,
/// each newcomer closing one of the peer holding most, and none lives
/// 10 s without a request with the token.
#[test]
fn slow_strangers_past_the_fd_limit_never_keep_an_authenticated_status_waiting() {
    let tmp_dir = tmp("slow-strangers");
    let dir = tmp_dir.path();
    let token = dir.join("token");
    std::fs::write(&token, "s3cret\n").unwrap();
    let token = token.to_str().unwrap();
    let (mut child, addr) = serve_with_nofile(&dir.join("data"), 256, &["--token-file", token]);
    let crowd = Crowd::start(addr.parse().unwrap(), 300, 20);
    wait_until("every stranger connected", Duration::from_secs(30), || crowd.connected.load(Ordering::SeqCst) >= 300);
    // Across the first deadline (10 s): the strangers closed then come
    // back at once, wave after wave.
    let t0 = Instant::now();
    let mut slowest = Duration::ZERO;
    for i in 1..=8u32 {
        let (o, took) = timed_status(&addr, &["--token-file", token]);
        assert!(o.status.success(), "status {i} failed after {took:?}: {}", String::from_utf8_lossy(&o.stderr));
        assert!(took < Duration::from_secs(2), "status {i} took {took:?}");
        slowest = slowest.max(took);
        // Paced, not waiting on anything: the next call 1.5 s on.
        if let Some(rest) = (t0 + Duration::from_millis(1500) * i).checked_duration_since(Instant::now()) {
            std::thread::sleep(rest);
        }
    }
    let closed = crowd.closed.load(Ordering::SeqCst);
    drop(crowd);
    let _ = child.kill();
    let _ = child.wait();
    // The crowd pressed: the server closed strangers to make room and at
    // their deadline, hundreds of times.
    assert!(closed >= 200, "the server closed only {closed} strangers' connections (slowest status {slowest:?})");
}
