//! The coordinator under load: N simulated workers (default 1,000) in one
//! load-generator process, each on its own connection, heartbeat once a
//! second and lease and complete a tiny job a second, against a real
//! server on loopback with a real sled directory. As in `worker join`,
//! heartbeats keep their own schedule: a slow completion delays its
//! worker's next lease, not its heartbeats (before, each waited for the
//! completion ahead of it, was not timed meanwhile, and then went in a
//! burst with the missed ones). Reports RPC latency percentiles,
//! errors, and the rate of durable (flushed) sled transitions.
//!
//! The server is the real `coordinator serve` binary in its own process, as
//! deployed; `--in-process` runs it on the load generator's runtime instead.
//!
//! With `--uploads`, checkpoint traffic goes on meanwhile (see
//! `load_uploads.rs`): 20 of the workers upload 150 MB full-replay
//! checkpoints and 50 upload 10 MB incremental ones, each for the job it
//! leased, heartbeating meanwhile like the others.
//!
//! With `--dashboards=N`, N open dashboards refresh a stored 100-run
//! sweep's page every 2 s meanwhile (see `load_dashboards.rs`).
//!
//! `--checkpoint-mb-per-s=N` gives the coordinator that budget for
//! checkpoint bytes (`rpc::intake`) instead of its default.
//!
//! It also reports the CPU time the hypervisor stole meanwhile.
//!
//! Run: `cargo bench -p coordinator --bench load [-- WORKERS SECONDS] [--in-process] [--uploads] [--dashboards=N] [--checkpoint-mb-per-s=N]`.

mod load_dashboards;
mod load_uploads;

use std::sync::Arc;
use std::time::{Duration, Instant};

use coordinator::model::jobs::now_ms;
use coordinator::rpc::incoming::Limits;
use coordinator::rpc::intake;
use coordinator::rpc::server::{self, Options};
use coordinator::store::Store;
use coordinator::Scheduler;
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use tokio::sync::Mutex;

/// The coordinator under test.
enum Server {
    /// On this process's runtime (`--in-process`).
    InProcess(tokio::sync::oneshot::Sender<()>, tokio::task::JoinHandle<anyhow::Result<()>>),
    /// `coordinator serve` as its own process (the default).
    Process(std::process::Child),
}

#[derive(Default)]
struct Samples {
    heartbeat: Vec<u64>,
    lease: Vec<u64>,
    complete: Vec<u64>,
    /// The uploaders' heartbeats (also in `heartbeat`).
    uploader_heartbeat: Vec<u64>,
    errors: u64,
}

fn pct(v: &mut [u64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_unstable();
    let i = ((v.len() as f64 - 1.0) * p).round() as usize;
    v[i] as f64 / 1000.0
}

fn sweep_toml(jobs: usize) -> String {
    let w: Vec<String> = (0..jobs).map(|i| format!("{}", i as f64 * 1e-6)).collect();
    format!(
        "name = \"load\"\nw_j = [{}]\nseeds = 1\ntrain_steps = 1\ntest_steps = 1\ncheckpoint_every = 1\n",
        w.join(", ")
    )
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let full = std::env::args().any(|a| a == "--bench");
    let workers: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(if full { 1000 } else { 20 });
    let seconds: u64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(if full { 20 } else { 2 });

    let dir = std::env::temp_dir().join(format!("coordinator-load-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let sweep = sweep_toml(workers * seconds as usize + 100);
    let in_process = std::env::args().any(|a| a == "--in-process");
    // The coordinator's checkpoint budget, MB/s.
    let budget = std::env::args()
        .find_map(|a| a.strip_prefix("--checkpoint-mb-per-s=").and_then(|n| n.parse().ok()))
        .unwrap_or(intake::DEFAULT_MB_PER_S);
    let dashboards: usize =
        std::env::args().find_map(|a| a.strip_prefix("--dashboards=").and_then(|n| n.parse().ok())).unwrap_or(0);
    let watched_sweep = if dashboards > 0 { Some(load_dashboards::store(&dir)?) } else { None };
    let (url, server, jobs) = if in_process {
        let state = Arc::new(Scheduler::open(Store::open(&dir)?, 15_000, now_ms())?);
        let jobs = state.submit(&sweep)?.jobs;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let url = format!("http://{}", listener.local_addr()?);
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let opts = Options {
            token: None,
            heartbeat_ms: 1000,
            tls: None,
            limits: Limits::for_this_process(),
            checkpoint_mb_per_s: budget,
            background: coordinator::runtime::priority::Demotion::DEDICATED,
            hosts: coordinator::web::AllowedHosts::defaults(),
            min_free_mb: 0,
        };
        let task = tokio::spawn(server::run(listener, state, opts, async {
            let _ = stop_rx.await;
        }));
        (url, Server::InProcess(stop_tx, task), jobs)
    } else {
        // The real `coordinator serve` in its own process, as deployed.
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_coordinator"))
            .args(["serve", "--listen", "127.0.0.1:0", "--data"])
            .arg(&dir)
            .arg(format!("--checkpoint-mb-per-s={budget}"))
            .env("RUST_LOG", "warn")
            .stderr(std::process::Stdio::piped())
            .spawn()?;
        let stderr = child.stderr.take().ok_or_else(|| anyhow::anyhow!("no stderr"))?;
        let mut lines = std::io::BufRead::lines(std::io::BufReader::new(stderr));
        let addr = loop {
            match lines.next() {
                Some(line) => match line?.strip_prefix("listening on ") {
                    Some(a) => break a.to_owned(),
                    None => continue,
                },
                None => anyhow::bail!("coordinator exited before listening"),
            }
        };
        std::thread::spawn(move || lines.for_each(drop));
        let url = format!("http://{addr}");
        let mut c = CoordinatorClient::connect(url.clone()).await?;
        let jobs = c.submit_sweep(pb::SubmitRequest { sweep_toml: sweep, new_revision: false }).await?.into_inner().jobs
            as usize;
        (url, Server::Process(child), jobs)
    };

    let uploads = std::env::args().any(|a| a == "--uploads");
    let payload = uploads.then(load_uploads::payload);
    let samples = Arc::new(Mutex::new(Samples::default()));
    let stolen_before = stolen_s();
    let deadline = Instant::now() + Duration::from_secs(seconds);
    let metrics = serde_json::to_string(&sim_core::RunMetrics::default())?;
    let uploaded = Arc::new(Mutex::new(load_uploads::Uploaded::default()));
    let upload_rt = payload.as_ref().map(|_| load_uploads::runtime()).transpose()?;
    let watched = Arc::new(Mutex::new(load_dashboards::Watched::default()));
    let viewers = match &watched_sweep {
        Some(id) => {
            let addr = url.trim_start_matches("http://");
            load_dashboards::spawn(dashboards, addr, id, deadline, watched.clone())
        }
        None => Vec::new(),
    };
    // How late this process's own runtime wakes: a task asleep 1 ms at a
    // time, timing how much longer it took; the generator's share of the
    // latencies above.
    let late = tokio::spawn(async move {
        let mut late = Vec::new();
        while Instant::now() < deadline {
            let t = Instant::now();
            tokio::time::sleep(Duration::from_millis(1)).await;
            late.push(t.elapsed().saturating_sub(Duration::from_millis(1)).as_micros() as u64);
        }
        late
    });
    // Every worker's calls keep a phase of their own, spread evenly over
    // the second, from its first heartbeat a second after its connect.
    // (Timed from when its registration returned instead, the schedules
    // bunched wherever registrations came back together at the start, and
    // stayed bunched for the run: bursts of hundreds of calls at one phase
    // of each second, and idle CPUs between, which differed from run to run
    // and put heartbeat p99 anywhere from 2 to 10 ms at zero steal.)
    let spread = tokio::time::Instant::now();
    let mut tasks = Vec::new();
    for k in 0..workers {
        let (url, samples, metrics) = (url.clone(), samples.clone(), metrics.clone());
        // An uploader's runtime, bytes and tally.
        let upload = match (&upload_rt, &payload) {
            (Some(rt), Some(p)) => {
                load_uploads::uploader(k, workers).map(|u| (u, rt.handle().clone(), p.clone(), uploaded.clone()))
            }
            _ => None,
        };
        let uploader = upload.is_some();
        let phase = Duration::from_millis((k as u64 * 1000) / workers as u64);
        let first = spread + phase + Duration::from_secs(1);
        tasks.push(tokio::spawn(async move {
            let mut mine = Samples::default();
            // Spread connects over the first second.
            tokio::time::sleep_until(spread + phase).await;
            let channel = match tonic::transport::Endpoint::from_shared(url.clone()).map(|e| e.connect_lazy()) {
                Ok(c) => c,
                Err(e) => {
                    eprintln!("connect: {e}");
                    samples.lock().await.errors += 1;
                    return;
                }
            };
            let req = pb::RegisterRequest {
                protocol_version: proto::PROTOCOL_VERSION,
                hostname: format!("load{k}"),
                slots: 1,
            };
            let reg = match CoordinatorClient::new(channel.clone()).register(req).await {
                Ok(r) => r.into_inner(),
                Err(e) => {
                    eprintln!("register: {e}");
                    samples.lock().await.errors += 1;
                    return;
                }
            };
            // As a worker does: every later call carries the session key.
            let session = proto::auth::BearerToken::default().with_session(&reg.session_key);
            let Ok(session) = session else { return };
            let mut c = CoordinatorClient::with_interceptor(channel, session.clone());
            // As a worker does (`worker::join`): heartbeats on a schedule of
            // their own, reporting the lease held, whatever its job calls
            // are waiting for; so a slow completion delays no heartbeat.
            let held: Arc<std::sync::Mutex<Option<pb::JobRef>>> = Default::default();
            let beats = {
                let (mut c, held, worker_id) = (c.clone(), held.clone(), reg.worker_id.clone());
                tokio::spawn(async move {
                    let (mut times, mut errors) = (Vec::new(), 0u64);
                    let mut tick = tokio::time::interval_at(first, Duration::from_secs(1));
                    while Instant::now() < deadline {
                        tick.tick().await;
                        let job = held.lock().unwrap_or_else(|p| p.into_inner()).clone();
                        let leases = job.map(|j| pb::LeaseProgress { job: Some(j), ..Default::default() });
                        let t = Instant::now();
                        let req =
                            pb::HeartbeatRequest { worker_id: worker_id.clone(), leases: leases.into_iter().collect() };
                        let r = c.heartbeat(req).await;
                        times.push(t.elapsed().as_micros() as u64);
                        errors += u64::from(r.is_err());
                    }
                    (times, errors)
                })
            };
            // An uploader leases one job and uploads its checkpoints for
            // the rest of the run.
            if let Some((u, rt, payload, out)) = upload {
                tokio::time::sleep_until(first).await;
                let t = Instant::now();
                let r = c.lease(pb::LeaseRequest { worker_id: reg.worker_id.clone() }).await;
                mine.lease.push(t.elapsed().as_micros() as u64);
                match r.map(|r| r.into_inner().reply) {
                    Ok(Some(pb::lease_response::Reply::Job(pb::LeasedJob { job: Some(job), .. }))) => {
                        *held.lock().unwrap_or_else(|p| p.into_inner()) = Some(job.clone());
                        let up = load_uploads::upload_until(url, u, session, job, payload, deadline, out);
                        mine.errors += u64::from(rt.spawn(up).await.is_err());
                    }
                    _ => mine.errors += 1,
                }
            }
            // Its job loop: a tiny job a second, completed and the next
            // leased. A completion that takes longer than the period delays
            // the next round, rather than bunching the missed ones.
            let mut tick = tokio::time::interval_at(first, Duration::from_secs(1));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            while Instant::now() < deadline {
                tick.tick().await;
                let job = held.lock().unwrap_or_else(|p| p.into_inner()).take();
                if let Some(job) = job {
                    let t = Instant::now();
                    let req = pb::CompleteRequest {
                        job: Some(job),
                        metrics_json: metrics.clone(),
                        records_json: "[]".into(),
                        traces_json: "[]".into(),
                    };
                    let r = c.complete(req).await;
                    mine.complete.push(t.elapsed().as_micros() as u64);
                    mine.errors += u64::from(r.is_err());
                }
                let t = Instant::now();
                let r = c.lease(pb::LeaseRequest { worker_id: reg.worker_id.clone() }).await;
                mine.lease.push(t.elapsed().as_micros() as u64);
                match r.map(|r| r.into_inner().reply) {
                    Ok(Some(pb::lease_response::Reply::Job(j))) => {
                        *held.lock().unwrap_or_else(|p| p.into_inner()) = j.job;
                    }
                    Ok(_) => {}
                    Err(_) => mine.errors += 1,
                }
            }
            match beats.await {
                Ok((times, errors)) => {
                    mine.heartbeat = times;
                    mine.errors += errors;
                }
                Err(_) => mine.errors += 1,
            }
            let mut s = samples.lock().await;
            if uploader {
                s.uploader_heartbeat.extend_from_slice(&mine.heartbeat);
            }
            s.heartbeat.extend(mine.heartbeat);
            s.lease.extend(mine.lease);
            s.complete.extend(mine.complete);
            s.errors += mine.errors;
        }));
    }
    let start = Instant::now();
    for t in tasks {
        t.await?;
    }
    for v in viewers {
        v.await?;
    }
    if let Some(rt) = upload_rt {
        rt.shutdown_background();
    }
    let elapsed = start.elapsed().as_secs_f64();
    let stolen = stolen_before.zip(stolen_s()).map(|(a, b)| b - a);
    let mut late = late.await?;
    // The server's own view of the same calls, from its `/metrics`: what
    // it took from a request's arrival to its answer, apart from the load
    // generator's share of the CPU and of the wait.
    let served = served_p99(url.trim_start_matches("http://")).await?;
    let peak_mb = match server {
        Server::InProcess(stop, task) => {
            let _ = stop.send(());
            task.await??;
            None
        }
        Server::Process(mut child) => {
            let peak = peak_rss_mb(child.id());
            child.kill()?;
            child.wait()?;
            peak
        }
    };

    let mut s = Arc::try_unwrap(samples).map_err(|_| anyhow::anyhow!("samples still shared"))?.into_inner();
    let total = s.heartbeat.len() + s.lease.len() + s.complete.len();
    let mut all: Vec<u64> = s.heartbeat.iter().chain(&s.lease).chain(&s.complete).copied().collect();
    let durable = s.lease.len() + s.complete.len();
    println!("coordinator load: {workers} workers, {seconds} s, {jobs} jobs submitted, {total} RPCs in {elapsed:.1} s, {} errors", s.errors);
    for (name, v) in
        [("heartbeat", &mut s.heartbeat), ("lease", &mut s.lease), ("complete", &mut s.complete), ("all", &mut all)]
    {
        println!(
            "  {name:<9} n={:<6} p50 {:>7.2} ms  p99 {:>7.2} ms  max {:>7.2} ms",
            v.len(),
            pct(v, 0.5),
            pct(v, 0.99),
            pct(v, 1.0)
        );
    }
    let (hb, lease) = (served.get("Heartbeat"), served.get("Lease"));
    let ms = |v: Option<&f64>| v.map_or("-".to_owned(), |v| format!("{:.1} ms", v * 1000.0));
    println!("  served (the server's own histogram, p99 bucket bound): heartbeat {}, lease {}", ms(hb), ms(lease));
    println!(
        "  the generator's own wake-up lateness: p50 {:.2} ms, p99 {:.2} ms",
        pct(&mut late, 0.5),
        pct(&mut late, 0.99)
    );
    println!("  durable transitions (lease + complete, each flushed): {:.0}/s", durable as f64 / elapsed);
    if let Some(stolen) = stolen {
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        println!(
            "  CPU time the hypervisor gave other guests meanwhile (steal): {stolen:.1} s of {:.0} s on {cpus} CPUs",
            elapsed * cpus as f64
        );
    }
    if let Some(mb) = peak_mb {
        println!("  the coordinator's peak memory (VmHWM): {mb:.0} MB");
    }
    let mut u = uploaded.lock().await;
    if uploads {
        let mut b = std::mem::take(&mut s.uploader_heartbeat);
        println!(
            "  the {} uploaders' heartbeats (in those above too): n={} p50 {:.2} ms  p99 {:.2} ms  max {:.2} ms",
            (0..workers).filter_map(|k| load_uploads::uploader(k, workers)).count(),
            b.len(),
            pct(&mut b, 0.5),
            pct(&mut b, 0.99),
            pct(&mut b, 1.0)
        );
        println!(
            "  uploads: {} full (150 MB) p50 {:.0} ms, {} incremental (10 MB) p50 {:.0} ms finished; {:.0} MB/s sent (budget {budget} MB/s, 0 is none), {} errors",
            u.full.len(),
            pct(&mut u.full, 0.5),
            u.incremental.len(),
            pct(&mut u.incremental, 0.5),
            load_uploads::sent() as f64 / 1e6 / seconds as f64,
            u.errors
        );
    }
    let mut w = watched.lock().await;
    if dashboards > 0 {
        println!(
            "  dashboards: {dashboards} refreshing a 100-run sweep page ({} kB with its figures, {:.1} kB a fetch on average) every 2 s: {} fetches, p50 {:.1} ms, p99 {:.1} ms, {} errors",
            w.bytes / 1000,
            w.fetched as f64 / 1000.0 / w.fetches.len().max(1) as f64,
            w.fetches.len(),
            pct(&mut w.fetches, 0.5),
            pct(&mut w.fetches, 0.99),
            w.errors
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// The CPU time this machine's hypervisor has spent running others while
/// this guest had work (`steal` in `/proc/stat`), in seconds; `None` off
/// Linux. On the shared development VM it ranged from nothing to half of
/// a run's CPU time, and with it the latencies: runs are comparable only
/// at similar steal.
fn stolen_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let ticks: f64 = stat.lines().next()?.split_whitespace().nth(8)?.parse().ok()?;
    // SAFETY: sysconf reads a constant of the system.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    (hz > 0).then(|| ticks / hz as f64)
}

/// The most memory process `pid` has held (its `VmHWM`), in MB; `None`
/// where `/proc` does not say.
fn peak_rss_mb(pid: u32) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: f64 =
        status.lines().find_map(|l| l.strip_prefix("VmHWM:"))?.trim().strip_suffix("kB")?.trim().parse().ok()?;
    Some(kb * 1024.0 / 1e6)
}

/// Each gRPC method's p99 as the server timed it: the upper bound of the
/// histogram bucket (`mergesweep_request_seconds`) that holds it, by the
/// method's short name.
async fn served_p99(addr: &str) -> anyhow::Result<std::collections::BTreeMap<String, f64>> {
    let mut conn = tokio::io::BufReader::new(tokio::net::TcpStream::connect(addr).await?);
    let (code, body) = load_dashboards::fetch(&mut conn, "/metrics", None).await?;
    anyhow::ensure!(code == 200, "/metrics answered {code}");
    // (method, code) -> [(le, cumulative count)]
    let mut buckets: std::collections::BTreeMap<String, Vec<(f64, f64)>> = Default::default();
    for line in String::from_utf8_lossy(&body).lines() {
        let Some(rest) = line.strip_prefix("mergesweep_request_seconds_bucket{") else { continue };
        let Some((labels, count)) = rest.split_once("} ") else { continue };
        let label = |k: &str| labels.split(',').find_map(|l| l.strip_prefix(k)).map(|v| v.trim_matches('"').to_owned());
        let (Some(method), Some(le), Some("0")) = (label("method="), label("le="), label("code=").as_deref()) else {
            continue;
        };
        let method = method.rsplit_once('/').map_or(method.clone(), |(_, short)| short.to_owned());
        let le = if le == "+Inf" { f64::INFINITY } else { le.parse()? };
        buckets.entry(method).or_default().push((le, count.trim().parse()?));
    }
    Ok(buckets
        .into_iter()
        .filter_map(|(method, b)| {
            let total = b.iter().map(|x| x.1).fold(0.0, f64::max);
            b.iter().find(|(_, c)| *c >= 0.99 * total).map(|(le, _)| (method, *le))
        })
        .collect())
}
