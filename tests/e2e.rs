//! End to end: the real `coordinator` and `worker` binaries on ephemeral
//! loopback ports, real sled directories, processes killed with SIGKILL,
//! stopped with SIGSTOP. Every wait polls a condition with a deadline.
//!
//! The `worker` binary is found next to `coordinator` in the target
//! directory; `cargo test --workspace` builds both.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::Value;

mod access;
mod chaos;
mod clients;
mod crowds;
mod dashboard;
mod deploy;
mod drain;
mod faults;
mod grids;
mod http;
mod intake;
mod lazyfs;
mod oracle;
mod partition;
mod power_loss;
mod queries;
mod sessions;
mod slurm;
mod sweeps;
mod tmpfs;
mod util;

use util::*;

#[test]
fn two_workers_finish_a_2x2_sweep_with_worker_train_metrics() {
    let tmp_dir = tmp("2x2");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    let ci = root().join("examples/ci.toml");
    let o = c.cli(&["submit", ci.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Resubmitting is idempotent.
    let again = c.cli(&["submit", ci.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&again.stdout).contains("already stored"));

    let mut a = join(&c.url, &dir.join("wa"), &dir.join("a.log"));
    let mut b = join(&c.url, &dir.join("wb"), &dir.join("b.log"));
    exited_ok(&mut a, Duration::from_secs(300));
    exited_ok(&mut b, Duration::from_secs(300));
    // Every job's end was acknowledged: its work directory is gone.
    for w in ["wa", "wb"] {
        let left: Vec<_> =
            std::fs::read_dir(dir.join(w)).map(|d| d.flatten().map(|e| e.path()).collect()).unwrap_or_default();
        assert!(left.is_empty(), "{w} keeps {left:?}");
    }
    let status = c.status();
    assert_eq!(
        status["counts"]["succeeded"],
        4,
        "{status}\n{}",
        std::fs::read_to_string(dir.join("a.log")).unwrap() + &std::fs::read_to_string(dir.join("b.log")).unwrap()
    );
    let (data, _) = c.kill();

    let rows = export(&data);
    assert_eq!(rows.len(), 4);
    for (w_j, seed, metrics) in rows {
        let want = reference(&w_j.to_string(), &seed.to_string(), CI_BUDGETS);
        assert_eq!(metrics, want, "w_j {w_j} seed {seed}");
    }
}

/// A one-job sweep long enough to be interrupted between checkpoints.
fn long_sweep(dir: &Path) -> PathBuf {
    let path = dir.join("long.toml");
    let [train, test, every] = LONG_BUDGETS;
    std::fs::write(
        &path,
        format!(
            "name = \"long\"\nw_j = [0.00075]\nseeds = [3]\ntrain_steps = {train}\ntest_steps = {test}\ncheckpoint_every = {every}\n"
        ),
    )
    .unwrap();
    path
}

/// Several checkpoints long: the tests that interrupt it pause its worker
/// at a chosen step ([`Pauses`]) and act while the job is held there.
const LONG_BUDGETS: [&str; 3] = ["32000", "1000", "2000"];

/// Stops `c` and checks that the long sweep's one stored result equals an
/// uninterrupted `worker train`.
fn assert_long_sweep_matches_worker_train(c: Coordinator) {
    let (data, _) = c.kill();
    let rows = export(&data);
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0].2, reference("0.00075", "3", LONG_BUDGETS));
}

fn step_of(c: &Coordinator) -> u64 {
    job_field(&c.status(), "step")[0].as_u64().unwrap()
}

#[test]
fn a_worker_killed_mid_job_is_resumed_elsewhere_bit_identically() {
    let tmp_dir = tmp("killed");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &["--lease-ttl", "2s"]);
    let o = c.cli(&["submit", long_sweep(dir).to_str().unwrap()]);
    assert!(o.status.success());
    let pauses = Pauses::new(dir);
    let mut a = join_with(&c.url, &dir.join("wa"), &dir.join("a.log"), &pauses.env("5000"));
    pauses.wait("the job held past two checkpoints", 1);
    wait_until("two checkpoints' worth of progress", Duration::from_secs(300), || step_of(&c) >= 5000);
    let run = job_field(&c.status(), "job_id")[0].as_str().unwrap().to_owned();
    wait_until("the second checkpoint stored", Duration::from_secs(300), || c.committed_checkpoint(&run) >= Some(4000));
    a.kill().unwrap(); // SIGKILL
    a.wait().unwrap();
    assert!(step_of(&c) < 16000, "killed too late");

    let mut b = join(&c.url, &dir.join("wb"), &dir.join("b.log"));
    exited_ok(&mut b, Duration::from_secs(300));
    let status = c.status();
    assert_eq!(job_field(&status, "state")[0], "succeeded", "{status}");
    // Attempt 2 normally; a later one only if a loaded machine delayed a
    // heartbeat past the lease (the result is the same either way).
    assert!(job_field(&status, "attempt")[0].as_u64().unwrap() >= 2);
    let log = std::fs::read_to_string(dir.join("b.log")).unwrap();
    assert!(log.contains("resuming from the coordinator's checkpoint"), "{log}");
    assert_long_sweep_matches_worker_train(c);
}

#[test]
fn a_coordinator_killed_and_restarted_loses_nothing_and_counts_nothing_twice() {
    let tmp_dir = tmp("restart");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &["--lease-ttl", "2s"]);
    let ci = root().join("examples/ci.toml");
    assert!(c.cli(&["submit", ci.to_str().unwrap()]).status.success());
    // Both workers hold their first jobs at their first progress report,
    // so that the kill finds the sweep mid-way however fast they train.
    let pauses = Pauses::new(dir);
    let mut a = join_with(&c.url, &dir.join("wa"), &dir.join("a.log"), &pauses.env("every"));
    let mut b = join_with(&c.url, &dir.join("wb"), &dir.join("b.log"), &pauses.env("every"));
    pauses.wait("both workers' jobs held", 2);
    wait_until("some progress", Duration::from_secs(120), || {
        job_field(&c.status(), "step").iter().any(|s| s.as_u64().unwrap() > 0)
    });
    let (data, port) = c.kill(); // SIGKILL
    let c = Coordinator::start(&data, port, &["--lease-ttl", "2s"]);
    pauses.release_all();
    exited_ok(&mut a, Duration::from_secs(300));
    exited_ok(&mut b, Duration::from_secs(300));
    let status = c.status();
    assert_eq!(status["counts"]["succeeded"], 4, "{status}");
    let (data, _) = c.kill();
    let rows = export(&data);
    assert_eq!(rows.len(), 4, "exactly one result per job");
    let (w_j, seed, metrics) = &rows[0];
    assert_eq!(metrics, &reference(&w_j.to_string(), &seed.to_string(), CI_BUDGETS));
}

#[test]
fn a_zombie_worker_is_fenced_and_the_result_comes_from_the_new_attempt() {
    let tmp_dir = tmp("zombie");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &["--lease-ttl", "2s"]);
    assert!(c.cli(&["submit", long_sweep(dir).to_str().unwrap()]).status.success());
    let pauses = Pauses::new(dir);
    let mut a = join_with(&c.url, &dir.join("wa"), &dir.join("a.log"), &pauses.env("3000"));
    pauses.wait("the job held mid-training", 1);
    wait_until("progress", Duration::from_secs(120), || step_of(&c) >= 3000);
    let pid = a.id() as libc::pid_t;
    signal(pid, libc::SIGSTOP);
    // The lease expires; a second worker takes attempt 2.
    let mut b = join(&c.url, &dir.join("wb"), &dir.join("b.log"));
    wait_until("attempt 2", Duration::from_secs(60), || job_field(&c.status(), "attempt")[0].as_u64().unwrap() >= 2);
    signal(pid, libc::SIGCONT);
    exited_ok(&mut b, Duration::from_secs(300));
    exited_ok(&mut a, Duration::from_secs(120));
    let status = c.status();
    assert_eq!(job_field(&status, "state")[0], "succeeded");
    assert!(job_field(&status, "attempt")[0].as_u64().unwrap() >= 2, "the zombie's attempt 1 was superseded");
    assert_long_sweep_matches_worker_train(c);
}

#[test]
fn bad_input_is_refused_and_changes_nothing() {
    let tmp_dir = tmp("bad");
    let dir = tmp_dir.path();
    std::fs::write(dir.join("token"), "s3cret\n").unwrap();
    std::fs::write(dir.join("wrong"), "guess\n").unwrap();
    let c = Coordinator::start(&dir.join("data"), 0, &["--token-file", dir.join("token").to_str().unwrap()]);
    let token = ["--token-file", dir.join("token").to_str().unwrap()].map(str::to_owned);
    let wrong = ["--token-file", dir.join("wrong").to_str().unwrap()].map(str::to_owned);
    let ci = root().join("examples/ci.toml");

    for (args, needle) in [(vec![], "missing bearer token"), (wrong.to_vec(), "wrong bearer token")] {
        let mut a = vec!["submit".to_owned(), ci.to_str().unwrap().to_owned()];
        a.extend(args);
        let o = c.cli(&a.iter().map(String::as_str).collect::<Vec<_>>());
        assert_eq!(o.status.code(), Some(2));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("Unauthenticated") || err.contains(needle), "{err}");
    }

    let bad = dir.join("bad.toml");
    std::fs::write(&bad, std::fs::read_to_string(&ci).unwrap().replace("[0.0, 0.015]", "[0.0, -0.015]")).unwrap();
    let o = c.cli(&["submit", bad.to_str().unwrap(), &token[0], &token[1]]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("w_j[1]"), "{err}");

    // Sizes that once made the coordinator (or every worker) abort on
    // allocation are refused at the door, with the limit named.
    let text = std::fs::read_to_string(&ci).unwrap();
    let seeds = text.lines().find(|l| l.starts_with("seeds")).unwrap().to_owned();
    for (edit, needle) in [
        (text.replace(&seeds, "seeds = 1000000000"), "limit is 100000"),
        (format!("{text}\n[ddpg]\nhidden = [100000000, 100000000]\n"), "ddpg.hidden"),
        (text.replace("name = \"ci\"", &format!("name = \"{}\"", "n".repeat(300))), "limit is 200"),
    ] {
        std::fs::write(&bad, edit).unwrap();
        let o = c.cli(&["submit", bad.to_str().unwrap(), &token[0], &token[1]]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.code() == Some(2) && err.contains(needle), "{err}");
    }

    // Refusals that quote a huge line, a deep nesting or a huge key fit
    // the gRPC header that carries them: the field, not "h2 protocol
    // error" (exit 1).
    let list = vec!["0.001"; 4000].join(",");
    for (edit, needle) in [
        (text.replace("[0.0, 0.015]", &format!("[{list}, 0.0x1]")), "TOML parse error at line"),
        (format!("{text}\nx = {}\n", "[".repeat(200_000)), "TOML parse error at line"),
        (format!("{text}\n{} = 1\n", "k".repeat(30_000)), "(30000 characters)"),
    ] {
        std::fs::write(&bad, edit).unwrap();
        let o = c.cli(&["submit", bad.to_str().unwrap(), &token[0], &token[1]]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.code() == Some(2) && err.contains(needle), "{err}");
        assert!(err.len() < 2048, "{} bytes: {err}", err.len());
    }

    let huge = dir.join("huge.toml");
    std::fs::write(&huge, format!("# {}\n", "x".repeat(70 << 20))).unwrap();
    let o = c.cli(&["submit", huge.to_str().unwrap(), &token[0], &token[1]]);
    assert!(!o.status.success(), "a 70 MB request is rejected");

    let o = c.cli(&["status", "--json", &token[0], &token[1]]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let status: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(status["sweeps"].as_array().unwrap().len(), 0, "nothing was stored: {status}");

    // Read-only commands never make a store where there is none.
    for path in [dir.join("no-such-dir"), dir.join("empty")] {
        let _ = std::fs::create_dir(dir.join("empty"));
        let o = Command::new(COORDINATOR).args(["status", "--data", path.to_str().unwrap()]).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("holds no coordinator store"), "{err}");
    }
    assert!(!dir.join("no-such-dir").exists() && std::fs::read_dir(dir.join("empty")).unwrap().next().is_none());

    // A bare host:port is plaintext gRPC; nothing listening gets a hint,
    // and each cause is said once.
    let bare = c.url.trim_start_matches("http://").to_owned();
    let o = Command::new(COORDINATOR).args(["status", "--coordinator", &bare, &token[0], &token[1]]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = Command::new(COORDINATOR).args(["status", "--coordinator", "127.0.0.1:1"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("hint: nothing is listening there: start `coordinator serve`"), "{err}");
    assert_eq!(err.matches("tcp connect error").count(), 1, "{err}");
    // A refusal prints the coordinator's message as it wrote it.
    std::fs::write(&bad, std::fs::read_to_string(&ci).unwrap().replace("[0.0, 0.015]", "[0.0, -0.015]")).unwrap();
    let o = c.cli(&["submit", bad.to_str().unwrap(), &token[0], &token[1]]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.lines().any(|l| l.starts_with("error: sweep file: `w_j[1]`")), "{err}");
    assert!(!err.contains("message: \""), "{err}");
    // The same file exits 2 under `sweep` too, and makes no data directory.
    let local = dir.join("local");
    let o = Command::new(COORDINATOR)
        .args(["sweep", bad.to_str().unwrap(), "--data", local.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!local.exists());

    // `export` offers only the formats it writes: a table is refused by the
    // flag parser (exit 2, the choices named), not after the query.
    let o = Command::new(COORDINATOR).args(["export", "--format", "table", "--data", "x"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(2) && err.contains("[possible values: csv, json]"), "{err}");

    // A stray directory is refused as a data directory.
    let stray = dir.join("stray");
    std::fs::create_dir_all(&stray).unwrap();
    std::fs::write(stray.join("notes.txt"), "mine").unwrap();
    let o = Command::new(COORDINATOR)
        .args(["serve", "--listen", "127.0.0.1:0", "--data", stray.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a coordinator data directory"));
    assert_eq!(std::fs::read_to_string(stray.join("notes.txt")).unwrap(), "mine");
}

#[test]
fn tls_with_a_token_serves_https_and_health_and_refuses_plaintext() {
    let tmp_dir = tmp("tls");
    let dir = tmp_dir.path();
    // A CA and a leaf certificate for localhost signed by it (rustls
    // refuses a self-signed CA certificate as the server's own).
    std::fs::write(dir.join("ext"), "subjectAltName=DNS:localhost,IP:127.0.0.1\n").unwrap();
    let d = |f: &str| dir.join(f).to_str().unwrap().to_owned();
    let steps: [Vec<String>; 3] = [
        [
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "1",
            "-subj",
            "/CN=test-ca",
            "-keyout",
            &d("ca.key"),
            "-out",
            &d("ca.pem"),
        ]
        .map(str::to_owned)
        .to_vec(),
        [
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-subj",
            "/CN=localhost",
            "-keyout",
            &d("key.pem"),
            "-out",
            &d("req.csr"),
        ]
        .map(str::to_owned)
        .to_vec(),
        [
            "x509",
            "-req",
            "-days",
            "1",
            "-CAcreateserial",
            "-in",
            &d("req.csr"),
            "-CA",
            &d("ca.pem"),
            "-CAkey",
            &d("ca.key"),
            "-out",
            &d("cert.pem"),
            "-extfile",
            &d("ext"),
        ]
        .map(str::to_owned)
        .to_vec(),
    ];
    for args in steps {
        let ok = Command::new("openssl").args(&args).stderr(Stdio::null()).stdout(Stdio::null()).status();
        assert!(ok.expect("openssl runs").success(), "openssl {args:?}");
    }
    std::fs::write(dir.join("token"), "t0ken").unwrap();
    let p = |f: &str| dir.join(f).to_str().unwrap().to_owned();
    let c = Coordinator::start(
        &dir.join("data"),
        0,
        &["--token-file", &p("token"), "--tls-cert", &p("cert.pem"), "--tls-key", &p("key.pem")],
    );
    let https = format!("https://localhost:{}", c.port);
    let ci = root().join("examples/ci.toml");
    let o = Command::new(COORDINATOR)
        .args(["submit", ci.to_str().unwrap(), "--coordinator", &https, "--tls-ca", &p("ca.pem")])
        .args(["--token-file", &p("token")])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // A worker trusts the CA it is given, and runs the sweep over TLS.
    let worker = |extra: &[&str], log: &str| {
        Command::new(worker_bin())
            .args(["join", "--coordinator", &https, "--token-file", &p("token"), "--work-dir", &p("work")])
            .args(extra)
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join(log)).unwrap())
            .spawn()
            .unwrap()
    };
    // Without the CA, the system's roots do not know it: a certificate
    // error is final, not retried.
    let mut untrusting = worker(&[], "untrusting.log");
    let mut status = None;
    wait_until("a worker without the CA to give up", Duration::from_secs(60), || {
        status = untrusting.try_wait().unwrap();
        status.is_some()
    });
    let log = std::fs::read_to_string(dir.join("untrusting.log")).unwrap();
    assert!(!status.unwrap().success() && log.contains("certificate"), "{log}");
    let mut trusting = worker(&["--tls-ca", &p("ca.pem")], "trusting.log");
    exited_ok(&mut trusting, Duration::from_secs(300));
    let done = Command::new(COORDINATOR)
        .args(["status", "--json", "--coordinator", &https, "--tls-ca", &p("ca.pem"), "--token-file", &p("token")])
        .output()
        .unwrap();
    let done: Value = serde_json::from_slice(&done.stdout).unwrap();
    assert_eq!(done["counts"]["succeeded"], 4, "{done}");
    // Plain HTTP/2 against the TLS port does not get through.
    let plain = Command::new(COORDINATOR)
        .args(["status", "--coordinator", &format!("http://127.0.0.1:{}", c.port), "--token-file", &p("token")])
        .output()
        .unwrap();
    assert!(!plain.status.success());

    // The standard health service answers without a token (for probes).
    let health =
        Command::new(COORDINATOR).args(["health", "--coordinator", &https, "--tls-ca", &p("ca.pem")]).output().unwrap();
    assert!(health.status.success(), "{}", String::from_utf8_lossy(&health.stderr));
    assert!(String::from_utf8_lossy(&health.stdout).contains("SERVING"));

    // An HTTP/1.1-only client over TLS (as Python's urllib under
    // pandas.read_csv offers ALPN `http/1.1` alone) gets the JSON API.
    let sweep = String::from_utf8_lossy(&o.stdout).split_whitespace().nth(1).unwrap().to_owned();
    let script = format!(
        "import http.client, ssl\nctx = ssl.create_default_context(cafile={ca:?})\nctx.set_alpn_protocols(['http/1.1'])\nc = http.client.HTTPSConnection('localhost', {port}, context=ctx)\nc.request('GET', '/api/v1/sweeps/{sweep}/export.csv', headers={{'Authorization': 'Bearer t0ken'}})\nr = c.getresponse()\nprint(c.sock.selected_alpn_protocol(), r.status, r.getheader('Strict-Transport-Security'), r.getheader('X-Content-Type-Options'))\nprint(r.read().decode())",
        ca = p("ca.pem"),
        port = c.port
    );
    let py = Command::new("python3").args(["-c", &script]).output().expect("python3 runs");
    let out = String::from_utf8_lossy(&py.stdout);
    assert!(py.status.success(), "{out}{}", String::from_utf8_lossy(&py.stderr));
    let mut lines = out.lines();
    // Over TLS, the API also says HSTS (a year) beside `nosniff`.
    assert_eq!(lines.next(), Some("http/1.1 200 max-age=31536000 nosniff"), "{out}");
    assert!(lines.next().is_some_and(|l| l.starts_with("sweep_id,")), "{out}");
    assert_eq!(lines.filter(|l| !l.is_empty()).count(), 4, "one row per run: {out}");

    // Without a token, a non-loopback address is refused.
    let o = Command::new(COORDINATOR).args(["serve", "--listen", "0.0.0.0:0", "--data", &p("data2")]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--token-file"));
}

#[test]
fn sigterm_checkpoints_and_releases_and_the_job_resumes_elsewhere() {
    let tmp_dir = tmp("sigterm");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    assert!(c.cli(&["submit", long_sweep(dir).to_str().unwrap()]).status.success());
    // Held mid-training when the signal comes: the stop ends the pause.
    let pauses = Pauses::new(dir);
    let mut a = join_with(&c.url, &dir.join("wa"), &dir.join("a.log"), &pauses.env("3000"));
    pauses.wait("the job held mid-training", 1);
    wait_until("progress", Duration::from_secs(120), || step_of(&c) >= 3000);
    signal(a.id() as libc::pid_t, libc::SIGTERM);
    exited_ok(&mut a, Duration::from_secs(60));
    let status = c.status();
    assert_eq!(job_field(&status, "state")[0], "queued", "released, not failed: {status}");
    let mut b = join(&c.url, &dir.join("wb"), &dir.join("b.log"));
    exited_ok(&mut b, Duration::from_secs(300));
    let log = std::fs::read_to_string(dir.join("b.log")).unwrap();
    assert!(log.contains("resuming from the coordinator's checkpoint"), "{log}");
    assert_long_sweep_matches_worker_train(c);
}

#[test]
fn a_worker_that_never_reached_its_coordinator_stops_on_sigterm_and_gives_up_in_time() {
    let tmp_dir = tmp("unreached");
    let dir = tmp_dir.path();
    // A port with nobody listening.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let url = format!("http://127.0.0.1:{port}");
    let spawn = |extra: &[&str]| {
        Command::new(worker_bin())
            .args(["join", "--coordinator", &url, "--work-dir", dir.join("w").to_str().unwrap()])
            .args(extra)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    // With --wait (no deadline) and without (a 2-minute one), SIGTERM
    // while registering stops the worker at once.
    for flags in [&["--wait"][..], &[][..]] {
        let mut waiting = spawn(flags);
        // Once it is retrying, stop it.
        let (tx, rx) = std::sync::mpsc::channel();
        let stderr = waiting.stderr.take().unwrap();
        std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
                if line.contains("retrying") {
                    let _ = tx.send(());
                }
            }
        });
        rx.recv_timeout(Duration::from_secs(60)).expect("the worker retries registering");
        signal(waiting.id() as libc::pid_t, libc::SIGTERM);
        let mut status = None;
        wait_until("the worker to exit on SIGTERM", Duration::from_secs(10), || {
            status = waiting.try_wait().unwrap();
            status.is_some()
        });
        assert!(status.unwrap().success(), "{flags:?}: {status:?}");
    }

    let impatient = spawn(&["--register-timeout", "1s"]).wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&impatient.stderr);
    assert!(!impatient.status.success() && err.contains(&url) && err.contains("could not reach"), "{err}");
}

#[test]
fn serve_refuses_bad_tls_and_busy_ports_before_touching_the_store_and_stops_cleanly_on_sigterm() {
    let tmp_dir = tmp("serve");
    let dir = tmp_dir.path();
    let p = |f: &str| dir.join(f).to_str().unwrap().to_owned();
    std::fs::write(dir.join("cert.pem"), "not a certificate").unwrap();
    std::fs::write(dir.join("key.pem"), "not a key").unwrap();
    let bad_tls = Command::new(COORDINATOR)
        .args(["serve", "--listen", "127.0.0.1:0", "--data", &p("data")])
        .args(["--tls-cert", &p("cert.pem"), "--tls-key", &p("key.pem")])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bad_tls.stderr);
    assert!(!bad_tls.status.success() && err.contains("TLS identity") && !err.contains("listening"), "{err}");
    assert!(!dir.join("data").exists(), "no store was created");

    let busy = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = busy.local_addr().unwrap().to_string();
    let in_use = Command::new(COORDINATOR).args(["serve", "--listen", &addr, "--data", &p("data")]).output().unwrap();
    let err = String::from_utf8_lossy(&in_use.stderr);
    assert!(!in_use.status.success() && err.contains(&format!("binding {addr}")), "{err}");
    assert!(!dir.join("data").exists(), "no store was created");

    let mut c = Coordinator::start(&dir.join("data"), 0, &[]);
    assert!(c.cli(&["submit", root().join("examples/ci.toml").to_str().unwrap()]).status.success());
    signal(c.child.id() as libc::pid_t, libc::SIGTERM);
    let mut status = None;
    wait_until("serve to stop on SIGTERM", Duration::from_secs(20), || {
        status = c.child.try_wait().unwrap();
        status.is_some()
    });
    assert!(status.unwrap().success(), "a graceful stop exits 0: {status:?}");
    assert_eq!(export(&c.data).len(), 0, "the store opens again, the sweep in it");
    let o = Command::new(COORDINATOR).args(["status", "--data", &p("data")]).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("queued 4"), "{}", String::from_utf8_lossy(&o.stdout));
}

#[test]
fn delete_removes_a_sweep_and_an_unknown_one_is_refused() {
    let tmp_dir = tmp("delete");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    let submitted = c.cli(&["submit", root().join("examples/ci.toml").to_str().unwrap()]);
    let out = String::from_utf8_lossy(&submitted.stdout).to_string();
    let id = out.split_whitespace().nth(1).unwrap().to_owned();
    let o = c.cli(&["delete", &id]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(String::from_utf8_lossy(&o.stdout), format!("sweep {id} deleted: 4 jobs\n"));
    let status = c.status();
    assert!(status["sweeps"].as_array().unwrap().is_empty() && status["jobs"].as_array().unwrap().is_empty());
    let again = c.cli(&["delete", &id]);
    assert_eq!(again.status.code(), Some(2), "{}", String::from_utf8_lossy(&again.stderr));
    assert!(String::from_utf8_lossy(&again.stderr).contains(&format!("unknown sweep `{id}`")));
}

/// Inputs read without a bound, or refused as a failure rather than as
/// the user's mistake, before: each is refused with exit 2 and named,
/// reading no further than its limit.
#[test]
fn unbounded_files_and_impossible_flags_are_refused_as_given() {
    let tmp_dir = tmp("bounds");
    let dir = tmp_dir.path();
    let run = |args: &[&str]| {
        let o = Command::new(COORDINATOR).args(args).output().unwrap();
        (o.status.code(), String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let (code, err) = run(&["submit", "/dev/zero", "--coordinator", "http://127.0.0.1:9"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("/dev/zero is over 1048576 bytes, the limit of a sweep file"), "{err}");
    let latin1 = dir.join("latin1.toml");
    std::fs::write(&latin1, b"name = \"caf\xe9\"\nw_j = [0.0]\nseeds = 1\n").unwrap();
    let (code, err) = run(&["sweep", latin1.to_str().unwrap(), "--data", dir.join("d").to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("is not UTF-8 text (byte 11)"), "{err}");
    assert!(!dir.join("d").exists(), "nothing made for a refused file");
    let data = dir.join("data");
    let (code, err) = run(&["serve", "--listen", "127.0.0.1:0", "--data", data.to_str().unwrap(), "--lease-ttl", "0s"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("--lease-ttl must be at least 100ms"), "{err}");
    let (code, err) =
        run(&["serve", "--listen", "127.0.0.1:0", "--data", data.to_str().unwrap(), "--token-file", "/dev/zero"]);
    assert_ne!(code, Some(0), "{err}");
    assert!(err.contains("token file /dev/zero: over 4096 bytes"), "{err}");
    std::fs::write(dir.join("token"), "s3cr\u{e9}t\n").unwrap();
    let (code, err) = run(&["serve", "--listen", "127.0.0.1:0", "--data", data.to_str().unwrap(), "--token-file"]
        .into_iter()
        .chain([dir.join("token").to_str().unwrap()])
        .collect::<Vec<_>>());
    assert_ne!(code, Some(0), "{err}");
    assert!(err.contains("only visible ASCII"), "{err}");
    assert!(!data.exists(), "serve refused before it made a store");
}
