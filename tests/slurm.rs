//! `deploy/slurm/workers.sbatch` under a real Slurm: a one-node cluster
//! on this machine (`scripts/slurm-local.sh up`, Debian's slurm-wlm), a
//! coordinator, and the script submitted as a two-task array with the
//! environment its header documents. One task is preempted mid-job the
//! way Slurm does before a time limit (SIGTERM to the batch shell, which
//! the script's `exec` makes the worker): its job checkpoints, uploads and
//! gives its lease back, the other task resumes it, every run ends
//! bit-identical to `worker train` with one completion each, and the array
//! ends by itself once the sweep is done.
//!
//! Needs root (the daemons): elsewhere it says so and passes, except under
//! CI=true, where `.ci/run` is root and the script installs Slurm.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use serde_json::Value;

use crate::util::{export, reference, root, tmp, under_ci, wait_until, worker_bin, Coordinator, Pauses, COORDINATOR};

/// Two checkpoints before the pause at 2,000 steps, and more after it.
const BUDGETS: [&str; 3] = ["4000", "1000", "1000"];

/// Brings the local cluster up; `false` where it cannot be (not root).
fn cluster_up() -> bool {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        assert!(!under_ci(), "CI=true runs as root, which the Slurm test needs");
        eprintln!("skipping the Slurm test: it starts Slurm's daemons, which needs root");
        return false;
    }
    let o = Command::new("bash").arg(root().join("scripts/slurm-local.sh")).arg("up").output().unwrap();
    assert!(
        o.status.success(),
        "slurm-local.sh up: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    true
}

/// The tasks of array `array` Slurm still knows as pending or running.
fn tasks_left(array: &str) -> usize {
    let o = Command::new("squeue").args(["-h", "-j", array, "-o", "%i"]).output().unwrap();
    String::from_utf8_lossy(&o.stdout).lines().filter(|l| !l.trim().is_empty()).count()
}

/// The array task (`SLURM_ARRAY_TASK_ID`) process `pid` runs in.
fn task_of(pid: u32) -> Option<String> {
    let env = std::fs::read(format!("/proc/{pid}/environ")).ok()?;
    env.split(|b| *b == 0)
        .find_map(|kv| Some(String::from_utf8_lossy(kv.strip_prefix(b"SLURM_ARRAY_TASK_ID=")?).into_owned()))
}

fn cli(data: &Path, args: &[&str]) -> String {
    let o = Command::new(COORDINATOR).args(args).arg("--data").arg(data).output().unwrap();
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn a_slurm_array_of_workers_hands_on_a_preempted_job_and_ends_with_the_sweep() {
    if !cluster_up() {
        return;
    }
    let tmp_dir = tmp("slurm");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &["--lease-ttl", "5s"]);
    let sweep = dir.join("slurm.toml");
    let [train, test, every] = BUDGETS;
    std::fs::write(
        &sweep,
        format!("name = \"slurm\"\nw_j = [0.0, 0.015]\nseeds = [1]\ntrain_steps = {train}\ntest_steps = {test}\ncheckpoint_every = {every}\n"),
    )
    .unwrap();
    let o = c.cli(&["submit", sweep.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // The documented environment, and the allocation this node has: one
    // CPU and a little memory per task, one job each (JOBS follows
    // --cpus-per-task). Both tasks hold their job mid-training.
    let pauses = Pauses::new(dir);
    let o = Command::new("sbatch")
        .args(["--parsable", "--array=0-1", "--cpus-per-task=1", "--mem-per-cpu=1G", "--time=10"])
        .arg(format!("--output={}/task-%a.log", dir.display()))
        .arg(format!("--chdir={}", dir.display()))
        .arg(root().join("deploy/slurm/workers.sbatch"))
        .env("COORDINATOR_URL", &c.url)
        .env("WORKER", worker_bin())
        .env("TMPDIR", dir)
        .envs(pauses.env("2000"))
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .output()
        .unwrap();
    assert!(o.status.success(), "sbatch: {}", String::from_utf8_lossy(&o.stderr));
    let array = String::from_utf8_lossy(&o.stdout).trim().split(';').next().unwrap().to_owned();
    let held = pauses.wait("both array tasks' jobs held mid-training", 2);
    let preempted = held.iter().find(|p| task_of(p.pid).as_deref() == Some("0")).expect("task 0 holds a job").clone();

    // Preempted as before a time limit: SIGTERM to the batch shell only.
    let o = Command::new("scancel").args(["--signal=TERM", "--batch", &format!("{array}_0")]).output().unwrap();
    assert!(o.status.success(), "scancel: {}", String::from_utf8_lossy(&o.stderr));
    let log0 = || std::fs::read_to_string(dir.join("task-0.log")).unwrap_or_default();
    wait_until("task 0 to end after handing its job on", Duration::from_secs(120), || {
        Command::new("squeue").args(["-h", "-j", &format!("{array}_0")]).output().is_ok_and(|o| o.stdout.is_empty())
    });
    pauses.release_all();
    wait_until("the array to end with the sweep", Duration::from_secs(180), || tasks_left(&array) == 0);
    let st = c.status();
    assert_eq!(st["counts"]["succeeded"], 2, "{st}\ntask 0:\n{}", log0());
    let (data, _) = c.kill();

    // The preempted job was given back at its checkpoint and finished by
    // task 1; every result is `worker train`'s, each completed once.
    let jobs: Value = serde_json::from_str(&cli(&data, &["jobs", "--json"])).unwrap();
    let field = |k: &str| preempted.job.split_whitespace().find_map(|f| f.strip_prefix(k)?.parse::<f64>().ok());
    let (w_j, seed) = (field("w_j="), field("seed="));
    let resumed = jobs.as_array().unwrap().iter().find(|j| j["w_j"].as_f64() == w_j && j["seed"].as_f64() == seed);
    let resumed = resumed.unwrap_or_else(|| panic!("no job {} in {jobs}", preempted.job));
    assert!(resumed["attempt"].as_u64() >= Some(2), "the preempted job ran once: {resumed}\n{}", log0());
    let events = cli(&data, &["events"]);
    let rows = export(&data);
    assert_eq!(rows.len(), 2);
    for (w_j, seed, metrics) in rows {
        assert_eq!(metrics, reference(&w_j.to_string(), &seed.to_string(), BUDGETS), "w_j {w_j} seed {seed}");
    }
    for j in jobs.as_array().unwrap() {
        let id = j["job_id"].as_str().unwrap();
        let n = events.lines().filter(|l| l.contains(&format!(" job {id} ")) && l.ends_with(" succeeded")).count();
        assert_eq!(n, 1, "job {id} completed {n} times:\n{events}");
    }
    let log = log0();
    assert!(
        !log.contains("lease expired") && !events.contains("lease expired"),
        "the lease was given back, not left to expire:\n{events}\n{log}"
    );
}
