//! A seeded chaos run: one sweep under at least 20 worker SIGKILLs and 5
//! coordinator SIGKILLs, each at a random point of its progress (the points
//! drawn from a fixed seed, so a failure replays). Every job must end
//! bit-identical to a fault-free `worker train`, with exactly one recorded
//! completion each in the event log.
//!
//! The test, not the machine's speed, decides how far training gets
//! between kills: every worker pauses its job at each progress report
//! ([`Pauses`]), and the test releases a few pauses before each kill. It
//! lets at most three jobs past their last training step (to their test
//! phase, result and report, where kills land too) until the kills are
//! done. So the sweep cannot finish before its kills on however fast a
//! CPU, and on a slow one the kills wait for the steps they chose.
//!
//! Two faults of a real cluster run beside the kills, where tmpfs mounts
//! (root): a worker whose disk is full, never killed, which fails every
//! job it takes with faults of its own, charged to none, until the
//! coordinator quarantines it; and the coordinator's own disk, filled to
//! the last byte at one point while training goes on, then freed. Full,
//! the coordinator refuses checkpoint bytes and, at the first write that
//! finds no room, exits 75, and the test restarts it as a supervisor
//! would: the sweep still ends with nothing lost.

use std::collections::HashSet;
use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

use crate::tmpfs::{a_refused_sweep_makes_serve_exit_75, Tmpfs};
use crate::util::{export, join_with, reference, signal, tmp, wait_until, Coordinator, Pauses, COORDINATOR};

/// Sixteen checkpoints a job: kills land before, during and after them,
/// and resumed attempts replay the steps since the last one stored.
const BUDGETS: [&str; 3] = ["32000", "1000", "2000"];
/// Pauses released between two kills: the training they let happen.
const RELEASES: std::ops::RangeInclusive<usize> = 2..=8;
/// Jobs that may go past their last training step while kills remain:
/// all but one, so the sweep cannot end before its kills.
const MAY_FINISH: usize = 3;
const WORKER_KILLS: usize = 20;
const COORDINATOR_KILLS: usize = 5;
/// The coordinator kill that the full disk of the coordinator replaces.
const DISK_FILL_AT: usize = 2;

/// Status as JSON, or `None` while the coordinator is down.
fn try_status(url: &str) -> Option<Value> {
    let o = Command::new(COORDINATOR).args(["status", "--json", "--coordinator", url]).output().ok()?;
    o.status.success().then(|| serde_json::from_slice(&o.stdout).ok()).flatten()
}

/// Steps done over every job.
fn progress(s: &Value) -> u64 {
    s["jobs"].as_array().map_or(0, |jobs| jobs.iter().filter_map(|j| j["step"].as_u64()).sum())
}

/// Worker `n`, pausing at each progress report until released.
fn spawn_worker(url: &str, dir: &Path, n: usize, pauses: &Pauses) -> Child {
    join_with(url, &dir.join(format!("w{n}")), &dir.join(format!("w{n}.log")), &pauses.env("every"))
}

/// Releases up to `n` held jobs, each drawn by `rng` from those that may
/// go on: held short of their last training step `train`, or among the
/// [`MAY_FINISH`] jobs let past it (`finishing`, which a release there
/// joins). Returns early when no held job may go on: the kill comes then.
fn release_some(pauses: &Pauses, rng: &mut ChaCha8Rng, n: usize, train: u64, finishing: &mut HashSet<String>) {
    for _ in 0..n {
        let mut held = Vec::new();
        wait_until("a job held at a pause", Duration::from_secs(120), || {
            held = pauses.held();
            !held.is_empty()
        });
        held.retain(|p| p.step < train || finishing.contains(&p.job) || finishing.len() < MAY_FINISH);
        if held.is_empty() {
            return;
        }
        let p = &held[rng.random_range(0..held.len())];
        if p.step >= train {
            finishing.insert(p.job.clone());
        }
        pauses.release(p);
    }
}

#[test]
fn a_sweep_under_random_worker_and_coordinator_kills_ends_bit_identical_with_one_completion_per_job() {
    let tmp_dir = tmp("chaos");
    let dir = tmp_dir.path();
    let sweep = dir.join("chaos.toml");
    std::fs::write(
        &sweep,
        format!(
            "name = \"chaos\"\nw_j = [0.0, 0.015]\nseeds = [1, 2]\ntrain_steps = {}\ntest_steps = {}\ncheckpoint_every = {}\nmax_attempts = 1000\n",
            BUDGETS[0], BUDGETS[1], BUDGETS[2]
        ),
    )
    .unwrap();
    // Room to spare for the sweep's checkpoints, 16 MB of headroom kept.
    let disk = Tmpfs::mount(&dir.join("disk"), "256M");
    let data = if disk.is_some() { dir.join("disk/data") } else { dir.join("data") };
    let ttl = ["--lease-ttl", "2s", "--min-free-mb", "16"];
    let mut c = Coordinator::start(&data, 0, &ttl);
    assert!(c.cli(&["submit", sweep.to_str().unwrap()]).status.success());
    let url = c.url.clone();
    let train: u64 = BUDGETS[0].parse().unwrap();
    let pauses = Pauses::new(dir);
    let mut spawned = 0;
    // The worker with a full disk, alone at first, never killed: it fails
    // the jobs it takes with faults of its own until it is quarantined.
    let full = Tmpfs::mount(&dir.join("full"), "4M");
    let mut bad = full.as_ref().map(|f| {
        std::fs::create_dir_all(dir.join("full/work")).unwrap();
        f.fill();
        join_with(&url, &dir.join("full/work"), &dir.join("bad.log"), &[])
    });
    if let Some(b) = bad.as_mut() {
        let mut status = Value::Null;
        wait_until("the full-disk worker to be quarantined", Duration::from_secs(120), || {
            assert!(b.try_wait().unwrap().is_none(), "the full-disk worker exited: {}", log(dir, "bad.log"));
            status = c.status();
            status["quarantined"].as_array().is_some_and(|q| !q.is_empty())
        });
        let why = status["quarantined"][0]["reason"].as_str().unwrap_or_default();
        assert!(why.contains("No space left on device"), "{status}");
    }
    let mut workers: Vec<Child> = (0..2)
        .map(|_| {
            spawned += 1;
            spawn_worker(&url, dir, spawned, &pauses)
        })
        .collect();

    let mut rng = ChaCha8Rng::seed_from_u64(2026);
    let (mut worker_kills, mut coordinator_kills) = (0, 0);
    let start = Instant::now();
    let mut last = 0;
    let mut finishing = HashSet::new();
    let mut finished = 0;
    // Whether the coordinator's disk was filled (and it restarted).
    let mut filled = false;
    while worker_kills < WORKER_KILLS || coordinator_kills < COORDINATOR_KILLS {
        assert!(start.elapsed() < Duration::from_secs(400), "chaos did not finish its kills in time");
        // A random point: some more training done since the last kill,
        // the kill landing on a job held at a pause or on one training on.
        let ahead = rng.random_range(RELEASES);
        release_some(&pauses, &mut rng, ahead, train, &mut finishing);
        let mut done = false;
        wait_until("the coordinator's status", Duration::from_secs(120), || match try_status(&url) {
            Some(s) => {
                finished = s["counts"]["succeeded"].as_u64().unwrap_or(0);
                done = finished == 4;
                last = last.max(progress(&s));
                true
            }
            None => false,
        });
        assert!(!done, "the sweep finished after {worker_kills} worker and {coordinator_kills} coordinator kills");
        if worker_kills < WORKER_KILLS && (coordinator_kills >= COORDINATOR_KILLS || rng.random_bool(0.75)) {
            let i = rng.random_range(0..workers.len());
            let mut victim = workers.swap_remove(i);
            signal(victim.id() as libc::pid_t, libc::SIGKILL);
            let _ = victim.wait();
            pauses.forget(victim.id());
            worker_kills += 1;
            spawned += 1;
            workers.push(spawn_worker(&url, dir, spawned, &pauses));
        } else if let (Some(disk), DISK_FILL_AT, false) = (&disk, coordinator_kills, filled) {
            fill_and_free(disk, &mut c, dir, &pauses, &mut rng, train, &mut finishing);
            filled = true;
            let (data, port) = c.kill();
            c = Coordinator::start(&data, port, &ttl);
            // Refused, so not stored: only the chaos sweep is.
            assert_eq!(c.status()["sweeps"].as_array().map(Vec::len), Some(1), "the refused sweep was stored");
        } else {
            let (data, port) = c.kill();
            coordinator_kills += 1;
            c = Coordinator::start(&data, port, &ttl);
        }
    }
    pauses.release_all();
    // How far the sweep had come at the last kill.
    let budget = 4 * train;
    eprintln!("chaos: {worker_kills} worker and {coordinator_kills} coordinator SIGKILLs, {spawned} workers, {last} of {budget} training steps and {finished} of 4 jobs done at the last kill, the coordinator's disk filled and its exit 75 restarted: {filled}, {:.0} s", start.elapsed().as_secs_f64());
    assert!(disk.is_none() || filled, "the coordinator's disk was never filled");
    wait_until("every job to succeed", Duration::from_secs(300), || {
        try_status(&url).is_some_and(|s| s["counts"]["succeeded"].as_u64() == Some(4))
    });
    for mut w in workers {
        let _ = w.kill();
        let _ = w.wait();
    }
    if let Some(b) = bad.as_mut() {
        // Without `--wait` a worker leaves, with success, once it is told
        // every sweep is done, which it may hear before it is killed here.
        // Anything else is the full disk bringing it down.
        match b.try_wait().unwrap() {
            None => {
                let _ = b.kill();
                let _ = b.wait();
            }
            Some(exit) => assert!(exit.success(), "the full-disk worker exited {exit}: {}", log(dir, "bad.log")),
        }
    }
    let (data, _) = c.kill();

    let rows = export(&data);
    assert_eq!(rows.len(), 4);
    for (w_j, seed, metrics) in rows {
        assert_eq!(metrics, reference(&w_j.to_string(), &seed.to_string(), BUDGETS), "w_j {w_j} seed {seed}");
    }
    let events = Command::new(COORDINATOR).args(["events", "--data", data.to_str().unwrap()]).output().unwrap();
    let events = String::from_utf8_lossy(&events.stdout);
    let jobs = Command::new(COORDINATOR).args(["jobs", "--json", "--data", data.to_str().unwrap()]).output().unwrap();
    let jobs: Value = serde_json::from_slice(&jobs.stdout).unwrap();
    let ids: Vec<&str> = jobs.as_array().unwrap().iter().map(|j| j["job_id"].as_str().unwrap()).collect();
    assert_eq!(ids.len(), 4);
    if bad.is_some() {
        // The full-disk worker's faults were its own: it was quarantined
        // (above, and in the log), and no job failed for them.
        assert!(events.contains("quarantined for") && events.contains("the worker's fault"), "{events}");
    }
    for id in ids {
        let n = events.lines().filter(|l| l.contains(&format!(" job {id} ")) && l.ends_with(" succeeded")).count();
        assert_eq!(n, 1, "job {id} completed {n} times:\n{events}");
    }

    // Every run retired its checkpoints with its result, kills or not: what
    // is left is its final nets, and at worst orphans (staged by a killed
    // attempt), which gc removes.
    let du = |data: &Path| {
        let o = Command::new(COORDINATOR).args(["du", "--data", data.to_str().unwrap()]).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let values = |text: &str, kind: &str| -> u64 {
        let line = text.lines().find(|l| l.starts_with(kind)).unwrap_or_else(|| panic!("no {kind}:\n{text}"));
        line[kind.len()..].split_whitespace().next().unwrap().parse().unwrap()
    };
    let before = du(&data);
    for kind in ["checkpoints", "replay", "finished runs' checkpoints"] {
        assert_eq!(values(&before, kind), 0, "{kind}:\n{before}");
    }
    assert_eq!(values(&before, "final nets"), 4, "{before}");
    let gc = Command::new(COORDINATOR).args(["gc", "--data", data.to_str().unwrap()]).output().unwrap();
    assert!(gc.status.success(), "{}", String::from_utf8_lossy(&gc.stderr));
    let after = du(&data);
    assert_eq!((values(&after, "orphans"), values(&after, "final nets")), (0, 4), "{after}");
    assert_eq!(export(&data).len(), 4, "gc kept every result");
}

/// Fills the coordinator's `disk` to the last byte while some training
/// goes on, and makes it write: a submission of 2,000 runs, which must be
/// refused, after which `serve` must exit 75 (a full disk's code, which a
/// supervisor restarts on). Then frees the disk.
fn fill_and_free(
    disk: &Tmpfs,
    c: &mut Coordinator,
    dir: &Path,
    pauses: &Pauses,
    rng: &mut ChaCha8Rng,
    train: u64,
    finishing: &mut HashSet<String>,
) {
    disk.fill_leaving("filler", 0);
    release_some(pauses, rng, 4, train, finishing);
    a_refused_sweep_makes_serve_exit_75(c, dir, "probe");
    disk.remove("filler");
}

fn log(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(name)).unwrap_or_default()
}
