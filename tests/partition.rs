//! Network partitions between real hosts: the coordinator and each worker
//! in a Linux network namespace of its own, joined by veth pairs with
//! addresses only inside them, made and torn down by the test. A link is
//! cut with `ip link set ... down` on the coordinator's end, or its
//! packets dropped by an nftables rule in the worker's namespace with the
//! link up (a black hole, as a firewall or a dead switch makes), so the
//! worker sees silence, not refusals.
//!
//! Without the rights to make namespaces (not root) the tests skip, saying
//! so; under `CI=true` they must run.

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

use serde_json::Value;

use crate::util::{
    announced, committed_checkpoint, exited_ok, reference, tmp, under_ci, wait_until, worker_bin, Pauses, COORDINATOR,
};

fn ip(args: &[&str]) -> Output {
    Command::new("ip").args(args).output().expect("the ip command (iproute2)")
}

fn ip_ok(args: &[&str]) {
    let o = ip(args);
    assert!(o.status.success(), "ip {args:?}: {}", String::from_utf8_lossy(&o.stderr));
}

/// A coordinator host and worker hosts, each worker joined to the
/// coordinator by its own veth pair on subnet 10.213.<n>.0/24.
struct Hosts {
    coordinator: String,
    workers: Vec<String>,
}

impl Hosts {
    /// `None` (after saying why) where namespaces cannot be made here.
    fn new(tag: &str, workers: usize) -> Option<Self> {
        let base = format!("ms{}{tag}", std::process::id() % 100_000);
        let coordinator = format!("{base}c");
        let made = ip(&["netns", "add", &coordinator]);
        if !made.status.success() {
            let why = String::from_utf8_lossy(&made.stderr).trim().to_owned();
            assert!(!under_ci(), "CI=true must be able to make namespaces: {why}");
            eprintln!("skipping the partition test: cannot make network namespaces here ({why})");
            return None;
        }
        let hosts = Self { coordinator, workers: (1..=workers).map(|n| format!("{base}w{n}")).collect() };
        ip_ok(&["-n", &hosts.coordinator, "link", "set", "lo", "up"]);
        for (n, w) in hosts.workers.iter().enumerate() {
            let n = n + 1;
            ip_ok(&["netns", "add", w]);
            ip_ok(&["-n", w, "link", "set", "lo", "up"]);
            let (here, there) = (format!("{base}c{n}"), format!("{base}v{n}"));
            ip_ok(&[
                "link",
                "add",
                &here,
                "netns",
                &hosts.coordinator,
                "type",
                "veth",
                "peer",
                "name",
                &there,
                "netns",
                w,
            ]);
            ip_ok(&["-n", &hosts.coordinator, "addr", "add", &format!("10.213.{n}.1/24"), "dev", &here]);
            ip_ok(&["-n", w, "addr", "add", &format!("10.213.{n}.2/24"), "dev", &there]);
            ip_ok(&["-n", &hosts.coordinator, "link", "set", &here, "up"]);
            ip_ok(&["-n", w, "link", "set", &there, "up"]);
        }
        Some(hosts)
    }

    /// The coordinator's end of worker `n`'s link (1-based).
    fn link(&self, n: usize) -> String {
        format!("{}c{n}", self.coordinator.trim_end_matches('c'))
    }

    /// Drops (`true`) every packet between worker `n` and the coordinator,
    /// its link up, or lets them pass again.
    fn black_hole(&self, n: usize, on: bool) {
        let worker = &self.workers[n - 1];
        let nft = |rules: &str| {
            let o = Command::new("ip")
                .args(["netns", "exec", worker, "nft", "-f", "-"])
                .stdin(Stdio::piped())
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .and_then(|mut c| {
                    use std::io::Write;
                    c.stdin.take().unwrap().write_all(rules.as_bytes())?;
                    c.wait_with_output()
                })
                .expect("the nft command (nftables)");
            assert!(o.status.success(), "nft: {}", String::from_utf8_lossy(&o.stderr));
        };
        let peer = format!("10.213.{n}.1");
        if on {
            nft(&format!(
                "table inet hole {{\n\
                 chain drop_in {{ type filter hook input priority 0; ip saddr {peer} drop; }}\n\
                 chain drop_out {{ type filter hook output priority 0; ip daddr {peer} drop; }}\n}}\n"
            ));
        } else {
            nft("delete table inet hole\n");
        }
    }

    /// Cuts (`false`) or restores worker `n`'s link.
    fn set_link(&self, n: usize, up: bool) {
        ip_ok(&["-n", &self.coordinator, "link", "set", &self.link(n), if up { "up" } else { "down" }]);
    }

    fn exec(&self, host: &str, program: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", host]).arg(program);
        c
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in self.workers.iter().chain([&self.coordinator]) {
            let _ = ip(&["netns", "del", ns]);
        }
    }
}

/// `coordinator serve` on the coordinator host, on every address.
struct Serve {
    child: Child,
    port: u16,
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(hosts: &Hosts, data: &Path) -> Serve {
    let mut child = hosts
        .exec(&hosts.coordinator, Path::new(COORDINATOR))
        .args(["serve", "--listen", "0.0.0.0:0", "--insecure", "--lease-ttl", "3s", "--data", data.to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let addr = announced(child.stderr.take().unwrap(), "listening on ");
    Serve { child, port: addr.rsplit(':').next().unwrap().parse().unwrap() }
}

/// A client subcommand, run on the coordinator host over its loopback.
fn cli(hosts: &Hosts, s: &Serve, args: &[&str]) -> Output {
    let url = format!("http://127.0.0.1:{}", s.port);
    hosts.exec(&hosts.coordinator, Path::new(COORDINATOR)).args(args).args(["--coordinator", &url]).output().unwrap()
}

/// `run`'s page, fetched on the coordinator host over its loopback.
fn run_page(hosts: &Hosts, s: &Serve, run: &str) -> String {
    let url = format!("http://127.0.0.1:{}/runs/{run}", s.port);
    let script = format!("import urllib.request; print(urllib.request.urlopen({url:?}).read().decode())");
    let o = hosts.exec(&hosts.coordinator, Path::new("python3")).args(["-c", &script]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn status(hosts: &Hosts, s: &Serve) -> Value {
    let o = cli(hosts, s, &["status", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// `worker join` on worker host `n`, reaching the coordinator over its
/// link, with `env` added (a [`Pauses::env`]).
fn join(hosts: &Hosts, s: &Serve, n: usize, dir: &Path, env: &[(&str, String)]) -> Child {
    let url = format!("http://10.213.{n}.1:{}", s.port);
    hosts
        .exec(&hosts.workers[n - 1], &worker_bin())
        .args(["join", "--coordinator", &url, "--work-dir", dir.join(format!("w{n}")).to_str().unwrap()])
        .envs(env.iter().map(|(k, v)| (k, v)))
        .env("RAYON_NUM_THREADS", "1")
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join(format!("w{n}.log"))).unwrap())
        .spawn()
        .unwrap()
}

fn jobs(s: &Value) -> Vec<Value> {
    s["jobs"].as_array().unwrap().clone()
}

/// Every stored result equals a fault-free `worker train`, and the event
/// log shows exactly one completion per job.
fn assert_results_exact_and_counted_once(data: &Path, budgets: [&str; 3], n: usize) {
    let o = Command::new(COORDINATOR).args(["export", "--format", "json", "--data", data.to_str().unwrap()]).output();
    let rows: Value = serde_json::from_slice(&o.unwrap().stdout).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.iter().filter(|r| !r["metrics"].is_null()).count(), n, "one result per job");
    std::thread::scope(|scope| {
        for r in rows {
            scope.spawn(move || {
                let (w_j, seed) = (r["w_j"].as_f64().unwrap().to_string(), r["seed"].as_u64().unwrap().to_string());
                assert_eq!(r["metrics"], reference(&w_j, &seed, budgets), "w_j {w_j} seed {seed}");
            });
        }
    });
    let events = Command::new(COORDINATOR).args(["events", "--data", data.to_str().unwrap()]).output().unwrap();
    let events = String::from_utf8_lossy(&events.stdout);
    for r in rows {
        let id = r["job_id"].as_str().unwrap();
        let done = events.lines().filter(|l| l.contains(&format!(" job {id} ")) && l.ends_with(" succeeded")).count();
        assert_eq!(done, 1, "job {id} completed {done} times:\n{events}");
    }
}

/// The one job of the first test: eight checkpoints.
const LONG: [&str; 3] = ["16000", "1000", "2000"];
/// The four jobs of the second: four checkpoints each.
const FOUR: [&str; 3] = ["8000", "1000", "2000"];

/// A sweep file of `name` over `w_j` and `seeds` at `budgets`.
fn sweep_file(name: &str, grid: &str, budgets: [&str; 3]) -> String {
    let [train, test, every] = budgets;
    format!("name = \"{name}\"\n{grid}\ntrain_steps = {train}\ntest_steps = {test}\ncheckpoint_every = {every}\n")
}

/// A training step past the first checkpoint of `budgets` and short of
/// the end: where a test holds a job it cuts off.
fn mid_training(budgets: [&str; 3]) -> String {
    let (train, every): (u64, u64) = (budgets[0].parse().unwrap(), budgets[2].parse().unwrap());
    (every + (train - every) / 8).to_string()
}

/// How a test cuts a worker off.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Cut {
    /// Its link down.
    Link,
    /// Its packets dropped, its link up.
    BlackHole,
}

impl Cut {
    fn apply(self, hosts: &Hosts, n: usize, cut: bool) {
        match self {
            Cut::Link => hosts.set_link(n, !cut),
            Cut::BlackHole => hosts.black_hole(n, cut),
        }
    }
}

#[test]
fn a_worker_cut_off_past_its_lease_is_fenced_and_its_job_resumes_elsewhere_bit_identically() {
    cut_off_worker("p", Cut::Link);
}

/// Without HTTP/2 pings of its own, a worker whose packets vanish would
/// learn of it only when TCP gives up, some 15 minutes on: here its
/// heartbeats fail within the pings' ten seconds, while the link is up.
#[test]
fn a_black_holed_worker_finds_its_connection_dead_by_its_pings_and_its_job_resumes_elsewhere() {
    cut_off_worker("h", Cut::BlackHole);
}

fn cut_off_worker(tag: &str, how: Cut) {
    let Some(hosts) = Hosts::new(tag, 2) else { return };
    let tmp_dir = tmp(&format!("partition-worker-{tag}"));
    let dir = tmp_dir.path();
    let s = serve(&hosts, &dir.join("data"));
    let sweep = dir.join("long.toml");
    std::fs::write(&sweep, sweep_file("long", "w_j = [0.00075]\nseeds = [3]", LONG)).unwrap();
    assert!(cli(&hosts, &s, &["submit", sweep.to_str().unwrap()]).status.success());
    let step = |v: &Value| jobs(v)[0]["step"].as_u64().unwrap();
    let attempt = |v: &Value| jobs(v)[0]["attempt"].as_u64().unwrap();

    // Worker 1 is held mid-training when its link goes, and worker 2 once
    // it has resumed the job, until worker 1 has come back and been refused.
    let pauses = Pauses::new(dir);
    let mut a = join(&hosts, &s, 1, dir, &pauses.env(&mid_training(LONG)));
    let held = pauses.wait("worker 1's job held mid-training", 1);
    wait_until("a checkpoint's worth of progress", Duration::from_secs(300), || {
        step(&status(&hosts, &s)) >= held[0].step / 1000 * 1000
    });
    // Stored at the coordinator before the link goes, for worker 2 to resume.
    let run = jobs(&status(&hosts, &s))[0]["job_id"].as_str().unwrap().to_owned();
    let every: u64 = LONG[2].parse().unwrap();
    wait_until("a checkpoint stored", Duration::from_secs(300), || {
        committed_checkpoint(&run_page(&hosts, &s, &run)) >= Some(every)
    });
    how.apply(&hosts, 1, true);
    if how == Cut::BlackHole {
        let w1 = || std::fs::read_to_string(dir.join("w1.log")).unwrap();
        let before = w1().matches("heartbeat failed").count();
        wait_until("worker 1 to find its connection dead", Duration::from_secs(25), || {
            w1().matches("heartbeat failed").count() > before
        });
    }
    // Past the 3 s lease: the coordinator requeues the job, attempt 2.
    wait_until("the lease to expire", Duration::from_secs(60), || {
        let st = status(&hosts, &s);
        jobs(&st)[0]["state"] == "queued" && attempt(&st) == 1 || attempt(&st) >= 2
    });
    let mut b = join(&hosts, &s, 2, dir, &pauses.env("every"));
    wait_until("worker 2 to take attempt 2", Duration::from_secs(60), || attempt(&status(&hosts, &s)) >= 2);
    // Worker 1 comes back while worker 2 runs the job: its heartbeats and
    // uploads for attempt 1 are refused, and it stops.
    how.apply(&hosts, 1, false);
    let refused = |log: &str| log.contains("lease revoked") || log.contains("refused");
    wait_until("worker 1's attempt refused", Duration::from_secs(120), || {
        refused(&std::fs::read_to_string(dir.join("w1.log")).unwrap())
    });
    pauses.release_all();
    exited_ok(&mut b, Duration::from_secs(300));
    exited_ok(&mut a, Duration::from_secs(120));
    let st = status(&hosts, &s);
    assert_eq!(jobs(&st)[0]["state"], "succeeded", "{st}");
    let log1 = std::fs::read_to_string(dir.join("w1.log")).unwrap();
    assert!(
        log1.contains("lease revoked") || log1.contains("refused"),
        "worker 1's late reports were refused:\n{log1}"
    );
    let log2 = std::fs::read_to_string(dir.join("w2.log")).unwrap();
    assert!(log2.contains("resuming from the coordinator's checkpoint"), "{log2}");
    drop(s);
    assert_results_exact_and_counted_once(&dir.join("data"), LONG, 1);
}

#[test]
fn a_coordinator_cut_off_from_every_worker_for_a_while_finishes_every_job_once() {
    let Some(hosts) = Hosts::new("q", 2) else { return };
    let tmp_dir = tmp("partition-all");
    let dir = tmp_dir.path();
    let s = serve(&hosts, &dir.join("data"));
    let sweep = dir.join("four.toml");
    std::fs::write(&sweep, sweep_file("four", "w_j = [0.0, 0.015]\nseeds = [1, 2]", FOUR)).unwrap();
    assert!(cli(&hosts, &s, &["submit", sweep.to_str().unwrap()]).status.success());
    // Both held past a checkpoint when the links go.
    let pauses = Pauses::new(dir);
    let mut a = join(&hosts, &s, 1, dir, &pauses.env(&mid_training(FOUR)));
    let mut b = join(&hosts, &s, 2, dir, &pauses.env(&mid_training(FOUR)));
    pauses.wait("both workers' jobs held past a checkpoint", 2);
    hosts.set_link(1, false);
    hosts.set_link(2, false);
    // Every lease expires while nobody can reach the coordinator.
    wait_until("every lease to expire", Duration::from_secs(60), || {
        jobs(&status(&hosts, &s)).iter().all(|j| j["state"] != "leased")
    });
    hosts.set_link(1, true);
    hosts.set_link(2, true);
    pauses.release_all();
    exited_ok(&mut a, Duration::from_secs(300));
    exited_ok(&mut b, Duration::from_secs(300));
    let st = status(&hosts, &s);
    assert_eq!(st["counts"]["succeeded"], 4, "{st}");
    drop(s);
    assert_results_exact_and_counted_once(&dir.join("data"), FOUR, 4);
}
