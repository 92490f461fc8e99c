//! Each sweep's runs and aggregate (10,000 bootstrap resamples per metric
//! and weight: some 40 ms for a 100-run study on a 2-vCPU machine),
//! computed once per change of its runs' states rather than once per
//! viewer: fifty open dashboards refreshing every 2 s would otherwise
//! aggregate 25 times a second. A run's metrics are fixed once it has
//! succeeded, so the states of a sweep's runs (each run's phase) say
//! whether an entry still holds.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use crate::analysis::adaptive::Targets;
use crate::analysis::aggregate::Report;
use crate::analysis::bootstrap::Bootstrap;
use crate::analysis::compare::Comparison;
use crate::error::CoordError;
use crate::model::ids::{JobId, SweepId};
use crate::model::jobs::Phase;
use crate::output::pages::Figures;
use crate::query::curves::{self, Binned};
use crate::query::groups::GroupReport;
use crate::query::runs::{Detail, SweepData};
use crate::query::snapshot::Snapshot;
use crate::sched::scheduler::Scheduler;

/// Most sweeps kept; past it, the cache starts afresh (an entry costs a
/// query and an aggregation to rebuild, nothing more).
const MAX_SWEEPS: usize = 64;

/// The states an entry was computed from, as a digest of each run's id
/// and phase: a 100,000-run sweep's key is then 16 bytes, not a copy of
/// every id per view.
type Key = Arc<str>;

/// A sweep's runs and their aggregate.
#[derive(Clone)]
pub struct Aggregated {
    /// Its runs, with metrics.
    pub data: Arc<SweepData>,
    /// Their aggregate, with the default bootstrap.
    pub report: Arc<Report>,
    /// Where an adaptive sweep's targets stand against it.
    pub targets: Arc<Option<Targets>>,
    /// A sweep with a `[grid]`: each setting group's report (`report` is
    /// the first group's), and each group against the first; empty
    /// without one.
    pub groups: Arc<Vec<GroupReport>>,
    /// See `groups`.
    pub comparisons: Arc<Vec<Comparison>>,
    /// The runs `report` is of: `data`, or its first group's.
    pub shown: Arc<SweepData>,
    /// The sweep page's figures of them, drawn by the first view that
    /// needs them.
    pub figures: Arc<OnceLock<Figures>>,
    /// Names the run states these were computed from (a digest of them):
    /// a dashboard that shows the figures of this tag needs none sent.
    pub tag: Arc<str>,
}

/// Most runs whose binned training curves are kept (our choice): a page
/// draws at most [`crate::output::pages::MAX_CURVES`]; past it, the cache
/// starts afresh.
const MAX_BINNED: usize = 4096;

/// The cache, shared by the handlers.
#[derive(Default)]
pub struct Reports {
    entries: Mutex<HashMap<SweepId, (Key, Aggregated)>>,
    /// Finished runs' binned training curves: their records never change.
    binned: Mutex<HashMap<JobId, Arc<Binned>>>,
}

/// The key of `sweep`'s runs in `snap`, which is also its figures' tag:
/// the same for the same states, in any process (a browser keeps its
/// figures across a coordinator restart when nothing changed).
fn key(snap: &Snapshot, sweep: &SweepId) -> Key {
    let mut parts: Vec<&[u8]> = vec![sweep.0.as_bytes()];
    for j in snap.jobs.iter().filter(|j| j.in_sweep(sweep)) {
        parts.extend([j.id.0.as_bytes(), j.phase.as_str().as_bytes()]);
    }
    super::login::digest(&parts)[..16].into()
}

impl Reports {
    /// The runs and aggregate of `sweep`, whose snapshot is `snap`: from
    /// the cache while its runs' states are those it was computed from.
    /// The lock is never held over the query or the aggregation.
    pub fn get(&self, s: &Scheduler, sweep: &SweepId, snap: &Snapshot) -> Result<Aggregated, CoordError> {
        let key = key(snap, sweep);
        let lock = || self.entries.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((k, a)) = lock().get(sweep) {
            if *k == key {
                return Ok(a.clone());
            }
        }
        let data = s.results(Some(sweep), Detail::Metrics)?;
        let boot = Bootstrap::default();
        let (groups, comparisons) = match data.settings.is_empty() {
            true => (vec![], vec![]),
            false => {
                let groups = data.group_reports(boot);
                let comparisons = data.comparisons(&groups, &boot);
                (groups, comparisons)
            }
        };
        let shown = Arc::new(data.group(0));
        let (report, targets) = match groups.first() {
            Some(g) => (g.report.clone(), g.adaptive.clone()),
            None => data.report(boot),
        };
        let tag = key.clone();
        let a = Aggregated {
            groups: Arc::new(groups),
            comparisons: Arc::new(comparisons),
            shown,
            data: Arc::new(data),
            report: Arc::new(report),
            targets: Arc::new(targets),
            figures: Arc::default(),
            tag,
        };
        let mut entries = lock();
        if entries.len() >= MAX_SWEEPS && !entries.contains_key(sweep) {
            entries.clear();
        }
        entries.insert(sweep.clone(), (key, a.clone()));
        Ok(a)
    }

    /// The binned training curves of `runs` (each its id, phase and
    /// training budget): a running one's from its live curve, anew each
    /// time; a finished one's from its stored records, read once. The lock
    /// is never held over a read of the store.
    pub fn curves(
        &self,
        s: &Scheduler,
        runs: &[(&JobId, Phase, u64)],
    ) -> Result<HashMap<JobId, Arc<Binned>>, CoordError> {
        let lock = || self.binned.lock().unwrap_or_else(|p| p.into_inner());
        let mut out = HashMap::new();
        let mut missing = vec![];
        {
            let kept = lock();
            for &(id, phase, total) in runs {
                match (phase, kept.get(id)) {
                    (Phase::Leased, _) => {
                        if let Some(live) = s.live_curve(id) {
                            let points = live.points().iter().map(|p| (p.end_step, p.mean_return, p.episodes));
                            out.insert(id.clone(), Arc::new(curves::bin(points, total)));
                        }
                    }
                    (Phase::Queued, _) => {}
                    (_, Some(b)) => {
                        out.insert(id.clone(), b.clone());
                    }
                    (_, None) => missing.push((id, total)),
                }
            }
        }
        let mut read = vec![];
        for (id, total) in missing {
            if let Some(r) = s.store().result(id)? {
                let episodes = r.records.iter().map(|e| (e.end_step, e.episode_return, 1));
                read.push((id.clone(), Arc::new(curves::bin(episodes, total))));
            }
        }
        let mut kept = lock();
        if kept.len() + read.len() > MAX_BINNED {
            kept.clear();
        }
        for (id, b) in read {
            kept.insert(id.clone(), b.clone());
            out.insert(id, b);
        }
        Ok(out)
    }
}
