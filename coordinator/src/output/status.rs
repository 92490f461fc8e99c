//! Status for people and scripts: the `status` and `jobs` tables and their
//! JSON, rendered from a [`Snapshot`] however it was obtained (the live
//! scheduler, a stopped store, or the `Status` RPC).

use std::collections::HashMap;

use crate::sched::snapshot::Snapshot;

/// The `status` table.
pub fn status_text(s: &Snapshot) -> String {
    let mut out = String::new();
    for sw in &s.sweeps {
        out += &format!("sweep {} ({}){}\n", sw.id, sw.name, if sw.cancelled { " [cancelled]" } else { "" });
    }
    let counts: Vec<String> = s.counts().iter().map(|(p, c)| format!("{p} {c}")).collect();
    out += &format!("jobs: {}; workers alive: {}\n", counts.join(", "), s.workers_alive);
    let (done, total): (u64, u64) = s.jobs.iter().fold((0, 0), |(d, t), j| (d + j.step.min(j.total), t + j.total));
    if total > 0 {
        out += &format!("progress: {:.1}% of {} steps", 100.0 * done as f64 / total as f64, total);
        if let Some(eta) = s.eta_seconds.filter(|_| s.any_open()) {
            let secs = eta.round() as u64;
            out += &format!("; eta {}h{:02}m{:02}s", secs / 3600, secs / 60 % 60, secs % 60);
        }
        out += "\n";
    }
    out
}

/// The `jobs` table.
pub fn jobs_text(s: &Snapshot) -> String {
    let mut out = format!(
        "{:<20} {:>9} {:>5} {:<10} {:>7} {:>17} {:<14} {}\n",
        "job", "w_j", "seed", "state", "attempt", "progress", "worker", "detail"
    );
    for j in &s.jobs {
        out += &format!(
            "{:<20} {:>9} {:>5} {:<10} {:>7} {:>17} {:<14} {}\n",
            j.id,
            j.w_j,
            j.seed,
            j.phase,
            j.attempt,
            format!("{}/{}", j.step, j.total),
            j.worker.as_ref().map_or("", |w| w.0.as_str()),
            j.detail
        );
    }
    out
}

/// The jobs as a JSON array, for `jobs --json`.
pub fn jobs_json(s: &Snapshot) -> serde_json::Value {
    s.jobs
        .iter()
        .map(|j| {
            serde_json::json!({
                "job_id": j.id, "sweep_id": j.sweep, "w_j": j.w_j, "seed": j.seed, "state": j.phase.as_str(),
                "attempt": j.attempt, "worker_id": j.worker.as_ref().map_or("", |w| w.0.as_str()),
                "step": j.step, "total": j.total, "detail": j.detail,
            })
        })
        .collect()
}

/// One JSON object per snapshot, for `status --json`.
pub fn to_json(s: &Snapshot) -> serde_json::Value {
    serde_json::json!({
        "sweeps": s.sweeps.iter().map(|w| serde_json::json!({"sweep_id": w.id, "name": w.name, "cancelled": w.cancelled})).collect::<Vec<_>>(),
        "counts": s.counts().into_iter().map(|(p, c)| (p.as_str(), c)).collect::<HashMap<_, _>>(),
        "workers_alive": s.workers_alive,
        "eta_seconds": s.eta_seconds,
        "jobs": jobs_json(s),
    })
}
