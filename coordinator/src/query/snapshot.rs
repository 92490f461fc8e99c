//! Status as the scheduler sees it, in domain types: sweeps, jobs by
//! phase, workers alive and an ETA. The live scheduler builds it from
//! memory; [`from_store`] builds it from a stopped coordinator's store.
//! `rpc` carries it over the wire and `output` renders it.

use std::collections::{HashMap, HashSet};

use crate::analysis::adaptive::outlook::Outlook;
use crate::error::CoordError;
use crate::model::ids::Millis;
use crate::model::ids::{Attempt, JobId, SweepId, WorkerId};
use crate::model::jobs::{Job, JobState, JobTable, Phase};
use crate::query::standing;
use crate::store::Store;

/// One sweep in a snapshot.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepStatus {
    /// Its id.
    pub id: SweepId,
    /// Its name.
    pub name: String,
    /// Whether it was cancelled.
    pub cancelled: bool,
    /// An adaptive sweep's standing from its latest decision; empty
    /// otherwise.
    pub note: String,
    /// An adaptive sweep's runs to come, from the same decision.
    pub outlook: Option<Outlook>,
    /// When its first run was first leased (of the attempts kept).
    pub started: Option<Millis>,
    /// When its last run ended, once none is open.
    pub ended: Option<Millis>,
}

/// One job in a snapshot.
#[derive(Debug, Clone, PartialEq)]
pub struct JobStatus {
    /// Its id.
    pub id: JobId,
    /// The sweep it is listed under: its own, unless only other sweeps
    /// show it (a run is stored once, however many sweeps share it).
    pub sweep: SweepId,
    /// The other sweeps whose views show it too.
    pub also: Vec<SweepId>,
    /// Its weight.
    pub w_j: f64,
    /// Its seed.
    pub seed: u64,
    /// Its state by name.
    pub phase: Phase,
    /// Its latest attempt (0 before the first lease).
    pub attempt: Attempt,
    /// The worker of its latest attempt: the holder while leased.
    pub worker: Option<WorkerId>,
    /// Its latest attempt's wall seconds: so far while leased (when the
    /// coordinator is live), in all once succeeded.
    pub seconds: Option<f64>,
    /// Steps done (training then test).
    pub step: u64,
    /// Steps in all.
    pub total: u64,
    /// The reason of its latest failed attempt, if any.
    pub detail: String,
    /// Its setting group as one line (`ddpg.algorithm=td3`): in the sweep
    /// it is listed under, else in the first other sweep with a `[grid]`
    /// that shows it; empty when none has one.
    pub group: String,
}

impl JobStatus {
    /// The status of `job`, whose grid point is `(w_j, seed)`, at `now`
    /// (`None` for a store no coordinator serves).
    pub fn of(job: &Job, w_j: f64, seed: u64, now: Option<Millis>) -> Self {
        let leased = matches!(job.state, JobState::Leased { .. });
        // The running attempt, or the one that ended the job; a job queued
        // again shows no worker or time.
        let ran = job.latest().filter(|_| leased || job.state.is_final());
        Self {
            id: job.id.clone(),
            sweep: job.sweep.clone(),
            also: vec![],
            w_j,
            seed,
            phase: job.state.phase(),
            attempt: job.attempt,
            worker: match &job.state {
                JobState::Leased { worker, .. } => Some(worker.clone()),
                _ => ran.map(|r| r.worker.clone()),
            },
            seconds: match job.state {
                JobState::Leased { .. } => ran.and_then(|r| r.seconds(now)),
                _ => job.succeeded().and_then(|r| r.seconds(None)),
            },
            step: job.progress.0,
            total: job.progress.1,
            detail: job.reasons.last().cloned().unwrap_or_default(),
            group: String::new(),
        }
    }
}

impl JobStatus {
    /// The same, listed under `holders`, the sweeps that show it.
    pub fn shown_in(mut self, holders: &[SweepId]) -> Self {
        if !holders.is_empty() && !holders.contains(&self.sweep) {
            self.sweep = holders[0].clone();
        }
        self.also = holders.iter().filter(|s| **s != self.sweep).cloned().collect();
        self
    }

    /// The same, in setting group `label` of the sweep it is listed under.
    pub fn in_group(mut self, label: String) -> Self {
        self.group = label;
        self
    }

    /// Whether sweep `id`'s view shows it.
    pub fn in_sweep(&self, id: &SweepId) -> bool {
        &self.sweep == id || self.also.contains(id)
    }
}

/// A status snapshot.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    /// Sweeps, in id order.
    pub sweeps: Vec<SweepStatus>,
    /// Jobs, in id order.
    pub jobs: Vec<JobStatus>,
    /// Workers heard from within three lease times.
    pub workers_alive: u32,
    /// Seconds to finish at the rate seen since the coordinator started:
    /// the open runs, and the runs adaptive sweeps likely add.
    pub eta_seconds: Option<f64>,
    /// The range of it: the open runs alone, and with every run adaptive
    /// sweeps may add.
    pub eta_range: Option<(f64, f64)>,
    /// For a page of jobs: the last job listed, when more follow.
    pub next_page: Option<JobId>,
    /// Workers quarantined now, after faults of their own.
    pub quarantined: Vec<QuarantinedWorker>,
}

/// A worker held back from leases after faults of its own.
#[derive(Debug, Clone, PartialEq)]
pub struct QuarantinedWorker {
    /// Its id.
    pub id: WorkerId,
    /// Its hostname.
    pub hostname: String,
    /// Milliseconds until the quarantine ends.
    pub for_ms: Millis,
    /// Why.
    pub reason: String,
}

impl Snapshot {
    /// Jobs per phase, every phase listed.
    pub fn counts(&self) -> Vec<(Phase, usize)> {
        Phase::ALL.iter().map(|&p| (p, self.jobs.iter().filter(|j| j.phase == p).count())).collect()
    }

    /// Whether a job may still run.
    pub fn any_open(&self) -> bool {
        self.jobs.iter().any(|j| j.phase.is_open())
    }
}

/// A snapshot of a store no coordinator is serving, read without writing.
pub fn from_store(store: &Store, sweep: Option<&SweepId>) -> Result<Snapshot, CoordError> {
    let sweeps = store.sweeps()?;
    let root = match sweep {
        Some(id) => match sweeps.iter().find(|s| s.answers_to(id)) {
            Some(s) => Some(s.id.clone()),
            None => return Err(CoordError::NotFound { what: "sweep", id: id.0.clone() }),
        },
        None => None,
    };
    let sweep = root.as_ref();
    // Only the runs of each sweep's current revision are in its views, and
    // a shared run is in each of its sweeps'.
    let (mut points, mut holders) = (HashMap::new(), HashMap::<JobId, Vec<SweepId>>::new());
    // Each gridded run's group label, by the sweep that shows it.
    let mut groups: HashMap<JobId, HashMap<SweepId, String>> = HashMap::new();
    for s in &sweeps {
        for i in s.members() {
            let (id, spec) = (s.run_id(i), &s.jobs[i]);
            if !s.file.grid.is_empty() {
                groups.entry(id.clone()).or_default().insert(s.id.clone(), s.file.grid.label(s.group(i) as usize));
            }
            holders.entry(id.clone()).or_default().push(s.id.clone());
            points.insert(id, (spec.w_j, spec.seed));
        }
    }
    // In memory only: older rows say "failed" for a cancelled job.
    let shown: Vec<Job> = store.jobs()?.into_iter().filter(|j| points.contains_key(&j.id)).collect();
    let mut table = JobTable::from_jobs(shown);
    table.upgrade_cancelled();
    let (mut closed, mut jobs, mut seen) = (HashSet::new(), vec![], HashSet::new());
    // Sweep by sweep in grid order, each run once, as a served listing.
    let order = sweeps.iter().flat_map(|s| s.current().map(|(id, _)| id)).filter(|id| seen.insert(id.clone()));
    for j in order.collect::<Vec<_>>().iter().filter_map(|id| table.get(id)) {
        let held = holders.get(&j.id).map_or(&[][..], Vec::as_slice);
        if j.state == JobState::Cancelled {
            closed.extend(held.iter().cloned());
        }
        if sweep.is_none_or(|id| held.contains(id)) {
            let (w_j, seed) = points.get(&j.id).copied().unwrap_or((f64::NAN, 0));
            let status = JobStatus::of(j, w_j, seed, None).shown_in(held);
            // As a served listing has it: the listed sweep's group, else
            // that of another sweep with a [grid] that shows it.
            let of = groups.get(&j.id);
            let label = std::iter::once(&status.sweep).chain(&status.also).find_map(|s| of?.get(s)).cloned();
            let label = label.unwrap_or_default();
            jobs.push(status.in_group(label));
        }
    }
    let wanted = |s: &SweepId| sweep.is_none_or(|id| s == id);
    // An adaptive sweep's standing, as the scheduler's last decision has it
    // (the rows are copied only when a listed sweep is adaptive).
    let adaptive = sweeps.iter().any(|s| wanted(&s.id) && s.file.adaptive.is_some());
    let rows: Vec<Job> = if adaptive { table.jobs().cloned().collect() } else { vec![] };
    let mut listed = Vec::new();
    for s in sweeps.into_iter().filter(|s| wanted(&s.id)) {
        let standing = standing::standing(store, &s, &rows)?;
        let (started, ended) = span(s.current().filter_map(|(id, _)| table.get(&id)));
        listed.push(SweepStatus {
            cancelled: closed.contains(&s.id),
            id: s.id,
            name: s.file.name,
            note: standing.as_ref().map(|st| st.note.clone()).unwrap_or_default(),
            outlook: standing.map(|st| st.outlook),
            started,
            ended,
        });
    }
    let sweeps = listed;
    Ok(Snapshot {
        sweeps,
        jobs,
        workers_alive: 0,
        eta_seconds: None,
        eta_range: None,
        next_page: None,
        quarantined: vec![],
    })
}

/// When the first of `jobs` was first leased (of the attempts kept), and,
/// once none is open, when the last ended.
pub fn span<'a>(jobs: impl IntoIterator<Item = &'a Job>) -> (Option<Millis>, Option<Millis>) {
    let (mut started, mut ended, mut open) = (None::<Millis>, None::<Millis>, false);
    for j in jobs {
        open |= !j.state.is_final();
        for a in &j.history {
            started = Some(started.map_or(a.started, |s| s.min(a.started)));
            if let Some(e) = &a.ended {
                ended = Some(ended.map_or(e.at, |x| x.max(e.at)));
            }
        }
    }
    (started, ended.filter(|_| !open && started.is_some()))
}
