//! A sweep's runs as the queries see them: read from a store, or sent over
//! the `Results` RPC, in the same shape. Queries only read what is stored,
//! so they work on a partly finished sweep and after a restart.

use std::collections::HashMap;

use proto::v1 as pb;
use worker::runner::Traces;
use worker::EpisodeRecord;

use crate::analysis::aggregate::{Run, RunState};
use crate::sched::ids::{JobId, SweepId};
use crate::sched::jobs::{Job, JobState};
use crate::sched::scheduler::CoordError;
use crate::sched::store::Store;
use crate::sched::sweep_file::Sweep;

/// How much of each run to read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Detail {
    /// Test metrics only: what the front needs.
    Metrics,
    /// Training records and traces too: what plots need.
    Full,
}

/// One run with what was read of it.
#[derive(Debug, Clone, PartialEq)]
pub struct RunData {
    /// Its job.
    pub job_id: JobId,
    /// Weight, seed, state and metrics.
    pub run: Run,
    /// Training records ([`Detail::Full`] only).
    pub records: Vec<EpisodeRecord>,
    /// Representative test episodes ([`Detail::Full`] only).
    pub traces: Traces,
}

/// A sweep's runs.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepData {
    /// Its id.
    pub id: SweepId,
    /// Its name.
    pub name: String,
    /// The weights in the file's order.
    pub grid: Vec<f64>,
    /// One per `(w_j, seed)`, in job order.
    pub runs: Vec<RunData>,
}

impl SweepData {
    /// The runs alone, for [`crate::analysis::aggregate::report`].
    pub fn plain_runs(&self) -> Vec<Run> {
        self.runs.iter().map(|r| r.run.clone()).collect()
    }
}

/// The sweep a query is about: `wanted`, or the only one stored.
pub fn pick<'a>(sweeps: &'a [Sweep], wanted: Option<&SweepId>) -> Result<&'a Sweep, CoordError> {
    match wanted {
        Some(id) => {
            sweeps.iter().find(|s| &s.id == id).ok_or_else(|| CoordError::NotFound { what: "sweep", id: id.0.clone() })
        }
        None => match sweeps {
            [one] => Ok(one),
            [] => Err(CoordError::Invalid { field: "sweep".into(), reason: "no sweep is stored yet".into() }),
            many => Err(CoordError::Invalid {
                field: "sweep".into(),
                reason: format!(
                    "{} sweeps are stored, pass --sweep with one of: {}",
                    many.len(),
                    many.iter().map(|s| format!("{} ({})", s.id, s.file.name)).collect::<Vec<_>>().join(", ")
                ),
            }),
        },
    }
}

fn run_state(state: &JobState) -> RunState {
    match state {
        JobState::Succeeded { .. } => RunState::Succeeded,
        JobState::Failed { diverged: true } => RunState::Diverged,
        JobState::Failed { diverged: false } => RunState::Failed,
        JobState::Queued | JobState::Leased { .. } => RunState::Pending,
    }
}

/// Reads `sweep`'s runs; `jobs` gives their current states (the live table
/// when a coordinator serves, the stored rows otherwise).
pub fn collect(store: &Store, sweep: &Sweep, jobs: &[Job], detail: Detail) -> Result<SweepData, CoordError> {
    let states: HashMap<&JobId, RunState> = jobs.iter().map(|j| (&j.id, run_state(&j.state))).collect();
    let mut runs = Vec::with_capacity(sweep.jobs.len());
    for (i, spec) in sweep.jobs.iter().enumerate() {
        let job_id = JobId::of(&sweep.id, i);
        let mut state = states.get(&job_id).copied().unwrap_or(RunState::Pending);
        let (metrics, records, traces) = match (state, detail) {
            (RunState::Succeeded, Detail::Metrics) => (store.metrics(&job_id)?, vec![], vec![]),
            (RunState::Succeeded, Detail::Full) => match store.result(&job_id)? {
                Some(r) => {
                    let traces = serde_json::from_str(&r.traces_json).map_err(|e| CoordError::Invalid {
                        field: format!("traces of {job_id}"),
                        reason: e.to_string(),
                    })?;
                    (Some(r.metrics), r.records, traces)
                }
                None => (None, vec![], vec![]),
            },
            _ => (None, vec![], vec![]),
        };
        if metrics.is_none() && state == RunState::Succeeded {
            state = RunState::Pending;
        }
        runs.push(RunData { job_id, run: Run { w_j: spec.w_j, seed: spec.seed, state, metrics }, records, traces });
    }
    Ok(SweepData { id: sweep.id.clone(), name: sweep.file.name.clone(), grid: sweep.file.w_j.clone(), runs })
}

/// Reads a stopped coordinator's store.
pub fn from_store(store: &Store, wanted: Option<&SweepId>, detail: Detail) -> Result<SweepData, CoordError> {
    let sweeps = store.sweeps()?;
    let sweep = pick(&sweeps, wanted)?;
    collect(store, sweep, &store.jobs()?, detail)
}

fn state_name(s: RunState) -> &'static str {
    match s {
        RunState::Succeeded => "succeeded",
        RunState::Diverged => "diverged",
        RunState::Failed => "failed",
        RunState::Pending => "pending",
    }
}

/// The runs on the wire, one message each.
pub fn to_pb(data: &SweepData) -> Vec<pb::RunResult> {
    data.runs
        .iter()
        .map(|r| pb::RunResult {
            sweep_id: data.id.0.clone(),
            sweep_name: data.name.clone(),
            grid: data.grid.clone(),
            job_id: r.job_id.0.clone(),
            w_j: r.run.w_j,
            seed: r.run.seed,
            state: state_name(r.run.state).into(),
            metrics_json: r
                .run
                .metrics
                .as_ref()
                .map(|m| serde_json::to_string(m).unwrap_or_default())
                .unwrap_or_default(),
            records_json: if r.records.is_empty() {
                String::new()
            } else {
                serde_json::to_string(&r.records).unwrap_or_default()
            },
            traces_json: if r.traces.is_empty() {
                String::new()
            } else {
                serde_json::to_string(&r.traces).unwrap_or_default()
            },
        })
        .collect()
}

fn json<T: serde::de::DeserializeOwned + Default>(what: &str, job: &str, text: &str) -> Result<T, CoordError> {
    if text.is_empty() {
        return Ok(T::default());
    }
    serde_json::from_str(text)
        .map_err(|e| CoordError::Invalid { field: format!("{what} of {job}"), reason: e.to_string() })
}

/// Rebuilds a sweep from the messages of the `Results` RPC.
pub fn from_pb(msgs: Vec<pb::RunResult>) -> Result<SweepData, CoordError> {
    let first = msgs.first().ok_or_else(|| CoordError::NotFound { what: "runs of sweep", id: String::new() })?;
    let (id, name, grid) = (SweepId(first.sweep_id.clone()), first.sweep_name.clone(), first.grid.clone());
    let mut runs = Vec::with_capacity(msgs.len());
    for m in msgs {
        let state = match m.state.as_str() {
            "succeeded" => RunState::Succeeded,
            "diverged" => RunState::Diverged,
            "failed" => RunState::Failed,
            "pending" => RunState::Pending,
            other => {
                return Err(CoordError::Invalid {
                    field: "state".into(),
                    reason: format!("unknown run state `{other}`"),
                })
            }
        };
        let metrics = (!m.metrics_json.is_empty())
            .then(|| {
                serde_json::from_str(&m.metrics_json).map_err(|e| CoordError::Invalid {
                    field: format!("metrics of {}", m.job_id),
                    reason: e.to_string(),
                })
            })
            .transpose()?;
        runs.push(RunData {
            records: json("records", &m.job_id, &m.records_json)?,
            traces: json("traces", &m.job_id, &m.traces_json)?,
            job_id: JobId(m.job_id),
            run: Run { w_j: m.w_j, seed: m.seed, state, metrics },
        });
    }
    Ok(SweepData { id, name, grid, runs })
}
