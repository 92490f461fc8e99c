//! A worker with a full disk beside a healthy one (issue: one bad node
//! used to spend every job's retries in seconds and fail the sweep). The
//! bad worker's work directory is a 4 MB tmpfs filled to the last byte:
//! its jobs fail with faults of its own, charged to no job, it backs off,
//! is quarantined (status, `--json`, `/metrics`), and the healthy worker
//! finishes every run, bit-identical to `worker train`. Reasons name files
//! relative to the work directory. And a coordinator whose disk runs
//! low, then full: checkpoint bytes are refused below `--min-free-mb`
//! while results land, and a full disk makes `serve` exit 75 for its
//! supervisor (here the test) to restart it, with nothing lost. Mounting
//! needs root: elsewhere the tests say so and pass, except under CI=true.

use std::process::Command;
use std::time::Duration;

use serde_json::Value;

use crate::tmpfs::{a_refused_sweep_makes_serve_exit_75, Tmpfs};
use crate::util::{
    exited_ok, export, export_of, get_with, join, reference, root, tmp, wait_until, Coordinator, CI_BUDGETS,
};

#[test]
fn a_worker_with_a_full_disk_is_quarantined_and_charges_no_job_while_a_healthy_one_finishes() {
    let tmp_dir = tmp("full-disk");
    let dir = tmp_dir.path();
    let Some(disk) = Tmpfs::mount(&dir.join("small"), "4M") else { return };
    let bad_work = dir.join("small/work");
    std::fs::create_dir_all(&bad_work).unwrap();
    disk.fill();

    let c = Coordinator::start(&dir.join("data"), 0, &["--lease-ttl", "3s"]);
    let sweep = dir.join("six.toml");
    let text = std::fs::read_to_string(root().join("examples/ci.toml")).unwrap().replace("seeds = 2", "seeds = 3");
    std::fs::write(&sweep, text).unwrap();
    let o = c.cli(&["submit", sweep.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // The bad worker alone first: it takes job after job and fails each
    // with a fault of its own, until the coordinator holds it back.
    let mut bad = crate::util::join_with(&c.url, &bad_work, &dir.join("bad.log"), &[("RUST_LOG", "info".into())]);
    let mut status = Value::Null;
    wait_until("the full-disk worker to be quarantined", Duration::from_secs(120), || {
        assert!(bad.try_wait().unwrap().is_none(), "the bad worker exited: {}", log(dir, "bad.log"));
        status = c.status();
        status["quarantined"].as_array().is_some_and(|q| !q.is_empty())
    });
    let q = &status["quarantined"][0];
    assert!(q["reason"].as_str().unwrap().contains("No space left on device"), "{status}");
    assert!(q["seconds_left"].as_f64().unwrap() > 500.0, "{status}");
    let text = String::from_utf8(c.cli(&["status"]).stdout).unwrap();
    assert!(
        text.contains(&format!("worker {} (", q["worker_id"].as_str().unwrap())) && text.contains("quarantined for"),
        "{text}"
    );
    let (_, _, metrics) = get_with(c.port, "/metrics", "");
    assert!(metrics.lines().any(|l| l == "mergesweep_workers_quarantined 1"), "{metrics}");

    // Charged to no job: every run is queued (or leased) with no failure
    // counted, and the reasons name no path outside the work directory.
    for j in status["jobs"].as_array().unwrap() {
        assert_ne!(j["state"], "failed", "{j}");
    }
    let details: Vec<&str> = status["jobs"].as_array().unwrap().iter().filter_map(|j| j["detail"].as_str()).collect();
    assert!(details.iter().any(|d| d.contains("worker fault")), "{details:?}");
    let mount = dir.join("small").to_string_lossy().into_owned();
    for d in &details {
        assert!(!d.contains(&mount), "an absolute path in {d}");
    }

    // A healthy worker finishes the sweep; the bad one, held back, is
    // still running (it waits, it did not crash) and is stopped after.
    let mut good = join(&c.url, &dir.join("good"), &dir.join("good.log"));
    exited_ok(&mut good, Duration::from_secs(300));
    let status = c.status();
    assert_eq!(status["counts"]["succeeded"], 6, "{status}\n{}", log(dir, "good.log"));
    assert!(bad.try_wait().unwrap().is_none(), "{}", log(dir, "bad.log"));
    crate::util::signal(bad.id() as libc::pid_t, libc::SIGTERM);
    let _ = bad.wait();
    let (data, _) = c.kill();
    let o = Command::new(crate::util::COORDINATOR).args(["events", "--data"]).arg(&data).output().unwrap();
    let events = String::from_utf8_lossy(&o.stdout);
    assert!(events.contains("quarantined for 10 min") && events.contains("the worker's fault"), "{events}");
    let rows = export(&data);
    assert_eq!(rows.len(), 6);
    for (w_j, seed, metrics) in rows {
        assert_eq!(metrics, reference(&w_j.to_string(), &seed.to_string(), CI_BUDGETS), "w_j {w_j} seed {seed}");
    }
    drop(disk);
}

fn log(dir: &std::path::Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(name)).unwrap_or_default()
}

#[test]
fn a_coordinator_disk_that_runs_low_refuses_checkpoints_keeps_results_and_a_full_one_exits_75_for_a_restart() {
    let tmp_dir = tmp("coord-disk");
    let dir = tmp_dir.path();
    let Some(disk) = Tmpfs::mount(&dir.join("small"), "64M") else { return };
    let data = dir.join("small/data");
    let flags = ["--lease-ttl", "3s", "--min-free-mb", "16"];
    let c = Coordinator::start(&data, 0, &flags);
    let o = c.cli(&["submit", root().join("examples/ci.toml").to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // Low: 8 MB free, under the 16 the coordinator keeps. Checkpoints are
    // refused, the jobs go on, and every result lands.
    disk.fill_leaving("low", 8 << 20);
    let mut w = join(&c.url, &dir.join("work"), &dir.join("w.log"));
    exited_ok(&mut w, Duration::from_secs(300));
    let status = c.status();
    assert_eq!(status["counts"]["succeeded"], 4, "{status}\n{}", log(dir, "w.log"));
    let wlog = log(dir, "w.log");
    assert!(wlog.contains("checkpoint not taken") && wlog.contains("below --min-free-mb 16"), "{wlog}");

    // Full: the next write that needs room fails, and the coordinator
    // exits 75 rather than failing every request from then on.
    disk.fill_leaving("full", 0);
    let mut c = c;
    let big = a_refused_sweep_makes_serve_exit_75(&mut c, dir, "big");

    // The supervisor's part: space freed, the same command again. Nothing
    // acknowledged was lost, and the store writes again.
    disk.remove("full");
    disk.remove("low");
    let (data, _) = c.kill();
    let c = Coordinator::start(&data, 0, &flags);
    let status = c.status();
    assert_eq!(status["counts"]["succeeded"], 4, "{status}");
    let ci = status["sweeps"][0]["sweep_id"].as_str().unwrap().to_owned();
    let o = c.cli(&["submit", big.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (data, _) = c.kill();
    let rows = export_of(&data, Some(&ci));
    assert_eq!(rows.len(), 4);
    for (w_j, seed, metrics) in rows {
        assert_eq!(metrics, reference(&w_j.to_string(), &seed.to_string(), CI_BUDGETS), "w_j {w_j} seed {seed}");
    }
    drop(disk);
}
