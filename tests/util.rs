//! Helpers shared by the end-to-end tests: the binaries, temporary
//! directories, polling with a deadline, a `coordinator serve` process,
//! `worker join` and `worker train` processes, stored results, and pause
//! points that hold a job where a test needs it.
//!
//! No test may depend on how fast the machine trains: one that needs a job
//! mid-training (to signal, kill, cut off or read it) pauses the job there
//! ([`Pauses`]) and acts while it is held, never on a step it hopes to
//! catch in passing.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStderr, Command, Output, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::Value;

pub const COORDINATOR: &str = env!("CARGO_BIN_EXE_coordinator");

/// Whether the tests run under CI (`CI=true`), where a test that cannot
/// run here fails instead of skipping: CI installs everything they need.
pub fn under_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
}

pub fn worker_bin() -> PathBuf {
    let p = Path::new(COORDINATOR).with_file_name("worker");
    assert!(p.exists(), "{} is missing: run `cargo test --workspace` (or `cargo build -p worker`)", p.display());
    p
}

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A fresh temporary directory, removed when the guard drops.
pub fn tmp(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new().prefix(&format!("e2e-{name}-")).tempdir().unwrap()
}

/// Polls `cond` until it holds, or panics after `limit`.
pub fn wait_until(what: &str, limit: Duration, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < limit, "timed out after {limit:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The rest of the first line of `stderr` that starts with `prefix` (an
/// address a process announces); stderr keeps being drained afterwards.
pub fn announced(stderr: ChildStderr, prefix: &'static str) -> String {
    announced_and_kept(stderr, prefix).0
}

/// [`announced`], and all of stderr, once the child closes it.
pub fn announced_and_kept(stderr: ChildStderr, prefix: &'static str) -> (String, std::thread::JoinHandle<String>) {
    let (tx, rx) = mpsc::channel();
    let kept = std::thread::spawn(move || {
        let mut all = String::new();
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Some(rest) = line.strip_prefix(prefix) {
                let _ = tx.send(rest.to_owned());
            }
            all += &line;
            all.push('\n');
        }
        all
    });
    let found = rx.recv_timeout(Duration::from_secs(60)).unwrap_or_else(|_| panic!("no `{prefix}` line within 60 s"));
    (found, kept)
}

pub struct Coordinator {
    pub child: Child,
    pub url: String,
    pub port: u16,
    pub data: PathBuf,
}

impl Coordinator {
    pub fn start(data: &Path, port: u16, extra: &[&str]) -> Self {
        let mut child = Command::new(COORDINATOR)
            .args(["serve", "--listen", &format!("127.0.0.1:{port}"), "--data", data.to_str().unwrap()])
            .args(extra)
            .env("RUST_LOG", "warn")
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .expect("coordinator starts");
        let addr = announced(child.stderr.take().unwrap(), "listening on ");
        let port = addr.rsplit(':').next().unwrap().parse().unwrap();
        Self { child, url: format!("http://{addr}"), port, data: data.to_owned() }
    }

    pub fn cli(&self, args: &[&str]) -> Output {
        Command::new(COORDINATOR).args(args).args(["--coordinator", &self.url]).output().unwrap()
    }

    /// Writes `toml` to `file`, submits it, and returns the sweep's id and
    /// its runs' ids (in grid order).
    pub fn submit(&self, file: &Path, toml: &str) -> (String, Vec<String>) {
        std::fs::write(file, toml).unwrap();
        let o = self.cli(&["submit", file.to_str().unwrap()]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let id = String::from_utf8(o.stdout).unwrap().split_whitespace().nth(1).unwrap().to_owned();
        let runs = self.run_ids(&id, &[]);
        (id, runs)
    }

    pub fn status(&self) -> Value {
        let o = self.cli(&["status", "--json"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap()
    }

    /// The ids of `sweep`'s runs in its grid order (ids are content keys,
    /// so tests look them up); `extra` adds flags such as a token file.
    pub fn run_ids(&self, sweep: &str, extra: &[&str]) -> Vec<String> {
        let mut args = vec!["jobs", "--json", "--sweep", sweep];
        args.extend_from_slice(extra);
        let o = self.cli(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let jobs: Value = serde_json::from_slice(&o.stdout).unwrap();
        jobs.as_array().unwrap().iter().map(|j| j["job_id"].as_str().unwrap().to_owned()).collect()
    }

    /// The training step of the checkpoint the coordinator has committed
    /// for `run`, as its run page says.
    pub fn committed_checkpoint(&self, run: &str) -> Option<u64> {
        committed_checkpoint(&http_get(self.port, &format!("/runs/{run}")))
    }

    pub fn kill(mut self) -> (PathBuf, u16) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
        (self.data.clone(), self.port)
    }
}

impl Drop for Coordinator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The body of `GET path` from a plaintext, tokenless coordinator on
/// loopback `port`.
pub fn http_get(port: u16, path: &str) -> String {
    get_with(port, path, "").2
}

/// `GET path` with `extra` header lines (each ending in CRLF): the status
/// code, the head and the body.
pub fn get_with(port: u16, path: &str, extra: &str) -> (u16, String, String) {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{extra}Connection: close\r\n\r\n").unwrap();
    let mut raw = String::new();
    s.read_to_string(&mut raw).unwrap();
    let (head, body) = raw.split_once("\r\n\r\n").unwrap();
    let code = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    (code, head.to_owned(), body.to_owned())
}

/// The step of the committed checkpoint a run page names, if any. A test
/// that needs a job to resume from the coordinator's checkpoint waits for
/// it: uploads go on beside training, and a loaded machine stores them
/// late.
pub fn committed_checkpoint(run_page: &str) -> Option<u64> {
    let after = run_page.split("committed at training step ").nth(1)?;
    after.split(|c: char| !c.is_ascii_digit()).next()?.parse().ok()
}

pub fn join(url: &str, work: &Path, log: &Path) -> Child {
    join_with(url, work, log, &[])
}

/// [`join`] with more environment: a [`Pauses::env`], say.
pub fn join_with(url: &str, work: &Path, log: &Path, env: &[(&str, String)]) -> Child {
    Command::new(worker_bin())
        .args(["join", "--coordinator", url, "--work-dir", work.to_str().unwrap()])
        .envs(env.iter().map(|(k, v)| (k, v)))
        .env("RAYON_NUM_THREADS", "1")
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap()
}

/// The stdout of a command that must have succeeded (its stderr shown if not).
pub fn ok(o: &Output) -> String {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout.clone()).unwrap()
}

pub fn exited_ok(child: &mut Child, limit: Duration) {
    let mut status = None;
    wait_until("a worker to exit", limit, || {
        status = child.try_wait().unwrap();
        status.is_some()
    });
    assert!(status.unwrap().success(), "worker exited with {status:?}");
}

/// `worker train` for `(w_j, seed)` with the budgets of `sweep`.
pub fn reference(w_j: &str, seed: &str, budgets: [&str; 3]) -> Value {
    reference_of("ddpg", w_j, seed, budgets)
}

/// [`reference`] with the learner `algorithm` (`ddpg` or `td3`).
pub fn reference_of(algorithm: &str, w_j: &str, seed: &str, budgets: [&str; 3]) -> Value {
    let o = Command::new(worker_bin())
        .args(["train", "--algorithm", algorithm, "--wj", w_j, "--seed", seed])
        .args(["--train-steps", budgets[0], "--test-steps", budgets[1]])
        .args(["--checkpoint-every", budgets[2], "--json"])
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// Stored results by `(w_j, seed)`, read from a stopped coordinator's store.
pub fn export(data: &Path) -> Vec<(f64, u64, Value)> {
    export_of(data, None)
}

/// The same, of sweep `sweep` when the store holds several.
pub fn export_of(data: &Path, sweep: Option<&str>) -> Vec<(f64, u64, Value)> {
    let o = Command::new(COORDINATOR)
        .args(["export", "--format", "json", "--data", data.to_str().unwrap()])
        .args(sweep.map(|s| ["--sweep", s]).into_iter().flatten())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows: Value = serde_json::from_slice(&o.stdout).unwrap();
    rows.as_array()
        .unwrap()
        .iter()
        .filter(|r| !r["metrics"].is_null())
        .map(|r| (r["w_j"].as_f64().unwrap(), r["seed"].as_u64().unwrap(), r["metrics"].clone()))
        .collect()
}

pub fn job_field(status: &Value, key: &str) -> Vec<Value> {
    status["jobs"].as_array().unwrap().iter().map(|j| j[key].clone()).collect()
}

/// Sends `sig` to a child process.
pub fn signal(pid: libc::pid_t, sig: libc::c_int) {
    // SAFETY: kill(2) with a pid of our own child and a valid signal number.
    let rc = unsafe { libc::kill(pid, sig) };
    assert_eq!(rc, 0, "kill({pid}, {sig}) failed");
}

pub const CI_BUDGETS: [&str; 3] = ["3000", "1000", "1000"];

/// Runs `cmd` with its stdout on a fresh pseudo-terminal (stdin and stderr
/// as given), and returns all it wrote there, once it has exited.
pub fn in_a_terminal(cmd: &mut Command) -> Vec<u8> {
    use std::io::Read;
    use std::os::fd::{FromRawFd, OwnedFd};
    let (mut master, mut slave) = (-1, -1);
    // SAFETY: openpty writes two fresh descriptors, which are owned below.
    let rc =
        unsafe { libc::openpty(&mut master, &mut slave, std::ptr::null_mut(), std::ptr::null(), std::ptr::null()) };
    assert_eq!(rc, 0, "openpty: {}", std::io::Error::last_os_error());
    // SAFETY: both descriptors were just opened and nothing else owns them.
    let (mut master, slave) = unsafe { (std::fs::File::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
    let mut child = cmd.stdout(Stdio::from(slave)).spawn().unwrap();
    // `cmd` holds the parent's copy of the slave end until its stdout is
    // replaced; once it is, reads end (EIO on Linux) when the child exits.
    cmd.stdout(Stdio::null());
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match master.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => out.extend_from_slice(&buf[..n]),
        }
    }
    assert!(child.wait().unwrap().success(), "{cmd:?} failed");
    out
}

/// The pause points of the processes a test starts (the worker's
/// `test-hooks` feature, `worker::pause`): a process started with
/// [`Pauses::env`] holds each job at the steps named until the test
/// releases it. Pausing only waits: a paused job ends bit-identical.
pub struct Pauses {
    dir: PathBuf,
}

/// One job held at a pause point.
#[derive(Debug, Clone)]
pub struct Paused {
    /// The process holding it.
    pub pid: u32,
    /// The training step it is held after.
    pub step: u64,
    /// Its job, as `w_j=W seed=N`.
    pub job: String,
    /// The training episodes it had finished.
    pub episodes: u64,
    path: PathBuf,
}

impl Pauses {
    /// Pause files under `parent` (a test's temporary directory).
    pub fn new(parent: &Path) -> Self {
        let dir = parent.join("pauses");
        std::fs::create_dir_all(&dir).unwrap();
        Self { dir }
    }

    /// The environment that pauses a process's jobs `at` training steps:
    /// `"3000"`, `"1000,5000"`, or `"every"` (each progress report: every
    /// 1,000 steps and the last).
    pub fn env(&self, at: &str) -> Vec<(&'static str, String)> {
        vec![("MERGESWEEP_PAUSE_DIR", self.dir.to_str().unwrap().to_owned()), ("MERGESWEEP_PAUSE_AT", at.to_owned())]
    }

    /// The jobs held now, in the order they paused within each process.
    pub fn held(&self) -> Vec<Paused> {
        let mut held: Vec<(u64, Paused)> = std::fs::read_dir(&self.dir)
            .unwrap()
            .flatten()
            .filter_map(|e| {
                let path = e.path();
                let name = path.file_name()?.to_str()?.strip_suffix(".paused")?.to_owned();
                let (pid, seq) = name.split_once('-')?;
                // Gone between listing and reading: released meanwhile.
                let text = std::fs::read_to_string(&path).ok()?;
                let field = |key: &str| {
                    text.split_whitespace().find_map(|f| f.strip_prefix(key)?.strip_prefix('=')?.parse::<u64>().ok())
                };
                let job = text
                    .split_whitespace()
                    .filter(|f| f.starts_with("w_j=") || f.starts_with("seed="))
                    .collect::<Vec<_>>()
                    .join(" ");
                let (step, episodes) = (field("step")?, field("episodes")?);
                Some((seq.parse().ok()?, Paused { pid: pid.parse().ok()?, step, job, episodes, path }))
            })
            .collect();
        held.sort_by_key(|(seq, p)| (p.pid, *seq));
        held.into_iter().map(|(_, p)| p).collect()
    }

    /// Waits until at least `n` jobs are held, and returns them.
    pub fn wait(&self, what: &str, n: usize) -> Vec<Paused> {
        let mut held = Vec::new();
        wait_until(what, Duration::from_secs(300), || {
            held = self.held();
            held.len() >= n
        });
        held
    }

    /// Lets one held job go on.
    pub fn release(&self, p: &Paused) {
        let _ = std::fs::remove_file(&p.path);
    }

    /// Lets every held job go on, and every later pause pass at once.
    pub fn release_all(&self) {
        std::fs::write(self.dir.join("released"), "").unwrap();
        for p in self.held() {
            self.release(&p);
        }
    }

    /// Forgets the pauses of a process that was killed while holding them.
    pub fn forget(&self, pid: u32) {
        for p in self.held().into_iter().filter(|p| p.pid == pid) {
            self.release(&p);
        }
    }
}
