//! A worker with a full disk beside a healthy one (issue: one bad node
//! used to spend every job's retries in seconds and fail the sweep). The
//! bad worker's work directory is a 4 MB tmpfs filled to the last byte:
//! its jobs fail with faults of its own, charged to no job, it backs off,
//! is quarantined (status, `--json`, `/metrics`), and the healthy worker
//! finishes every run, bit-identical to `worker train`. Reasons name files
//! relative to the work directory. Mounting needs root: elsewhere the test
//! says so and passes, except under CI=true.

use std::process::Command;
use std::time::Duration;

use serde_json::Value;

use crate::util::{
    exited_ok, export, get_with, join, reference, root, tmp, under_ci, wait_until, Coordinator, CI_BUDGETS,
};

/// A tmpfs of `size` mounted on `at`, unmounted when dropped.
struct Tmpfs(std::path::PathBuf);

impl Tmpfs {
    fn mount(at: &std::path::Path, size: &str) -> Option<Self> {
        std::fs::create_dir_all(at).unwrap();
        let o = Command::new("mount").args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"]).arg(at).output();
        match o {
            Ok(o) if o.status.success() => Some(Self(at.to_owned())),
            other => {
                let why =
                    other.map_or_else(|e| e.to_string(), |o| String::from_utf8_lossy(&o.stderr).trim().to_owned());
                assert!(!under_ci(), "CI=true must be able to mount a tmpfs: {why}");
                eprintln!("skipping the full-disk test: cannot mount a tmpfs here ({why})");
                None
            }
        }
    }

    /// Fills it: a file that grows until the disk says no more.
    fn fill(&self) {
        use std::io::Write;
        let mut f = std::fs::File::create(self.0.join("filler")).unwrap();
        let block = vec![0u8; 64 * 1024];
        loop {
            match f.write(&block) {
                Ok(0) => break,
                Ok(_) => {}
                Err(e) => {
                    assert_eq!(e.raw_os_error(), Some(libc::ENOSPC), "{e}");
                    break;
                }
            }
        }
        let _ = f.sync_all();
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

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
