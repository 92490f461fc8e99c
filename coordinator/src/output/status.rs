//! Status views: the snapshot as protobuf, a snapshot read straight from a
//! stopped coordinator's store, and the human-readable tables.

use std::collections::HashMap;

use proto::v1 as pb;

use crate::sched::ids::{JobId, SweepId};
use crate::sched::jobs::JobState;
use crate::sched::scheduler::{CoordError, Snapshot};
use crate::sched::store::Store;

/// The snapshot on the wire.
pub fn to_pb(s: &Snapshot) -> pb::StatusResponse {
    pb::StatusResponse {
        sweeps: s
            .sweeps
            .iter()
            .map(|(id, name, cancelled)| pb::SweepStatus {
                sweep_id: id.0.clone(),
                name: name.clone(),
                cancelled: *cancelled,
            })
            .collect(),
        jobs: s
            .jobs
            .iter()
            .map(|(j, w_j, seed)| pb::JobStatus {
                job_id: j.id.0.clone(),
                sweep_id: j.sweep.0.clone(),
                w_j: *w_j,
                seed: *seed,
                state: j.state.name().to_owned(),
                attempt: j.attempt.0,
                worker_id: match &j.state {
                    JobState::Leased { worker, .. } => worker.0.clone(),
                    _ => String::new(),
                },
                step: j.progress.0,
                total: j.progress.1,
                detail: j.reasons.last().cloned().unwrap_or_default(),
            })
            .collect(),
        workers_alive: s.workers_alive,
        eta_seconds: s.eta_seconds.unwrap_or(-1.0),
    }
}

/// A snapshot of a store no coordinator is serving, read without writing.
pub fn from_store(store: &Store, sweep: Option<&SweepId>) -> Result<pb::StatusResponse, CoordError> {
    let sweeps = store.sweeps()?;
    if let Some(id) = sweep {
        if !sweeps.iter().any(|s| &s.id == id) {
            return Err(CoordError::NotFound { what: "sweep", id: id.0.clone() });
        }
    }
    let mut specs = HashMap::new();
    for s in &sweeps {
        for (i, spec) in s.jobs.iter().enumerate() {
            specs.insert(JobId::of(&s.id, i), (spec.w_j, spec.seed));
        }
    }
    let jobs: Vec<_> = store
        .jobs()?
        .into_iter()
        .filter(|j| sweep.is_none_or(|id| &j.sweep == id))
        .map(|j| {
            let (w_j, seed) = specs.get(&j.id).copied().unwrap_or((f64::NAN, 0));
            (j, w_j, seed)
        })
        .collect();
    let sweeps = sweeps
        .into_iter()
        .filter(|s| sweep.is_none_or(|id| &s.id == id))
        .map(|s| {
            let cancelled =
                jobs.iter().any(|(j, ..)| j.sweep == s.id && j.reasons.last().is_some_and(|r| r == "cancelled"));
            (s.id, s.file.name, cancelled)
        })
        .collect();
    Ok(to_pb(&Snapshot { sweeps, jobs, workers_alive: 0, eta_seconds: None }))
}

/// Counts of jobs by state.
pub fn counts(s: &pb::StatusResponse) -> Vec<(String, usize)> {
    let mut out: Vec<(String, usize)> = Vec::new();
    for name in ["queued", "leased", "succeeded", "failed", "diverged"] {
        out.push((name.to_owned(), s.jobs.iter().filter(|j| j.state == name).count()));
    }
    out
}

/// The `status` table.
pub fn status_text(s: &pb::StatusResponse) -> String {
    let mut out = String::new();
    for sw in &s.sweeps {
        out += &format!("sweep {} ({}){}\n", sw.sweep_id, sw.name, if sw.cancelled { " [cancelled]" } else { "" });
    }
    let counts: Vec<String> = counts(s).iter().map(|(n, c)| format!("{n} {c}")).collect();
    out += &format!("jobs: {}; workers alive: {}\n", counts.join(", "), s.workers_alive);
    let (done, total): (u64, u64) = s.jobs.iter().fold((0, 0), |(d, t), j| (d + j.step.min(j.total), t + j.total));
    if total > 0 {
        out += &format!("progress: {:.1}% of {} steps", 100.0 * done as f64 / total as f64, total);
        let open = s.jobs.iter().any(|j| j.state == "queued" || j.state == "leased");
        if open && s.eta_seconds >= 0.0 {
            let secs = s.eta_seconds.round() as u64;
            out += &format!("; eta {}h{:02}m{:02}s", secs / 3600, secs / 60 % 60, secs % 60);
        }
        out += "\n";
    }
    out
}

/// The `jobs` table.
pub fn jobs_text(s: &pb::StatusResponse) -> String {
    let mut out = format!(
        "{:<20} {:>9} {:>5} {:<10} {:>7} {:>17} {:<14} {}\n",
        "job", "w_j", "seed", "state", "attempt", "progress", "worker", "detail"
    );
    for j in &s.jobs {
        out += &format!(
            "{:<20} {:>9} {:>5} {:<10} {:>7} {:>17} {:<14} {}\n",
            j.job_id,
            j.w_j,
            j.seed,
            j.state,
            j.attempt,
            format!("{}/{}", j.step, j.total),
            j.worker_id,
            j.detail
        );
    }
    out
}

/// One JSON object per snapshot, for `--json`.
pub fn to_json(s: &pb::StatusResponse) -> serde_json::Value {
    serde_json::json!({
        "sweeps": s.sweeps.iter().map(|w| serde_json::json!({"sweep_id": w.sweep_id, "name": w.name, "cancelled": w.cancelled})).collect::<Vec<_>>(),
        "counts": counts(s).into_iter().collect::<HashMap<_, _>>(),
        "workers_alive": s.workers_alive,
        "eta_seconds": (s.eta_seconds >= 0.0).then_some(s.eta_seconds),
        "jobs": s.jobs.iter().map(|j| serde_json::json!({
            "job_id": j.job_id, "sweep_id": j.sweep_id, "w_j": j.w_j, "seed": j.seed, "state": j.state,
            "attempt": j.attempt, "worker_id": j.worker_id, "step": j.step, "total": j.total, "detail": j.detail,
        })).collect::<Vec<_>>(),
    })
}
