//! A sweep's runs as the queries see them ([`SweepData`]): read from a
//! store here, or rebuilt by `rpc` from the `Results` RPC, in the same
//! shape. Queries only read what is stored, so they work on a partly
//! finished sweep and after a restart.

use std::collections::HashMap;

use worker::{EpisodeRecord, Traces};

use crate::analysis::adaptive::{self, Adaptive, Targets};
use crate::analysis::aggregate::{self, Report, Run, RunState};
use crate::analysis::bootstrap::Bootstrap;
use crate::error::CoordError;
use crate::model::grid::Grid;
use crate::model::ids::{JobId, SweepId, WorkerId};
use crate::model::jobs::{Job, JobState, Phase};
use crate::model::sweep_file::Sweep;
use crate::query::run_info::RunInfo;
use crate::store::Store;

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
    /// Its budgets, settings, attempts, worker, host and wall time.
    pub info: RunInfo,
    /// Why part of it was left out (what is stored of it does not
    /// decode); empty when nothing was.
    pub note: String,
}

/// A sweep's runs.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepData {
    /// Its id.
    pub id: SweepId,
    /// Its name.
    pub name: String,
    /// The weights in the file's order, then any that front refinement
    /// added, in the order it added them.
    pub grid: Vec<f64>,
    /// One per `(w_j, seed)`, in job order.
    pub runs: Vec<RunData>,
    /// Its `[adaptive]` table, if it has one: the targets `pareto` notes.
    pub adaptive: Option<Adaptive>,
    /// Its `[grid]`: what each run's `info.group` stands for.
    pub settings: Grid,
}

impl SweepData {
    /// Its report with bootstrap `boot`, and, for an adaptive sweep, where
    /// its targets stand against that report.
    pub fn report(&self, boot: Bootstrap) -> (Report, Option<Targets>) {
        let report = aggregate::report(&self.id.0, &self.name, &self.grid, &self.plain_runs(), boot);
        let targets = self.adaptive.as_ref().map(|a| adaptive::targets(a, &report));
        (report, targets)
    }

    /// What was left out of which run, one line each.
    pub fn notes(&self) -> impl Iterator<Item = String> + '_ {
        self.runs.iter().filter(|r| !r.note.is_empty()).map(|r| format!("run {}: {}", r.job_id, r.note))
    }

    /// The runs alone, for [`crate::analysis::aggregate::report`].
    pub fn plain_runs(&self) -> Vec<Run> {
        self.runs.iter().map(|r| r.run.clone()).collect()
    }
}

/// The sweep a query is about: `wanted`, or the only one stored.
pub fn pick<'a>(sweeps: &'a [Sweep], wanted: Option<&SweepId>) -> Result<&'a Sweep, CoordError> {
    match wanted {
        Some(id) => {
            let found = sweeps.iter().find(|s| s.answers_to(id));
            found.ok_or_else(|| CoordError::NotFound { what: "sweep", id: id.0.clone() })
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
    match state.phase() {
        Phase::Succeeded => RunState::Succeeded,
        Phase::Diverged => RunState::Diverged,
        Phase::Failed => RunState::Failed,
        Phase::Queued | Phase::Leased => RunState::Pending,
    }
}

/// What was read of one succeeded run.
#[derive(Default)]
struct Read {
    metrics: Option<sim_core::RunMetrics>,
    records: Vec<EpisodeRecord>,
    traces: Traces,
}

/// Reads a succeeded run's result, as much as decodes: a run whose
/// result is unreadable is left out (no metrics), one whose traces alone
/// are unreadable keeps its metrics; the note says which. So no query
/// fails as a whole because one stored run is bad.
fn readable(store: &Store, job: &JobId, detail: Detail) -> (Read, String) {
    let unreadable = |what: &str, e: &dyn std::fmt::Display| {
        crate::model::quoted::bounded(format!("its stored {what} do not decode ({e}): left out"))
    };
    if detail == Detail::Metrics {
        return match store.metrics(job) {
            Ok(metrics) => (Read { metrics, ..Read::default() }, String::new()),
            Err(e) => (Read::default(), unreadable("metrics", &e)),
        };
    }
    match store.result(job) {
        Ok(Some(r)) => match serde_json::from_str(&r.traces_json) {
            Ok(traces) => (Read { metrics: Some(r.metrics), records: r.records, traces }, String::new()),
            Err(e) => (Read { metrics: Some(r.metrics), records: r.records, traces: vec![] }, unreadable("traces", &e)),
        },
        Ok(None) => (Read::default(), String::new()),
        Err(e) => (Read::default(), unreadable("results", &e)),
    }
}

/// Reads `sweep`'s runs; `jobs` gives their current states (the live table
/// when a coordinator serves, the stored rows otherwise).
pub fn collect(store: &Store, sweep: &Sweep, jobs: &[Job], detail: Detail) -> Result<SweepData, CoordError> {
    let rows: HashMap<&JobId, &Job> = jobs.iter().map(|j| (&j.id, j)).collect();
    let hosts: HashMap<WorkerId, String> = store.workers()?.into_iter().map(|w| (w.id, w.hostname)).collect();
    let mut runs = Vec::with_capacity(sweep.jobs.len());
    for i in sweep.members() {
        let (job_id, spec) = (sweep.run_id(i), &sweep.jobs[i]);
        let row = rows.get(&job_id).copied();
        let mut state = row.map_or(RunState::Pending, |j| run_state(&j.state));
        let (read, mut note) = match state {
            RunState::Succeeded => readable(store, &job_id, detail),
            _ => (Read::default(), String::new()),
        };
        let Read { metrics, records, traces } = read;
        if metrics.is_none() && state == RunState::Succeeded {
            state = RunState::Pending;
            if note.is_empty() {
                note = "succeeded, but no result is stored: left out".into();
            }
        }
        let info = RunInfo { group: sweep.group(i), ..RunInfo::of(spec, row, &hosts) };
        runs.push(RunData {
            job_id,
            run: Run { w_j: spec.w_j, seed: spec.seed, state, metrics },
            records,
            traces,
            info,
            note,
        });
    }
    // Refined weights in the order they were added, as the adaptive rule
    // has them: a weight's bootstrap stream is its place in this list.
    let grid = sweep.file.w_j.iter().chain(&sweep.refined).copied().collect();
    let adaptive = sweep.file.adaptive.clone();
    let settings = sweep.file.grid.clone();
    Ok(SweepData { id: sweep.id.clone(), name: sweep.file.name.clone(), grid, runs, adaptive, settings })
}

/// Reads a stopped coordinator's store.
pub fn from_store(store: &Store, wanted: Option<&SweepId>, detail: Detail) -> Result<SweepData, CoordError> {
    let sweeps = store.sweeps()?;
    let sweep = pick(&sweeps, wanted)?;
    collect(store, sweep, &store.jobs()?, detail)
}
