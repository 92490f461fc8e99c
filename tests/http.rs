//! The HTTP API on the coordinator's gRPC listener: `/healthz` without a
//! token, every `/api/v1/` route behind it, and the bytes the CLI prints
//! for the same question; a running job's live curve and its attempts, from
//! a real worker. Requests are plain HTTP/1.1 over a TCP socket.

use std::net::TcpStream;
use std::time::Duration;

use coordinator::fixture::{self, Fixture};
use coordinator::sched::live::{EpisodeEnd, LiveCurve};
use serde_json::Value;

use crate::util::{exited_ok, get_with, join_with, tmp, wait_until, Coordinator, Pauses};

/// `GET path` with an optional bearer token: the status code and body.
fn get(port: u16, path: &str, token: Option<&str>) -> (u16, String) {
    let auth = token.map(|t| format!("Authorization: Bearer {t}\r\n")).unwrap_or_default();
    let (code, _, body) = get_with(port, path, &auth);
    (code, body)
}

/// Writes a 2 x 2 sweep into `data`, three runs finished (20 records
/// each) and the last queued; its id.
fn small_sweep(data: &std::path::Path) -> String {
    let fx = Fixture {
        grid: vec![0.0, 0.015],
        seeds: 2,
        records: 20,
        trace_rows: 10,
        pending: 1,
        diverged: 0,
        history: Default::default(),
    };
    fixture::write(data, &fx).unwrap().0
}

#[test]
fn the_api_serves_the_clis_bytes_behind_the_token_and_health_without_it() {
    let tmp_dir = tmp("http");
    let dir = tmp_dir.path();
    let id = small_sweep(&dir.join("data"));
    std::fs::write(dir.join("token"), "s3cret\n").unwrap();
    let token_file = dir.join("token");
    let t = ["--token-file", token_file.to_str().unwrap()];
    let c = Coordinator::start(&dir.join("data"), 0, &t);
    let cli = |args: &[&str]| {
        let o = c.cli(&[args, &t].concat());
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };

    assert_eq!(get(c.port, "/healthz", None), (200, "ok\n".into()));
    let (code, body) = get(c.port, "/api/v1/sweeps", None);
    assert_eq!(code, 401, "{body}");
    assert!(body.contains("missing bearer token"), "{body}");
    assert_eq!(get(c.port, "/api/v1/sweeps", Some("guess")).0, 401);

    let ok = |path: &str| {
        let (code, body) = get(c.port, path, Some("s3cret"));
        assert_eq!(code, 200, "{path}: {body}");
        body
    };
    let sweeps: Value = serde_json::from_str(&ok("/api/v1/sweeps")).unwrap();
    assert_eq!(sweeps[0]["sweep_id"], id.as_str());
    let status: Value = serde_json::from_str(&ok(&format!("/api/v1/sweeps/{id}"))).unwrap();
    assert_eq!((status["counts"]["succeeded"].as_u64(), status["counts"]["queued"].as_u64()), (Some(3), Some(1)));
    // The same bytes as the CLI's, byte for byte.
    assert_eq!(ok(&format!("/api/v1/sweeps/{id}/pareto")), cli(&["pareto", "--format", "json"]));
    assert_eq!(ok(&format!("/api/v1/sweeps/{id}/export.csv")), cli(&["export", "--format", "csv"]));
    assert_eq!(ok(&format!("/api/v1/sweeps/{id}/export.json")), cli(&["export", "--format", "json"]));
    let runs: Value = serde_json::from_str(&ok(&format!("/api/v1/sweeps/{id}/runs"))).unwrap();
    let jobs: Value = serde_json::from_str(&cli(&["jobs", "--json"])).unwrap();
    assert_eq!(runs.as_array().map(Vec::len), Some(4));
    assert_eq!(runs[0]["job_id"], jobs[0]["job_id"]);

    // Each sweep's counts and progress; the event log in pages, with
    // times, the lines `events` prints over gRPC.
    assert_eq!((sweeps[0]["counts"]["succeeded"].as_u64(), sweeps[0]["steps"].as_u64().is_some()), (Some(3), true));
    let mut texts = vec![];
    let mut since = String::new();
    loop {
        let page: Value = serde_json::from_str(&ok(&format!("/api/v1/events?limit=1{since}"))).unwrap();
        let list = page["events"].as_array().unwrap();
        assert!(list.len() <= 1, "{page}");
        for e in list {
            let time = e["time"].as_str().unwrap();
            assert!(time.len() == 20 && time.ends_with('Z') && time.as_bytes()[10] == b'T', "{e}");
            texts.push(format!("{time} {}", e["text"].as_str().unwrap()));
        }
        match page["next"].as_u64() {
            Some(n) => since = format!("&since={n}"),
            None => break,
        }
    }
    assert!(texts.len() >= 2 && texts.iter().any(|t| t.ends_with(" coordinator started")), "{texts:?}");
    let printed = cli(&["events"]);
    assert_eq!(printed.lines().collect::<Vec<_>>(), texts.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(get(c.port, "/api/v1/events?limit=0", Some("s3cret")).0, 400);
    assert_eq!(get(c.port, "/api/v1/events?limit=1001", Some("s3cret")).0, 400);

    // A run's training records and traces, as data.
    // A finished run and the pending one, found by state.
    let with = |state: &str| {
        let found = jobs.as_array().unwrap().iter().find(|j| j["state"] == state).unwrap();
        found["job_id"].as_str().unwrap().to_owned()
    };
    let run = with("succeeded");
    let csv = ok(&format!("/api/v1/runs/{run}/records.csv"));
    assert_eq!(csv.lines().next(), Some("end_step,episode_return,length,outcome"));
    assert_eq!(csv.lines().count(), 1 + 20, "the fixture's 20 records");
    let records: Value = serde_json::from_str(&ok(&format!("/api/v1/runs/{run}/records.json"))).unwrap();
    assert_eq!(records.as_array().map(Vec::len), Some(20));
    assert_eq!(csv.lines().nth(1).unwrap().split(',').next().unwrap(), records[0]["end_step"].to_string());
    let traces: Value = serde_json::from_str(&ok(&format!("/api/v1/runs/{run}/traces.json"))).unwrap();
    assert!(!traces.as_array().unwrap().is_empty(), "{traces}");
    let pending = format!("/api/v1/runs/{}/records.csv", with("queued"));
    assert_eq!(get(c.port, &pending, Some("s3cret")).0, 404, "a pending run has no records yet");

    let (code, body) = get(c.port, "/api/v1/sweeps/abcdef123456/runs", Some("s3cret"));
    assert_eq!(code, 404, "{body}");
    assert!(body.contains("unknown sweep"), "{body}");
    let (code, body) = get(c.port, "/api/v1/sweeps/..%2Fetc/pareto", Some("s3cret"));
    assert_eq!(code, 400, "{body}");
    assert_eq!(get(c.port, "/api/v1/nothing", Some("s3cret")).0, 404);

    // Prometheus: behind the token, runs by state from the scheduler, and
    // the requests above by method and code, unknown paths as `other`.
    assert_eq!(get(c.port, "/metrics", None).0, 401);
    let m = ok("/metrics");
    let line = |prefix: &str| m.lines().find(|l| l.starts_with(prefix)).map(str::to_owned);
    assert_eq!(
        line(&format!("mergesweep_runs{{sweep=\"{id}\",state=\"succeeded\"}}")).as_deref(),
        Some(&*format!("mergesweep_runs{{sweep=\"{id}\",state=\"succeeded\"}} 3"))
    );
    assert!(line("mergesweep_leases ").is_some() && line("mergesweep_workers_alive ").is_some(), "{m}");
    // Per sweep, and nothing of it runs now.
    let pace = line(&format!("mergesweep_sweep_steps_per_second{{sweep=\"{id}\"}} ")).unwrap_or_default();
    assert_eq!(pace.rsplit(' ').next().and_then(|v| v.parse::<f64>().ok()), Some(0.0), "{m}");
    let bytes: u64 = line("mergesweep_store_bytes ").unwrap().rsplit(' ').next().unwrap().parse().unwrap();
    assert!(bytes > 0, "the store takes room on disk: {m}");
    // Only reads so far, so no fsync yet, but the histogram is there.
    let fsyncs = line("mergesweep_store_fsync_seconds_count ").unwrap();
    assert!(fsyncs.rsplit(' ').next().unwrap().parse::<u64>().is_ok(), "{m}");
    let count = |labels: &str| line(&format!("mergesweep_request_seconds_count{{{labels}}}"));
    assert!(count("method=\"/api/v1/sweeps\",code=\"401\"").is_some_and(|l| l.ends_with(" 2")), "{m}");
    assert!(count("method=\"/mergesweep.v1.Coordinator/Results\",code=\"0\"").is_some(), "{m}");
    assert!(count("method=\"other\",code=\"404\"").is_some(), "{m}");
    assert!(!m.contains("/api/v1/nothing"), "an unknown path is no label");

    // Every HTTP answer says `nosniff`, the refusals and the JSON 404 too;
    // over plain HTTP, no HSTS.
    let bearer = "Authorization: Bearer s3cret\r\n";
    for (path, auth, code) in [
        ("/healthz", "", 200),
        ("/metrics", bearer, 200),
        ("/metrics", "", 401),
        ("/api/v1/sweeps", bearer, 200),
        ("/api/v1/nothing", bearer, 404),
        ("/nothing", "", 404),
    ] {
        let (got, head, _) = get_with(c.port, path, auth);
        assert_eq!(got, code, "{path}: {head}");
        let head = head.to_ascii_lowercase();
        assert!(head.contains("\r\nx-content-type-options: nosniff"), "{path}: {head}");
        assert!(!head.contains("strict-transport-security"), "{path}: {head}");
    }
}

#[test]
fn a_live_refresh_that_shows_the_current_figures_is_sent_none() {
    let tmp_dir = tmp("figures");
    let dir = tmp_dir.path();
    let id = small_sweep(&dir.join("data"));
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    let page = format!("/sweeps/{id}");
    let (code, head, full) = get_with(c.port, &page, "");
    assert_eq!(code, 200, "{full}");
    let head = head.to_ascii_lowercase();
    assert!(head.contains("vary: x-mergesweep-figures") && head.contains("cache-control: no-store"), "{head}");
    let tag = full.split(r#"<div id="figures" data-tag=""#).nth(1).and_then(|t| t.split('"').next()).unwrap();
    assert_eq!(tag.len(), 16, "{tag}");
    assert!(full.contains("Pareto front") && full.contains("<circle class=\"iqm"), "{full}");

    // What `live.js` asks while it shows them: the run table, no figures.
    let (code, _, kept) = get_with(c.port, &page, &format!("X-Mergesweep-Figures: {tag}\r\n"));
    assert_eq!(code, 200);
    assert!(kept.contains(&format!(r#"<div id="figures" data-tag="{tag}" data-keep="1"></div>"#)), "{kept}");
    assert!(!kept.contains("Pareto front") && !kept.contains("class=\"panels\""), "{kept}");
    assert_eq!(kept.matches("<tr").count(), full.matches("<tr").count(), "the whole run table");
    assert!(kept.len() * 2 < full.len(), "{} against {} bytes", kept.len(), full.len());

    // Figures of other states, or a header that is no tag: all of it.
    for other in ["0123456789abcdef", "", &"f".repeat(100)] {
        let (_, _, body) = get_with(c.port, &page, &format!("X-Mergesweep-Figures: {other}\r\n"));
        assert!(body.contains("Pareto front") && !body.contains("data-keep"), "{other:?}");
    }
    // The same states give the same tag in a new process.
    drop(c);
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    let (_, _, again) = get_with(c.port, &page, "");
    assert!(again.contains(&format!(r#"data-tag="{tag}""#)), "{again}");
}

#[test]
fn a_running_job_draws_a_live_curve_and_every_attempt_is_data() {
    let tmp_dir = tmp("http-live");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &["--lease-ttl", "3s"]);
    let text =
        "name = \"live\"\nw_j = [0.0]\nseeds = 1\ntrain_steps = 8000\ntest_steps = 1000\ncheckpoint_every = 2000\n";
    let (_, runs) = c.submit(&dir.join("sweep.toml"), text);
    let run = runs[0].clone();
    let curve_path = format!("/api/v1/runs/{run}/curve.json");
    assert_eq!(get(c.port, &curve_path, None).0, 404, "queued: no curve yet");
    // Held at step 2000 while the test reads what a watcher sees.
    let pauses = Pauses::new(dir);
    let mut worker = join_with(&c.url, &dir.join("work"), &dir.join("worker.log"), &pauses.env("2000"));
    pauses.wait("the job held mid-training", 1);

    // While it trains: points in step order, each the mean of its episodes.
    let mut curve = Value::Null;
    wait_until("a live curve", Duration::from_secs(120), || {
        let (code, body) = get(c.port, &curve_path, None);
        curve = serde_json::from_str(&body).unwrap_or(Value::Null);
        code == 200 && curve["episodes"].as_u64() >= Some(3)
    });
    let points = curve["points"].as_array().unwrap();
    let steps: Vec<u64> = points.iter().map(|p| p["end_step"].as_u64().unwrap()).collect();
    assert!(steps.windows(2).all(|w| w[0] < w[1]) && *steps.last().unwrap() <= 8000, "{curve}");
    assert_eq!(
        points.iter().map(|p| p["episodes"].as_u64().unwrap()).sum::<u64>(),
        curve["episodes"].as_u64().unwrap()
    );
    assert!(curve["recent_return"].as_f64().is_some_and(f64::is_finite), "{curve}");
    let (code, page) = get(c.port, &format!("/runs/{run}"), None);
    assert_eq!(code, 200);
    assert!(page.contains("live, from heartbeats") || page.contains("moving average over"), "{page}");
    let (_, attempts) = get(c.port, &format!("/api/v1/runs/{run}/attempts.json"), None);
    let attempts: Value = serde_json::from_str(&attempts).unwrap();
    assert_eq!(attempts[0]["attempt"], 1);
    assert!(attempts[0]["ended"].is_null() || attempts[0]["ended"]["how"] == "Succeeded", "{attempts}");

    // Finished: the stored records take over, and the attempt has its end.
    pauses.release_all();
    exited_ok(&mut worker, Duration::from_secs(300));
    assert_eq!(get(c.port, &curve_path, None).0, 404);
    let (_, attempts) = get(c.port, &format!("/api/v1/runs/{run}/attempts.json"), None);
    let attempts: Value = serde_json::from_str(&attempts).unwrap();
    assert_eq!(attempts.as_array().map(Vec::len), Some(1), "{attempts}");
    assert_eq!(attempts[0]["ended"]["how"], "Succeeded");
    let (start, end) = (attempts[0]["started"].as_u64().unwrap(), attempts[0]["ended"]["at"].as_u64().unwrap());
    assert!(start < end, "{attempts}");
    let (_, page) = get(c.port, &format!("/runs/{run}"), None);
    assert!(page.contains("<th>Why it ended</th>") && page.contains(">succeeded</td>"), "{page}");
}

/// A script that reads the announced address and closes its end of the
/// pipe must not stop the server: every later write to stderr fails, and
/// `serve` keeps answering. Here stderr is a pipe closed from the start,
/// so each write fails (with `eprintln!`, the first panicked).
#[test]
fn serve_keeps_serving_when_nobody_reads_its_stderr() {
    let tmp_dir = tmp("stderr");
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let child = std::process::Command::new(crate::util::COORDINATOR)
        .args(["serve", "--listen", &format!("127.0.0.1:{port}"), "--data"])
        .arg(tmp_dir.path().join("data"))
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::null())
        .stderr(writer)
        .spawn()
        .unwrap();
    // Killed however the test ends.
    struct Killed(std::process::Child);
    impl Drop for Killed {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut child = Killed(child);
    let healthy = || TcpStream::connect(("127.0.0.1", port)).is_ok() && get(port, "/healthz", None).0 == 200;
    wait_until("serve to answer /healthz", Duration::from_secs(30), || {
        assert!(child.0.try_wait().unwrap().is_none(), "serve exited: {:?}", child.0.try_wait());
        healthy()
    });
    assert_eq!(get(port, "/api/v1/sweeps", None), (200, "[]\n".into()));
    assert!(child.0.try_wait().unwrap().is_none(), "serve exited after answering");
}

/// The live curve holds every training episode, however many finish
/// between two heartbeats (hundreds here, in one 10 s heartbeat period):
/// at the end of training it is, point for point, the curve of the
/// records the result stores.
#[test]
fn the_live_curve_is_the_stored_curve_episode_for_episode() {
    let tmp_dir = tmp("http-curve");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    let text =
        "name = \"curve\"\nw_j = [0.0]\nseeds = 1\ntrain_steps = 30000\ntest_steps = 1000\ncheckpoint_every = 10000\n";
    let (_, runs) = c.submit(&dir.join("sweep.toml"), text);
    let run = runs[0].clone();
    let curve_path = format!("/api/v1/runs/{run}/curve.json");
    // Held after its last training step, every training episode finished.
    let pauses = Pauses::new(dir);
    let mut worker = join_with(&c.url, &dir.join("work"), &dir.join("worker.log"), &pauses.env("30000"));
    let held = pauses.wait("the job held after training", 1).remove(0);
    // More than one heartbeat carried before (the newest 256), all of
    // them finished within one heartbeat period.
    assert!(held.episodes > 256, "{} episodes", held.episodes);
    let mut live = Value::Null;
    wait_until("the live curve to hold every episode", Duration::from_secs(120), || {
        let (code, body) = get(c.port, &curve_path, None);
        live = serde_json::from_str(&body).unwrap_or(Value::Null);
        code == 200 && live["episodes"].as_u64() == Some(held.episodes)
    });
    pauses.release_all();
    exited_ok(&mut worker, Duration::from_secs(300));

    let (code, body) = get(c.port, &format!("/api/v1/runs/{run}/records.json"), None);
    assert_eq!(code, 200, "{body}");
    let records: Value = serde_json::from_str(&body).unwrap();
    let stored: Vec<EpisodeEnd> = records
        .as_array()
        .unwrap()
        .iter()
        .map(|r| EpisodeEnd {
            end_step: r["end_step"].as_u64().unwrap(),
            episode_return: r["episode_return"].as_f64().unwrap(),
        })
        .collect();
    assert_eq!(stored.len() as u64, held.episodes);
    let want = LiveCurve::of(stored);
    assert_eq!(live["points"], serde_json::to_value(want.points()).unwrap());
    assert_eq!(live["recent_return"].as_f64(), want.recent_return());
}
