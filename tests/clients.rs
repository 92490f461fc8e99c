//! Other people's clients against the real binaries: Python's grpcio with
//! its reflection (v1alpha and v1) and health clients, and a run's
//! downloaded networks opened with safetensors and numpy as a PyTorch user
//! would, checked against the worker's own nets. The Python side lives in
//! `tests/python/`; its packages in `.venv-clients`
//! (`scripts/install-python-clients.sh`). Without them these tests are
//! skipped with a message, except under `CI=true`, where they fail.

use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use serde_json::Value;
use sim_core::STATE_DIM;
use worker::config::JobSpec;

use crate::util::{exited_ok, join, root, tmp, under_ci, wait_until, Coordinator, CI_BUDGETS};

/// The clients' interpreter, or `None` (skip) outside CI when missing.
fn python() -> Option<PathBuf> {
    let py = root().join(".venv-clients/bin/python");
    let ok =
        Command::new(&py).args(["-c", "import grpc, grpc_reflection, safetensors, numpy, prometheus_client"]).output();
    if ok.is_ok_and(|o| o.status.success()) {
        return Some(py);
    }
    assert!(
        !under_ci(),
        "{} lacks the client packages under CI=true: run scripts/install-python-clients.sh",
        py.display()
    );
    eprintln!("SKIPPED: no Python clients (run scripts/install-python-clients.sh)");
    None
}

fn run_python(py: &PathBuf, script: &str, args: &[&str]) -> Value {
    let o = Command::new(py).arg(root().join("tests/python").join(script)).args(args).output().unwrap();
    assert!(o.status.success(), "{script}: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn grpcio_reflects_both_versions_with_health_and_opens_a_runs_downloaded_nets() {
    let Some(py) = python() else { return };
    let dir = tmp("clients");
    let c = Coordinator::start(&dir.path().join("data"), 0, &[]);
    let addr = c.url.trim_start_matches("http://").to_owned();

    let seen = run_python(&py, "grpc_clients.py", &[&addr]);
    for key in ["v1alpha_services", "v1_services"] {
        let names: Vec<&str> = seen[key].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        assert!(names.contains(&"mergesweep.v1.Coordinator") && names.contains(&"grpc.health.v1.Health"), "{seen}");
    }
    assert!(seen["coordinator_methods"].as_array().unwrap().contains(&"DownloadRun".into()), "{seen}");
    assert_eq!(seen["health_methods"], serde_json::json!(["Check", "Watch"]));
    assert_eq!(seen["health"]["mergesweep.v1.Coordinator"], "SERVING");

    // One run at the CI budgets, then its files.
    let sweep = dir.path().join("one.toml");
    let [train, test, every] = CI_BUDGETS;
    let toml =
        format!("name = \"one\"\nw_j = [0.0]\nseeds = 1\ntrain_steps = {train}\ntest_steps = {test}\ncheckpoint_every = {every}\n");
    std::fs::write(&sweep, toml).unwrap();
    let o = c.cli(&["submit", sweep.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let id = String::from_utf8(o.stdout).unwrap().split_whitespace().nth(1).unwrap().to_owned();
    let mut w = join(&c.url, &dir.path().join("w"), &dir.path().join("w.log"));
    wait_until("the run to succeed", Duration::from_secs(300), || {
        c.status()["counts"]["succeeded"].as_u64() == Some(1)
    });
    let out = dir.path().join("nets");
    let run = c.run_ids(&id, &[]).remove(0);
    let o = c.cli(&["download", &run, "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let refused = c.cli(&["download", &format!("{id}-0001"), "--out", out.to_str().unwrap()]);
    assert_eq!(refused.status.code(), Some(2), "{}", String::from_utf8_lossy(&refused.stderr));

    // The worker's own nets: the same (w_j, seed, budgets) trains the same
    // bits here, whose last checkpoint holds them in the flat layout.
    let [train, test, every] = CI_BUDGETS.map(|b| b.parse::<u64>().unwrap());
    let spec = JobSpec { train_steps: train, test_steps: test, checkpoint_every: every, ..JobSpec::study(0.0, 1) };
    let ckpt = dir.path().join("reference");
    worker::run_job(&spec, Some(&ckpt), false, &mut |_| {}).unwrap();
    let (agent, _) = worker::checkpoint::load(&ckpt).unwrap();
    let x: Vec<f32> = (0..STATE_DIM).map(|i| 0.05 * i as f32 - 0.25).collect();
    let u = 0.3f32;
    let (mut a, mut q) = ([0f32], [0f32]);
    agent.actor.forward_one(&x, &mut a);
    let xu: Vec<f32> = x.iter().copied().chain([u]).collect();
    agent.critic.forward_one(&xu, &mut q);

    let x_json = serde_json::to_string(&x).unwrap();
    let opened = run_python(&py, "load_nets.py", &[out.to_str().unwrap(), &x_json, &u.to_string()]);
    let close = |got: &Value, want: f32| {
        let got = got.as_f64().unwrap();
        assert!((got - want as f64).abs() <= 1e-5 * (want as f64).abs().max(1.0), "{got} vs the worker's {want}");
    };
    close(&opened["actor"], a[0].tanh());
    close(&opened["critic"], q[0]);
    let actor = &opened["files"]["actor"];
    let shapes = serde_json::json!({"0.weight": [64, 11], "0.bias": [64], "2.weight": [64, 64], "2.bias": [64],
        "4.weight": [1, 64], "4.bias": [1]});
    assert_eq!(actor["tensors"], shapes);
    assert_eq!(opened["files"]["critic"]["tensors"]["0.weight"], serde_json::json!([64, 12]));
    let meta = &actor["metadata"];
    assert_eq!(
        (&meta["format"], &meta["w_j"], &meta["seed"], &meta["step"]),
        (&"mergesweep.nets/1".into(), &"0.0".into(), &"1".into(), &CI_BUDGETS[0].into())
    );
    assert!(meta["observation_normalisation"].as_str().unwrap().contains("every speed / 29.06"), "{meta}");
    assert_eq!(opened["metrics"]["job_id"], run.as_str());
    assert!(opened["metrics"]["metrics"]["episodes"].as_u64() > Some(0));
    exited_ok(&mut w, Duration::from_secs(60));

    // `/metrics` as Prometheus reads it: the official client's OpenMetrics
    // parser takes every family, the store's fsync histogram included.
    let scraped = run_python(&py, "prometheus_text.py", &[&c.url]);
    assert!(scraped["content_type"].as_str().unwrap().starts_with("application/openmetrics-text"), "{scraped}");
    let family = |name: &str| scraped["families"][name].clone();
    assert_eq!(family("mergesweep_runs")["type"], "gauge", "{scraped}");
    assert_eq!(family("mergesweep_request_seconds")["type"], "histogram", "{scraped}");
    assert_eq!(family("mergesweep_store_fsync_seconds")["type"], "histogram", "{scraped}");
    assert!(family("mergesweep_store_fsync_seconds")["count"].as_f64() >= Some(1.0), "a run was stored: {scraped}");
    assert_eq!(family("mergesweep_store_bytes")["samples"], 1, "{scraped}");

    // The same files from the stopped coordinator's data directory, which
    // the offline download leaves as it was.
    let (data, _) = c.kill();
    let before = files_under(&data);
    let offline = dir.path().join("nets-offline");
    let download = |run: &str| {
        Command::new(crate::util::COORDINATOR)
            .args(["download", run, "--out", offline.to_str().unwrap(), "--data", data.to_str().unwrap()])
            .output()
            .unwrap()
    };
    let o = download(&run);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (name, bytes) in files_under(&out) {
        let got = std::fs::read(offline.join(&name)).unwrap_or_default();
        assert!(got == std::fs::read(out.join(&name)).unwrap() && bytes.0 > 0, "{name} differs offline");
    }
    let refused = download(&format!("{id}-0001"));
    assert_eq!(refused.status.code(), Some(2), "{}", String::from_utf8_lossy(&refused.stderr));
    assert_eq!(files_under(&data), before, "the offline download changed the store");
}

/// Every file under `dir` by its relative path, with its length and
/// modification time.
fn files_under(dir: &std::path::Path) -> std::collections::BTreeMap<String, (u64, std::time::SystemTime)> {
    let mut found = std::collections::BTreeMap::new();
    let mut todo = vec![dir.to_owned()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let meta = e.metadata().unwrap();
            if meta.is_dir() {
                todo.push(e.path());
            } else {
                let name = e.path().strip_prefix(dir).unwrap().display().to_string();
                found.insert(name, (meta.len(), meta.modified().unwrap()));
            }
        }
    }
    found
}
