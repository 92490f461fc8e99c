//! A finished run as files for others (`coordinator download`): its final
//! networks as PyTorch-named safetensors ([`worker::export`]) and its
//! `metrics.json`, built from the store (the nets from its checkpoint
//! database, which a serving coordinator holds open and `download --data`
//! reads a copy of).

use worker::config::JobSpec;
use worker::export;

use crate::error::CoordError;
use crate::model::ids::JobId;
use crate::model::jobs::{Job, Phase};
use crate::store::Store;

/// The name of the metrics file.
pub const METRICS_FILE: &str = "metrics.json";

/// The files of `job`, whose spec is `spec`: `(name, bytes)`, nets first.
/// Only a succeeded run has them.
pub fn run_files(store: &Store, job: &Job, spec: &JobSpec) -> Result<Vec<(String, Vec<u8>)>, CoordError> {
    let refuse = |reason: String| CoordError::Invalid { field: "run".into(), reason };
    if job.state.phase() != Phase::Succeeded {
        return Err(refuse(format!(
            "run {} is {}: only a succeeded run has final networks",
            job.id,
            job.state.phase()
        )));
    }
    let metrics = store.metrics(&job.id)?.ok_or_else(|| refuse(format!("run {} has no stored metrics", job.id)))?;
    let (step, nets) = store.final_nets(&job.id)?.ok_or_else(|| {
        refuse(format!(
            "run {} kept no final networks (it finished before they were kept, or had no checkpoint)",
            job.id
        ))
    })?;
    let mut files = export::pytorch_files(&nets, spec, step)
        .map_err(|e| CoordError::Invalid { field: format!("final networks of {}", job.id), reason: e.to_string() })?;
    let about = serde_json::json!({
        "job_id": job.id, "sweep_id": job.sweep, "w_j": spec.w_j, "seed": spec.seed,
        "train_steps": spec.train_steps, "test_steps": spec.test_steps, "nets_step": step, "metrics": metrics,
    });
    files.push((METRICS_FILE.to_owned(), serde_json::to_vec_pretty(&about).unwrap_or_default()));
    Ok(files)
}

/// The files of run `id` from a stopped coordinator's store, opened with
/// its nets ([`Store::open_existing_with_nets`]): its row, and its spec
/// from the sweep that owns it.
pub fn from_store(store: &Store, id: &JobId) -> Result<Vec<(String, Vec<u8>)>, CoordError> {
    let missing = || CoordError::NotFound { what: "run", id: id.0.clone() };
    let job = store.job(id)?.ok_or_else(missing)?;
    let sweep = store.sweep(&job.sweep)?.ok_or_else(missing)?;
    let i = (0..sweep.jobs.len()).find(|&i| sweep.owns(i) && sweep.run_id(i) == *id).ok_or_else(missing)?;
    run_files(store, &job, &sweep.jobs[i])
}
