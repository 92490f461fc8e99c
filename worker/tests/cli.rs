//! `worker train` as a user runs it: real processes, real files, SIGKILL.

use std::fs;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const WORKER: &str = env!("CARGO_BIN_EXE_worker");

/// A fresh temporary directory, removed when the guard drops.
fn tmp(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new().prefix(&format!("worker-cli-{name}-")).tempdir().unwrap()
}

fn train(args: &[&str]) -> Output {
    Command::new(WORKER).arg("train").args(args).env("RAYON_NUM_THREADS", "1").output().expect("worker runs")
}

const SMALL: [&str; 10] =
    ["--wj", "0.00075", "--seed", "3", "--train-steps", "3000", "--test-steps", "2000", "--checkpoint-every", "600"];

fn metrics(o: &Output) -> serde_json::Value {
    assert!(o.status.success(), "worker failed: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("one JSON object on stdout")
}

#[test]
fn json_has_the_documented_keys_and_two_processes_agree() {
    let a = metrics(&train(&[&SMALL[..], &["--json"]].concat()));
    for key in [
        "collision_rate",
        "avg_jerk",
        "avg_accel",
        "avg_velocity",
        "merge_ahead_rate",
        "merge_behind_rate",
        "stop_rate",
        "timeout_rate",
        "episodes",
    ] {
        assert!(a.get(key).is_some_and(|v| v.is_number()), "missing {key} in {a}");
    }
    // A second process (new HashMap seeds, new allocator state) agrees bit
    // for bit: the seeded init does not depend on the process.
    assert_eq!(a, metrics(&train(&[&SMALL[..], &["--json"]].concat())));
}

#[test]
fn out_writes_metrics_training_curve_traces_and_checkpoints() {
    let dir_tmp = tmp("out");
    let dir = dir_tmp.path();
    let o = train(&[&SMALL[..], &["--out", dir.to_str().unwrap()]].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("collision_rate") && table.contains("avg_jerk"), "{table}");
    let m: serde_json::Value = serde_json::from_slice(&fs::read(dir.join("metrics.json")).unwrap()).unwrap();
    assert!(m["episodes"].as_u64().unwrap() > 0);
    let curve = fs::read_to_string(dir.join("training.csv")).unwrap();
    assert!(curve.starts_with("episode,end_step,return,length,outcome\n"));
    assert!(curve.lines().count() > 10);
    let traces: Vec<_> = fs::read_dir(dir.join("traces")).unwrap().collect();
    assert!(!traces.is_empty());
    assert_eq!(fs::read_to_string(dir.join("checkpoints/LATEST")).unwrap(), format!("ckpt-{:0>12}", SMALL[5]));
}

fn wait_for(path: &Path, limit: Duration) {
    let start = Instant::now();
    while !path.exists() {
        assert!(start.elapsed() < limit, "{} did not appear", path.display());
        std::thread::yield_now();
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn killed_with_sigkill_and_resumed_gives_identical_metrics() {
    let args =
        ["--wj", "0.0", "--seed", "5", "--train-steps", "20000", "--test-steps", "2000", "--checkpoint-every", "4000"];
    let reference = metrics(&train(&[&args[..], &["--json"]].concat()));

    let dir_tmp = tmp("killed");
    let dir = dir_tmp.path();
    // Held two checkpoints in (the `test-hooks` pause points), so that the
    // kill comes mid-training however fast the machine trains.
    let pauses_tmp = tmp("pauses");
    let pauses = pauses_tmp.path();
    let held_at = 2 * args[9].parse::<u64>().unwrap();
    let mut child = Command::new(WORKER)
        .arg("train")
        .args(args)
        .args(["--out", dir.to_str().unwrap(), "--json"])
        .env("RAYON_NUM_THREADS", "1")
        .env("MERGESWEEP_PAUSE_DIR", pauses)
        .env("MERGESWEEP_PAUSE_AT", held_at.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for(&pauses.join(format!("{}-0.paused", child.id())), Duration::from_secs(300));
    wait_for(&dir.join("checkpoints/LATEST"), Duration::from_secs(300));
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let latest = fs::read_to_string(dir.join("checkpoints/LATEST")).unwrap();
    assert_ne!(latest, "ckpt-000000020000", "killed too late to test anything");

    let resumed = metrics(&train(&[&args[..], &["--resume", dir.to_str().unwrap(), "--json"]].concat()));
    assert_eq!(resumed, reference);
}

#[test]
fn bad_flags_exit_2_with_a_message_naming_the_problem() {
    let cases: [(&[&str], &str); 5] = [
        (&["--wj", "-0.1", "--seed", "1"], "w_j"),
        (&["--wj", "NaN", "--seed", "1"], "w_j"),
        (&["--wj", "0", "--seed", "1", "--train-steps", "0"], "train_steps"),
        (&["--wj", "0", "--seed", "1", "--test-steps", "0"], "test_steps"),
        (&["--wj", "0", "--seed", "x"], "--seed"),
    ];
    for (args, needle) in cases {
        let o = train(args);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    for bad in ["0", "257", "many"] {
        let o = Command::new(env!("CARGO_BIN_EXE_worker"))
            .args(["join", "--coordinator", "127.0.0.1:1", "--threads-per-job", bad])
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "--threads-per-job {bad}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("--threads-per-job") && err.contains("'auto'"), "{bad}: {err}");
    }
    let missing_tmp = tmp("missing");
    let missing = missing_tmp.path();
    let o = train(&["--wj", "0", "--seed", "1", "--resume", missing.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no checkpoint"));
}
