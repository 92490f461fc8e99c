//! Status for people and scripts: the `status` and `jobs` tables and their
//! JSON, rendered from a [`Snapshot`] however it was obtained (the live
//! scheduler, a stopped store, or the `Status` RPC).

use std::collections::HashMap;

use crate::model::ids::{Millis, SweepId};
use crate::model::jobs::Phase;
use crate::output::clock::iso;
use crate::query::snapshot::{JobStatus, Snapshot, SweepStatus};

/// Jobs per phase, every phase named.
fn counts<'a>(jobs: impl Iterator<Item = &'a JobStatus> + Clone) -> String {
    let c: Vec<String> =
        Phase::ALL.iter().map(|&p| format!("{p} {}", jobs.clone().filter(|j| j.phase == p).count())).collect();
    c.join(", ")
}

/// The `status` table: one block per sweep (its jobs by phase and its
/// progress), then the workers alive and when the open jobs should end.
pub fn status_text(s: &Snapshot) -> String {
    let block = |jobs: Vec<&JobStatus>| {
        let mut b = format!("  jobs: {}\n", counts(jobs.iter().copied()));
        let (done, total) = jobs.iter().fold((0u64, 0u64), |(d, t), j| (d + j.step.min(j.total), t + j.total));
        if total > 0 {
            b += &format!("  progress: {:.1}% of {} steps\n", 100.0 * done as f64 / total as f64, total);
        }
        b
    };
    let mut out = String::new();
    for sw in &s.sweeps {
        let jobs: Vec<&JobStatus> = s.jobs.iter().filter(|j| j.in_sweep(&sw.id)).collect();
        out += &format!("sweep {} ({}){}\n", sw.id, sw.name, if sw.cancelled { " [cancelled]" } else { "" });
        out += &groups_text(&jobs, &sw.id);
        out += &block(jobs);
        if !sw.note.is_empty() {
            out += &format!("  {}\n", sw.note);
        }
        if let Some(o) = sw.outlook.filter(|o| o.most > 0) {
            out += &format!("  runs to come: likely {}, at most {}\n", o.likely, o.most);
        }
        match (sw.started, sw.ended) {
            (Some(a), Some(b)) => {
                out += &format!("  started {}, took {}\n", iso(a), hms((b - a.min(b)) as f64 / 1000.0))
            }
            (Some(a), None) => out += &format!("  started {}\n", iso(a)),
            _ => {}
        }
    }
    if s.sweeps.is_empty() && !s.jobs.is_empty() {
        out += &block(s.jobs.iter().collect());
    }
    out += &format!("workers alive: {}", s.workers_alive);
    if s.any_open() {
        out += "; ";
        out += &eta_words(s);
    }
    out += "\n";
    for q in &s.quarantined {
        let name = if q.hostname.is_empty() { String::new() } else { format!(" ({})", q.hostname) };
        out += &format!("worker {}{name} quarantined for {}: {}\n", q.id, hms(q.for_ms as f64 / 1000.0), q.reason);
    }
    out
}

/// Seconds as `1h02m05s`, rounded to the second.
pub fn hms(seconds: f64) -> String {
    let secs = seconds.max(0.0).round() as u64;
    format!("{}h{:02}m{:02}s", secs / 3600, secs / 60 % 60, secs % 60)
}

/// When the open jobs should end, in words.
fn eta_words(s: &Snapshot) -> String {
    match s.eta_seconds {
        _ if s.workers_alive == 0 => "no workers, so no eta: open jobs wait for `worker join`".to_owned(),
        Some(eta) => match s.eta_range {
            Some((lo, hi)) => format!("eta {} (range {} to {}: adaptive runs to come)", hms(eta), hms(lo), hms(hi)),
            None => format!("eta {}", hms(eta)),
        },
        None => "eta once workers report progress".to_owned(),
    }
}

/// One line of a sweep's progress, for a log (a local sweep whose stderr
/// is no terminal): the time, its runs done, running and to come, its
/// steps done, the pace `steps_per_s` seen since the last line, and the
/// ETA.
pub fn progress_line(s: &Snapshot, sweep: &SweepId, steps_per_s: Option<f64>, now: Millis) -> String {
    let jobs = || s.jobs.iter().filter(|j| j.in_sweep(sweep));
    let (n, done) = (jobs().count(), jobs().filter(|j| !j.phase.is_open()).count());
    let running = jobs().filter(|j| j.phase == Phase::Leased).count();
    let (steps, total) = jobs().fold((0u64, 0u64), |(d, t), j| (d + j.step.min(j.total), t + j.total));
    let mut line = format!("{} sweep {sweep}: {done}/{n} runs done, {running} running", iso(now));
    if let Some(o) = s.sweeps.iter().find(|sw| &sw.id == sweep).and_then(|sw| sw.outlook).filter(|o| o.most > 0) {
        line += &format!(", likely {} more (at most {})", o.likely, o.most);
    }
    if total > 0 {
        line += &format!("; {:.1}% of {total} steps", 100.0 * steps as f64 / total as f64);
    }
    if let Some(rate) = steps_per_s {
        line += &format!(", {rate:.0} steps/s");
    }
    let eta = if !s.any_open() {
        "done".to_owned()
    } else if s.workers_alive == 0 {
        // Workers not yet heard from, or none left: a log's reader knows
        // whether it started any.
        "no eta until workers report progress".to_owned()
    } else {
        eta_words(s)
    };
    format!("{line}; {eta}")
}

/// The `jobs` table; the worker column is as wide as its widest id.
pub fn jobs_text(s: &Snapshot) -> String {
    let worker = |j: &JobStatus| j.worker.as_ref().map_or("", |w| w.0.as_str()).to_owned();
    let ww = s.jobs.iter().map(|j| worker(j).len()).max().unwrap_or(0).max("worker".len());
    // A group column only where some run has one (a sweep with a [grid]).
    let gw = s.jobs.iter().map(|j| j.group.len()).max().unwrap_or(0);
    let gw = if gw == 0 { 0 } else { gw.max("group".len()) + 1 };
    let group = |g: &str| if gw == 0 { String::new() } else { format!("{g:<w$}", w = gw) };
    let mut out = format!(
        "{:<20} {:>9} {:>5} {}{:<10} {:>7} {:>17} {:<ww$} {:>9} {}\n",
        "job",
        "w_j",
        "seed",
        group("group"),
        "state",
        "attempt",
        "progress",
        "worker",
        "wall",
        "detail"
    );
    for j in &s.jobs {
        let line = format!(
            "{:<20} {:>9} {:>5} {}{:<10} {:>7} {:>17} {:<ww$} {:>9} {}",
            j.id,
            j.w_j,
            j.seed,
            group(&j.group),
            j.phase,
            j.attempt,
            format!("{}/{}", j.step, j.total),
            worker(j),
            j.seconds.map(hms).unwrap_or_default(),
            j.detail
        );
        out += line.trim_end();
        out += "\n";
    }
    out
}

/// A sweep with a [grid]: one line of counts per setting group, in the
/// order its runs are listed (empty without one).
fn groups_text(jobs: &[&JobStatus], sweep: &crate::model::ids::SweepId) -> String {
    let mut labels: Vec<&str> = vec![];
    for j in jobs.iter().filter(|j| &j.sweep == sweep && !j.group.is_empty()) {
        if !labels.contains(&j.group.as_str()) {
            labels.push(&j.group);
        }
    }
    labels
        .iter()
        .map(|l| format!("  group {l}: {}\n", counts(jobs.iter().copied().filter(|j| j.group == *l))))
        .collect()
}

/// The jobs as a JSON array, for `jobs --json`.
pub fn jobs_json(s: &Snapshot) -> serde_json::Value {
    s.jobs
        .iter()
        .map(|j| {
            serde_json::json!({
                "job_id": j.id, "sweep_id": j.sweep, "also_in": j.also, "w_j": j.w_j, "seed": j.seed, "state": j.phase.as_str(),
                "attempt": j.attempt, "worker_id": j.worker.as_ref().map_or("", |w| w.0.as_str()),
                "step": j.step, "total": j.total, "wall_seconds": j.seconds, "detail": j.detail, "group": j.group,
            })
        })
        .collect()
}

/// One JSON object per snapshot, for `status --json`.
pub fn to_json(s: &Snapshot) -> serde_json::Value {
    serde_json::json!({
        "sweeps": s.sweeps.iter().map(|w| sweep_json(s, w)).collect::<Vec<_>>(),
        "counts": s.counts().into_iter().map(|(p, c)| (p.as_str(), c)).collect::<HashMap<_, _>>(),
        "workers_alive": s.workers_alive,
        "eta_seconds": s.eta_seconds,
        "eta_range_seconds": s.eta_range.map(|(lo, hi)| [lo, hi]),
        "quarantined": s.quarantined.iter().map(|q| serde_json::json!({
            "worker_id": q.id, "hostname": q.hostname, "seconds_left": q.for_ms as f64 / 1000.0, "reason": q.reason,
        })).collect::<Vec<_>>(),
        "jobs": jobs_json(s),
    })
}

/// One sweep in [`to_json`]: its standing, its runs by phase and its
/// steps done, its times.
fn sweep_json(s: &Snapshot, w: &SweepStatus) -> serde_json::Value {
    let jobs = s.jobs.iter().filter(|j| j.in_sweep(&w.id));
    let counts: HashMap<&str, usize> =
        Phase::ALL.iter().map(|&p| (p.as_str(), jobs.clone().filter(|j| j.phase == p).count())).collect();
    let (done, total) = jobs.fold((0u64, 0u64), |(d, t), j| (d + j.step.min(j.total), t + j.total));
    serde_json::json!({
        "sweep_id": w.id, "name": w.name, "cancelled": w.cancelled, "note": w.note,
        "counts": counts, "steps_done": done, "steps": total,
        "runs_to_come": w.outlook.map(|o| serde_json::json!({"likely": o.likely, "most": o.most})),
        "started": w.started.map(iso), "ended": w.ended.map(iso),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ids::{Attempt, JobId, SweepId};
    use crate::query::snapshot::SweepStatus;

    fn job(sweep: &str, i: usize, phase: Phase, step: u64) -> JobStatus {
        JobStatus {
            also: vec![],
            id: JobId(format!("{sweep}-{i:04}")),
            sweep: SweepId(sweep.into()),
            w_j: 0.0,
            seed: i as u64,
            phase,
            attempt: Attempt(1),
            worker: None,
            step,
            total: 100,
            seconds: None,
            detail: String::new(),
            group: String::new(),
        }
    }

    fn snapshot(workers_alive: u32, eta_seconds: Option<f64>) -> Snapshot {
        let sweep = |id: &str, name: &str| SweepStatus {
            id: SweepId(id.into()),
            name: name.into(),
            cancelled: false,
            note: String::new(),
            outlook: None,
            started: None,
            ended: None,
        };
        Snapshot {
            sweeps: vec![sweep("aaa", "one"), sweep("bbb", "two")],
            jobs: vec![
                job("aaa", 0, Phase::Succeeded, 100),
                job("aaa", 1, Phase::Succeeded, 100),
                job("bbb", 0, Phase::Leased, 50),
                job("bbb", 1, Phase::Queued, 0),
            ],
            workers_alive,
            eta_seconds,
            eta_range: None,
            next_page: None,
            quarantined: vec![],
        }
    }

    #[test]
    fn each_sweep_gets_its_own_counts_and_progress() {
        assert_eq!(
            status_text(&snapshot(2, Some(3725.0))),
            "sweep aaa (one)\n  jobs: queued 0, leased 0, succeeded 2, failed 0, diverged 0\n  progress: 100.0% of 200 steps\n\
             sweep bbb (two)\n  jobs: queued 1, leased 1, succeeded 0, failed 0, diverged 0\n  progress: 25.0% of 200 steps\n\
             workers alive: 2; eta 1h02m05s\n"
        );
    }

    #[test]
    fn a_progress_line_says_runs_steps_pace_and_eta_for_a_log() {
        let mut snap = snapshot(2, Some(3725.0));
        let (bbb, at) = (SweepId("bbb".into()), 1_798_104_234_099);
        // 50 of 200 steps; one leased, one queued.
        assert_eq!(
            progress_line(&snap, &bbb, Some(1234.4), at),
            "2026-12-24T09:23:54Z sweep bbb: 0/2 runs done, 1 running; 25.0% of 200 steps, 1234 steps/s; eta 1h02m05s"
        );
        snap.sweeps[1].outlook = Some(crate::analysis::adaptive::outlook::Outlook { likely: 2, most: 6 });
        let line = progress_line(&snap, &bbb, None, at);
        assert!(line.contains("1 running, likely 2 more (at most 6); 25.0%") && !line.contains("steps/s"), "{line}");
        for j in &mut snap.jobs {
            j.phase = Phase::Succeeded;
        }
        let line = progress_line(&snap, &SweepId("aaa".into()), None, at);
        assert!(line.ends_with("2/2 runs done, 0 running; 100.0% of 200 steps; done"), "{line}");
    }

    #[test]
    fn with_no_worker_alive_there_is_no_eta_but_a_hint() {
        let text = status_text(&snapshot(0, Some(60.0)));
        assert!(
            text.ends_with("workers alive: 0; no workers, so no eta: open jobs wait for `worker join`\n"),
            "{text}"
        );
    }

    #[test]
    fn a_finished_job_keeps_its_worker_and_wall_time() {
        let mut snap = snapshot(1, None);
        snap.jobs[0].worker = Some(crate::model::ids::WorkerId("w-host-1".into()));
        snap.jobs[0].seconds = Some(318.4);
        let table = jobs_text(&snap);
        let row = table.lines().nth(1).unwrap();
        assert!(row.contains(" succeeded ") && row.contains(" w-host-1 ") && row.contains(" 0h05m18s"), "{row}");
        assert_eq!(jobs_json(&snap)[0]["worker_id"], "w-host-1");
        assert_eq!(jobs_json(&snap)[0]["wall_seconds"], 318.4);
        assert!(jobs_json(&snap)[1]["wall_seconds"].is_null());
    }

    #[test]
    fn a_quarantined_worker_gets_a_line_and_a_json_entry() {
        let mut snap = snapshot(2, None);
        snap.quarantined.push(crate::query::snapshot::QuarantinedWorker {
            id: crate::model::ids::WorkerId("w-9".into()),
            hostname: "node9".into(),
            for_ms: 545_000,
            reason: "3 faults of its own within 10 min; the last: disk full".into(),
        });
        let text = status_text(&snap);
        assert!(
            text.ends_with(
                "worker w-9 (node9) quarantined for 0h09m05s: 3 faults of its own within 10 min; the last: disk full\n"
            ),
            "{text}"
        );
        let json = to_json(&snap);
        assert_eq!(json["quarantined"][0]["worker_id"], "w-9");
        assert_eq!(json["quarantined"][0]["seconds_left"], 545.0);
    }
}
