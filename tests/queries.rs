//! The result queries (`pareto`, `export`, `compare`, `plot`) on a stored
//! sweep, read from a data directory and from a running coordinator, and
//! the one-command local sweep with its interruption and resume.

use std::process::{Command, Stdio};
use std::time::Duration;

use coordinator::fixture::{self, Fixture};
use coordinator::output::report::{export_columns, PARETO_COLUMNS};
use serde_json::Value;

use crate::util::{
    announced_and_kept, export, in_a_terminal, reference, root, signal, tmp, wait_until, Coordinator, Pauses,
    CI_BUDGETS, COORDINATOR,
};

fn ok(args: &[&str]) -> String {
    let o = Command::new(COORDINATOR).args(args).output().unwrap();
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

/// Width and height from a PNG's IHDR chunk, after checking its signature.
fn png_size(bytes: &[u8]) -> (u32, u32) {
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "not a PNG");
    assert_eq!(&bytes[12..16], b"IHDR");
    let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    (be(&bytes[16..20]), be(&bytes[20..24]))
}

#[test]
fn pareto_export_compare_and_plot_read_a_partly_finished_stored_sweep() {
    let tmp_dir = tmp("queries");
    let dir = tmp_dir.path();
    let data = dir.join("data");
    let fx = Fixture {
        grid: vec![0.0, 0.00075, 0.015],
        seeds: 3,
        records: 400,
        trace_rows: 120,
        pending: 1,
        diverged: 1,
        history: Default::default(),
    };
    fixture::write(&data, &fx).unwrap();
    let d = data.to_str().unwrap();

    let json: Value = serde_json::from_str(&ok(&["pareto", "--format", "json", "--data", d])).unwrap();
    assert_eq!(json["schema"], "mergesweep.pareto/1");
    assert_eq!(json["complete"], false);
    let groups = json["groups"].as_array().unwrap();
    assert_eq!(groups.len(), 3);
    // Job order is w_j-major: the last job pending, the one before diverged.
    assert_eq!((groups[2]["succeeded"].as_u64(), groups[2]["diverged"].as_u64()), (Some(1), Some(1)));
    assert_eq!(groups[2]["pending"], 1);
    let c = &groups[0]["metrics"]["collision_rate"];
    for key in ["n", "mean", "median", "iqm", "std", "min", "max", "mean_ci", "iqm_ci"] {
        assert!(!c[key].is_null(), "{key} missing in {c}");
    }
    assert!(c["iqm_ci"]["lo"].as_f64() <= c["iqm"].as_f64() && c["iqm"].as_f64() <= c["iqm_ci"]["hi"].as_f64());
    let names: Vec<&str> = json["attainment"].as_array().unwrap().iter().map(|s| s["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["best", "q25", "median", "q75", "worst"]);
    assert_eq!(json["seed_fronts"].as_array().unwrap().len(), 3);

    let csv = ok(&["pareto", "--format", "csv", "--data", d]);
    let mut lines = csv.lines();
    assert_eq!(lines.next().unwrap(), PARETO_COLUMNS.join(","));
    assert_eq!(lines.clone().filter(|l| l.starts_with("summary,")).count(), 3 * 11);
    assert!(lines.any(|l| l.starts_with("attainment,")));

    let table = ok(&["pareto", "--data", d]);
    assert!(table.contains("partial") && table.contains("1 pending") && table.contains("1 diverged"), "{table}");
    // On a terminal the table fits its width; asked-for metrics come in
    // their order; an unknown one is refused as bad input.
    let mut on_tty = Command::new(COORDINATOR);
    on_tty.args(["pareto", "--data", d]).env("COLUMNS", "90");
    let fit = String::from_utf8(in_a_terminal(&mut on_tty)).unwrap().replace("\r\n", "\n");
    let rows: Vec<&str> = fit.lines().skip(3).take_while(|l| !l.starts_with("front")).collect();
    assert!(rows.iter().all(|l| l.chars().count() <= 90) && fit.contains("left out to fit 90 columns"), "{fit}");
    let picked = ok(&["pareto", "--metrics", "stop_rate,collision_rate", "--data", d]);
    let header = picked.lines().nth(3).unwrap();
    assert!(header.contains(" stop_rate ") && header.find("stop_rate") < header.find("collision_rate"), "{picked}");
    assert!(!header.contains("avg_jerk"), "{header}");
    let bad = Command::new(COORDINATOR).args(["pareto", "--metrics", "jerk", "--data", d]).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown metric `jerk`; one of: collision_rate,"));
    assert!(table.contains("attainment surfaces over 3 seed fronts"), "{table}");

    let export = ok(&["export", "--format", "csv", "--data", d]);
    assert_eq!(export.lines().next().unwrap(), export_columns().join(","));
    assert_eq!(export.lines().count(), 1 + 9);
    assert_eq!(export.lines().filter(|l| l.contains(",pending,")).count(), 1);
    // How each run ran: the fixture leases every job at 1 ms and records
    // job i's result 90 + i seconds later, on its one worker of host
    // "fixture".
    let rows: Value = serde_json::from_str(&ok(&["export", "--format", "json", "--data", d])).unwrap();
    let first = &rows[0];
    let ran = |k: &str| first[k].clone();
    assert_eq!((ran("train_steps"), ran("test_steps"), ran("attempts")), (1000.into(), 300000.into(), 1.into()));
    assert_eq!(
        (ran("host"), ran("wall_seconds"), ran("settings")),
        ("fixture".into(), 90.0.into(), serde_json::json!({}))
    );
    assert_eq!(rows[5]["wall_seconds"], 95.0);
    let worker = first["worker"].as_str().unwrap();
    let row = export.lines().nth(1).unwrap();
    assert!(row.contains(&format!(",1000,300000,1,{worker},fixture,90,")), "{row}");
    // `jobs` keeps who ran a finished job, and for how long.
    let jobs = ok(&["jobs", "--data", d]);
    let job0 = jobs.lines().nth(1).unwrap();
    assert!(job0.contains(" succeeded ") && job0.contains(worker) && job0.ends_with(" 0h01m30s"), "{jobs}");

    let p = ok(&["compare", "--metric", "avg_jerk", "0.015", "0", "--data", d]);
    assert!(p.starts_with("P(avg_jerk at w_j 0.015 < at w_j 0) = "), "{p}");
    let bad = Command::new(COORDINATOR).args(["compare", "--metric", "nope", "0", "0", "--data", d]).output().unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("unknown metric `nope`"));
    let bad = Command::new(COORDINATOR).args(["pareto", "--sweep", "zzz", "--data", d]).output().unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("unknown sweep `zzz`"));

    let out = dir.join("plots");
    let files = ok(&["plot", "--out", out.to_str().unwrap(), "--data", d]);
    for name in ["metrics", "pareto", "training", "episode-0", "episode-1", "episode-2"] {
        assert!(files.contains(&format!("{name}.svg")) && files.contains(&format!("{name}.png")), "{files}");
        let svg = std::fs::read_to_string(out.join(format!("{name}.svg"))).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>") && svg.contains("<text"), "{name}.svg");
        let (w, h) = png_size(&std::fs::read(out.join(format!("{name}.png"))).unwrap());
        assert!(w >= 500 && h >= 400, "{name}.png is {w}x{h}");
    }
    assert_eq!(png_size(&std::fs::read(out.join("metrics.png")).unwrap()), (1500, 1200));

    // A running coordinator answers the same queries over gRPC, identically.
    let c = Coordinator::start(&data, 0, &[]);
    let over_rpc = c.cli(&["pareto", "--format", "json"]);
    assert!(over_rpc.status.success(), "{}", String::from_utf8_lossy(&over_rpc.stderr));
    assert_eq!(serde_json::from_slice::<Value>(&over_rpc.stdout).unwrap(), json);
    let rpc_plot = c.cli(&["plot", "--out", dir.join("rpc-plots").to_str().unwrap()]);
    assert!(rpc_plot.status.success(), "{}", String::from_utf8_lossy(&rpc_plot.stderr));
    assert_eq!(
        std::fs::read(dir.join("rpc-plots/training.svg")).unwrap(),
        std::fs::read(out.join("training.svg")).unwrap()
    );
}

#[test]
fn status_shows_each_sweep_and_watching_in_a_terminal_redraws_in_place() {
    let tmp_dir = tmp("watch");
    let data = tmp_dir.path().join("data");
    let fx = |grid: Vec<f64>, pending| Fixture {
        grid,
        seeds: 2,
        records: 10,
        trace_rows: 10,
        pending,
        diverged: 0,
        history: Default::default(),
    };
    fixture::write(&data, &fx(vec![0.0, 0.015], 0)).unwrap();
    let d = data.to_str().unwrap();
    // Done: watching prints one frame and exits; on a terminal, that frame
    // starts by homing the cursor and clearing the screen.
    let frame = in_a_terminal(Command::new(COORDINATOR).args(["status", "--watch", "--data", d]));
    let frame = String::from_utf8(frame).unwrap();
    assert!(frame.starts_with("\x1b[H\x1b[2Jsweep "), "{frame:?}");
    let piped = ok(&["status", "--watch", "--data", d]);
    assert!(piped.starts_with("sweep ") && !piped.contains('\x1b'), "{piped:?}");
    assert!(
        piped.contains("\n  jobs: queued 0, leased 0, succeeded 4,") && piped.ends_with("workers alive: 0\n"),
        "{piped}"
    );

    // A second sweep gets its own block rather than a sum, and open jobs
    // with no worker alive get a hint rather than an eta.
    fixture::write(&data, &fx(vec![0.0, 0.00075, 0.015], 1)).unwrap();
    let text = ok(&["status", "--data", d]);
    let blocks: Vec<&str> = text.split("sweep ").skip(1).collect();
    assert_eq!(blocks.len(), 2, "{text}");
    let jobs = |b: &str| b.lines().nth(1).unwrap_or_default().to_owned();
    let mut counts: Vec<String> = blocks.iter().map(|b| jobs(b)).collect();
    counts.sort();
    assert_eq!(
        counts,
        [
            "  jobs: queued 0, leased 0, succeeded 4, failed 0, diverged 0",
            "  jobs: queued 1, leased 0, succeeded 5, failed 0, diverged 0"
        ],
        "{text}"
    );
    assert!(text.ends_with("workers alive: 0; no workers, so no eta: open jobs wait for `worker join`\n"), "{text}");
}

/// Starts `coordinator sweep` with `env` added (a [`Pauses::env`]),
/// returning the child and its coordinator URL.
/// A local sweep of `file` on `data`: the child, its coordinator's URL,
/// and its stderr once it exits.
fn local_sweep(
    file: &str,
    data: &std::path::Path,
    env: &[(&str, String)],
) -> (std::process::Child, String, std::thread::JoinHandle<String>) {
    let mut child = Command::new(COORDINATOR)
        .args(["sweep", file, "--local-workers", "2", "--lease-ttl", "2s", "--reps", "2000", "--data"])
        .arg(data)
        .envs(env.iter().map(|(k, v)| (k, v)))
        .env("RAYON_NUM_THREADS", "1")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (url, stderr) = announced_and_kept(child.stderr.take().unwrap(), "local coordinator on ");
    (child, url, stderr)
}

#[test]
fn the_local_sweep_runs_ci_toml_stops_on_ctrl_c_and_resumes_to_the_same_results() {
    let tmp_dir = tmp("local");
    let dir = tmp_dir.path();
    let data = dir.join("data");
    let ci = root().join("examples/ci.toml");
    let ci = ci.to_str().unwrap();

    // Interrupt once a checkpoint exists, as Ctrl-C would: the local
    // workers hold their jobs at their first progress report (the stop
    // ends the pause), so the sweep is mid-way however fast they train.
    let pauses = Pauses::new(dir);
    let (child, url, _) = local_sweep(ci, &data, &pauses.env("every"));
    let held = pauses.wait("a job held mid-training", 1).remove(0).step;
    wait_until("a job to pass its first checkpoint", Duration::from_secs(300), || {
        let o = Command::new(COORDINATOR).args(["status", "--json", "--coordinator", &url]).output().unwrap();
        let s: Value = serde_json::from_slice(&o.stdout).unwrap_or(Value::Null);
        s["jobs"].as_array().is_some_and(|j| j.iter().any(|j| j["step"].as_u64() >= Some(held)))
    });
    signal(child.id() as libc::pid_t, libc::SIGINT);
    let first = child.wait_with_output().unwrap();
    let code = first.status.code();
    // 130: interrupted (held mid-way, the sweep cannot have finished).
    assert_eq!(code, Some(130), "exit {code:?}");

    let (child, _, _) = local_sweep(ci, &data, &[]);
    let done = child.wait_with_output().unwrap();
    assert!(done.status.success(), "exit {:?}", done.status);
    let table = String::from_utf8(done.stdout).unwrap();
    assert!(table.contains("4 runs, 4 succeeded") && table.contains("attainment surfaces"), "{table}");
    for f in ["metrics.png", "pareto.svg", "training.png", "episode-1.svg"] {
        assert!(data.join("plots").join(f).exists(), "{f} missing");
    }
    // A third run has nothing left to do and prints the same table.
    let (child, _, _) = local_sweep(ci, &data, &[]);
    let again = child.wait_with_output().unwrap();
    assert_eq!(String::from_utf8(again.stdout).unwrap(), table);

    // Interrupted and resumed, every run equals an uninterrupted `worker train`.
    let rows = export(&data.join("store"));
    assert_eq!(rows.len(), 4);
    for (w_j, seed, metrics) in rows {
        assert_eq!(metrics, reference(&w_j.to_string(), &seed.to_string(), CI_BUDGETS), "w_j {w_j} seed {seed}");
    }
}

/// A reader that stops early (`coordinator sweep FILE | head -2`) used to
/// make `print!` panic (exit 101) at the table, before the figures. Now
/// the output ends quietly: the sweep stores every result, draws its
/// figures and exits 0, and so does a query into a closed pipe.
#[test]
fn a_local_sweep_whose_reader_closes_the_pipe_still_finishes_and_exits_0() {
    let tmp_dir = tmp("closed-pipe");
    let data = tmp_dir.path().join("data");
    let ci = root().join("examples/ci.toml");
    let (mut child, _, stderr) = local_sweep(ci.to_str().unwrap(), &data, &[]);
    drop(child.stdout.take());
    let done = child.wait_with_output().unwrap();
    let err = stderr.join().unwrap();
    assert!(done.status.success(), "exit {:?}: {err}", done.status);
    assert!(!err.contains("panicked"), "{err}");
    assert!(data.join("plots/pareto.svg").exists(), "no figures: {err}");
    assert_eq!(export(&data).len(), 4);
    // Its stderr is no terminal either: lines of progress instead of bars,
    // one as it starts and one as it ends (30 s apart by default).
    let lines: Vec<&str> = err.lines().filter(|l| l.contains(" runs done, ")).collect();
    let (first, last) = (lines.first().copied().unwrap_or_default(), lines.last().copied().unwrap_or_default());
    assert!(first.starts_with("20") && first.contains("Z sweep ") && first.contains(": 0/4 runs done"), "{err}");
    assert!(last.contains(": 4/4 runs done, 0 running; 100.0% of ") && last.ends_with(" steps/s; done"), "{err}");

    let mut jobs = Command::new(COORDINATOR)
        .args(["jobs", "--data"])
        .arg(&data)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(jobs.stdout.take());
    let o = jobs.wait_with_output().unwrap();
    assert!(o.status.success(), "jobs into a closed pipe: {:?} {}", o.status, String::from_utf8_lossy(&o.stderr));
}

/// The ids that `download --help` and the docs' examples name are those
/// `examples/ci.toml` really gets (ids are content hashes, the same on every
/// machine), so that a user can paste them.
#[test]
fn the_help_and_the_docs_name_the_ids_examples_ci_toml_gets() {
    let tmp_dir = tmp("ids");
    let c = Coordinator::start(&tmp_dir.path().join("data"), 0, &[]);
    let o = c.cli(&["submit", root().join("examples/ci.toml").to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sweep = String::from_utf8(o.stdout).unwrap().split_whitespace().nth(1).unwrap().to_owned();
    let runs = c.run_ids(&sweep, &[]);
    let help = Command::new(COORDINATOR).args(["download", "--help"]).output().unwrap();
    let help = String::from_utf8(help.stdout).unwrap();
    let named: Vec<&str> = help
        .lines()
        .filter_map(|l| l.trim().strip_prefix("coordinator download ")?.split_whitespace().next())
        .collect();
    assert!(!named.is_empty(), "{help}");
    for id in named {
        assert!(runs.iter().any(|r| r == id), "`download --help` names {id}, not a run of ci.toml: {runs:?}");
    }
    for doc in ["docs/http-api.md", "docs/guide.md"] {
        let text = std::fs::read_to_string(root().join(doc)).unwrap();
        assert!(text.contains(&sweep) && text.contains(&runs[0]), "{doc} names other ids than {sweep} and {}", runs[0]);
    }
}

/// A store of the format before this build's: the read-only queries refuse
/// it (exit 2) and name `coordinator migrate`, which upgrades it in place;
/// then every query answers as it did before the marker was set back.
#[test]
fn a_store_of_the_earlier_format_is_refused_by_queries_until_migrate_upgrades_it() {
    let tmp_dir = tmp("migrate");
    let data = tmp_dir.path().join("data");
    let fx = Fixture {
        grid: vec![0.0, 0.015],
        seeds: 2,
        records: 50,
        trace_rows: 20,
        pending: 0,
        diverged: 0,
        history: Default::default(),
    };
    fixture::write(&data, &fx).unwrap();
    let d = data.to_str().unwrap();
    let before = [ok(&["pareto", "--format", "json", "--data", d]), ok(&["export", "--data", d])];
    assert!(ok(&["migrate", "--data", d]).contains("format mergesweep-coordinator/2 already: nothing to do"));
    {
        // As the release before the bump marked its stores.
        let db = sled::open(&data).unwrap();
        db.open_tree("meta").unwrap().insert("format", "mergesweep-coordinator/1").unwrap();
        db.flush().unwrap();
    }
    let refused = Command::new(COORDINATOR).args(["status", "--data", d]).output().unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(2), "{err}");
    assert!(
        err.contains("mergesweep-coordinator/1") && err.contains(&format!("coordinator migrate --data {d}")),
        "{err}"
    );
    let upgraded = ok(&["migrate", "--data", d]);
    assert!(upgraded.starts_with(&format!("upgraded {d} to format mergesweep-coordinator/2")), "{upgraded}");
    let after = [ok(&["pareto", "--format", "json", "--data", d]), ok(&["export", "--data", d])];
    assert_eq!(before, after);
}

/// `status` and `jobs` over gRPC gather every page of a sweep at the run
/// limit (20 pages of 5,000): pages come in the sweep's grid order, not in
/// the order of the ids, which the client once compared and so refused
/// every sweep past two pages.
#[test]
fn status_and_jobs_gather_every_page_of_a_sweep_at_the_run_limit() {
    let tmp_dir = tmp("pages");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    let w_j: Vec<String> = (0..100).map(|i| format!("{:?}", f64::from(i) * 1e-4)).collect();
    let file = dir.join("limit.toml");
    let text = format!(
        "name = \"limit\"\nw_j = [{}]\nseeds = 1000\ntrain_steps = 1\ntest_steps = 1\ncheckpoint_every = 1\n",
        w_j.join(", ")
    );
    std::fs::write(&file, text).unwrap();
    let o = c.cli(&["submit", file.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let status = c.status();
    let ids: Vec<&str> = status["jobs"].as_array().unwrap().iter().map(|j| j["job_id"].as_str().unwrap()).collect();
    assert_eq!(ids.len(), 100_000);
    let distinct: std::collections::HashSet<&str> = ids.iter().copied().collect();
    assert_eq!(distinct.len(), 100_000, "a job listed twice");
    let o = c.cli(&["jobs", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let jobs: Vec<Value> = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(jobs.len(), 100_000);
}

#[test]
fn a_local_sweep_listens_where_asked_on_loopback_only() {
    let tmp_dir = tmp("listen");
    let dir = tmp_dir.path();
    let ci = root().join("examples/ci.toml");
    let run = |listen: &str| {
        Command::new(COORDINATOR)
            .args(["sweep", ci.to_str().unwrap(), "--listen", listen, "--reps", "200", "--data"])
            .arg(dir.join("data"))
            .env("RAYON_NUM_THREADS", "1")
            .output()
            .unwrap()
    };
    let o = run("0.0.0.0:0");
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("is not a loopback address"), "{o:?}");
    // A port in use is named.
    let busy = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let taken = busy.local_addr().unwrap().to_string();
    let o = run(&taken);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains(&format!("binding --listen {taken}")), "{o:?}");
    // A free port, asked for: the coordinator and its dashboard are there.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let o = run(&format!("127.0.0.1:{port}"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(&format!("dashboard on http://127.0.0.1:{port}/")), "{err}");
    drop(busy);
}
