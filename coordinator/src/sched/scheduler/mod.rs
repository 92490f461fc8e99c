//! The scheduler: the job table in memory, written through to the store on
//! every transition, plus the worker registry. Every method takes the
//! current time, so the whole scheduler runs in tests without a clock or a
//! socket; the gRPC service is a thin adapter over it.
//!
//! Every transition that matters after a crash (submit, register,
//! checkpoint, result, failure, release, expiry, cancel, and a "done"
//! answer) is flushed to disk before it is acknowledged, outside the table's
//! lock, so concurrent requests share one fsync. Heartbeats and leases are
//! not flushed, nor even written at once (the next [`Scheduler::tick`]
//! writes their rows): a lost renewal is harmless, since a restart gives every live
//! lease a fresh grace period, and a lost lease only means the job is queued
//! again; its worker learns at its next heartbeat that the lease is gone and
//! stops, and no result ever depends on an unflushed lease.
//!
//! Lock discipline: the table lock guards memory only, and no store call
//! runs under it, nor any wait for one. A transition changes memory under
//! the table lock and takes a ticket there, then releases the lock and
//! writes its rows in its ticket's turn ([`Scheduler::write_behind`],
//! [`crate::sched::write_order`]): rows reach the store in the order their
//! transitions happened, while heartbeats (memory only) never wait on the
//! store. Checkpoint bytes move in no lock and no turn: they are staged
//! under their attempt, and only the small head that points at them is
//! committed, after the attempt is checked again; a finished run's final
//! nets are copied before its transition, and only their pointer is
//! committed with its result.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::{Mutex, MutexGuard};

use worker::JobSpec;

use crate::analysis::adaptive::outlook::{Outlook, WeightOutlook};
use crate::error::CoordError;
use crate::model::attempts::Blame;
use crate::model::ids::Millis;
use crate::model::ids::{Attempt, JobId, RunKey, SweepId, WorkerId};
use crate::model::jobs::{now_ms, Completion, Failure, Job, JobState, JobTable, CANCELLED};
use crate::model::sweep_file::Sweep;
use crate::model::worker_keys::{self, SessionKey, Sessions};
use crate::query::run_files;
use crate::query::runs::{self, Detail, SweepData};
use crate::query::snapshot::{Snapshot, SweepStatus};
use crate::sched::live::{self, LiveCurve};
use crate::sched::pace::{OpenJob, Pace};
use crate::sched::plausible;
use crate::sched::quarantine::Quarantine;
use crate::sched::registrations::Registrations;
use crate::sched::requests::{Beat, LeaseProgress, LeaseRef, LeaseReply, Submitted};
use crate::sched::write_order::WriteOrder;
use crate::store::{CheckpointHead, Compaction, JobResult, KeptNets, Store, StoreError, WorkerRecord};

/// The most sweeps stored at once, so that the sweep list of a status
/// answer stays far inside the message limit.
pub const MAX_SWEEPS: usize = 10_000;

/// Heartbeat-dirty rows written per write-lock acquisition by
/// [`Scheduler::tick`].
const DIRTY_BATCH: usize = 32;

/// A stored sweep, as memory keeps it.
/// An adaptive sweep's latest decision, as the views need it.
#[derive(Debug, Clone, Default)]
struct Decided {
    /// What `status` says of it.
    note: String,
    /// The runs it may still add.
    outlook: Outlook,
    /// Each open weight's.
    weights: Vec<WeightOutlook>,
}

struct SweepEntry {
    name: String,
    /// Its current revision's content id.
    current: SweepId,
    /// Its current revision's runs, in grid order: its own and those it
    /// shares ([`Sweep::shared`]).
    members: Vec<JobId>,
    /// Each member's `(w_j, seed)`, in the same order: a listing of
    /// 100,000 runs reads them here, not from each run's spec.
    at: Vec<(f64, u64)>,
    /// Whether it has an `[adaptive]` table: only then does a finish
    /// read its record to decide.
    adaptive: bool,
    /// Each run's setting group, as an index into `labels`; empty
    /// without a `[grid]`.
    groups: HashMap<JobId, u32>,
    /// Each setting group's label.
    labels: Vec<String>,
}

impl SweepEntry {
    /// What memory keeps of `sweep`.
    fn of(sweep: &Sweep) -> Self {
        Self {
            name: sweep.file.name.clone(),
            current: sweep.current_id().clone(),
            members: sweep.current().map(|(id, _)| id).collect(),
            at: sweep.current().map(|(_, spec)| (spec.w_j, spec.seed)).collect(),
            adaptive: sweep.file.adaptive.is_some(),
            groups: match sweep.file.grid.is_empty() {
                true => HashMap::new(),
                false => sweep.members().into_iter().map(|i| (sweep.run_id(i), sweep.group(i))).collect(),
            },
            // A validated grid has at most MAX_RUNS groups.
            labels: match sweep.file.grid.is_empty() {
                true => vec![],
                false => (0..sweep.file.grid.groups() as usize).map(|g| sweep.file.grid.label(g)).collect(),
            },
        }
    }
}

struct Inner {
    table: JobTable,
    specs: HashMap<JobId, JobSpec>,
    /// Sweeps by id, for snapshots and revisions.
    sweeps: BTreeMap<SweepId, SweepEntry>,
    /// The sweep each later revision's content id names.
    aliases: HashMap<SweepId, SweepId>,
    /// The sweeps whose current revision shows each run (`shared`); a
    /// run with none is dropped: stored, in no view.
    holders: HashMap<JobId, Vec<SweepId>>,
    /// Every sweep's own runs by key, for later sweeps to share.
    by_key: HashMap<RunKey, JobId>,
    /// Where each adaptive sweep stands, from its latest decision, and
    /// the runs it may still add.
    notes: HashMap<SweepId, Decided>,
    /// Each job's committed checkpoint.
    heads: HashMap<JobId, CheckpointHead>,
    workers: HashMap<WorkerId, WorkerRecord>,
    /// Jobs whose progress changed in memory only (heartbeats).
    dirty: HashSet<JobId>,
    /// How fast jobs go, for the ETA.
    pace: Pace,
    /// Running jobs' training curves, from heartbeats.
    live: HashMap<JobId, LiveCurve>,
    /// Workers held back after faults of their own.
    quarantine: Quarantine,
}

/// The scheduler's state.
pub struct Scheduler {
    store: Store,
    inner: Mutex<Inner>,
    /// Workers' key digests, for the check every worker call makes first,
    /// outside the table lock.
    sessions: Sessions,
    /// Turns at writing the store: see the module docs.
    writes: WriteOrder,
    /// The turn at changing a sweep's record (a revision, or an adaptive
    /// sweep growing): each reads the record, decides, and writes it back
    /// in its turn, so none decides from a record another is changing.
    growing: Mutex<()>,
    /// The rate workers may register at.
    registrations: Mutex<Registrations>,
    /// Lease time to live, ms.
    pub lease_ttl: Millis,
    /// When the checkpoint database is compacted.
    compaction: Compaction,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding a lock cannot leave the table half-updated
    // (each transition is one assignment), so poisoning is ignored.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn not_found(what: &'static str, id: &str) -> CoordError {
    CoordError::NotFound { what, id: id.to_owned() }
}

impl Scheduler {
    /// Loads everything from `store`; live leases get a fresh `lease_ttl`
    /// from `now`, so workers that outlived a coordinator restart keep them.
    pub fn open(store: Store, lease_ttl: Millis, now: Millis) -> Result<Self, CoordError> {
        let mut table = JobTable::from_jobs(store.jobs()?);
        table.regrace(now, lease_ttl);
        table.upgrade_cancelled();
        store.put_jobs(table.jobs())?;
        let (mut specs, mut sweeps, mut aliases) = (HashMap::new(), BTreeMap::new(), HashMap::new());
        let stored = store.sweeps()?;
        for sweep in &stored {
            // A shared run's spec is its owner's.
            for (i, spec) in sweep.jobs.iter().enumerate().filter(|(i, _)| sweep.owns(*i)) {
                specs.insert(sweep.run_id(i), spec.clone());
            }
            for alias in &sweep.revisions {
                aliases.insert(alias.clone(), sweep.id.clone());
            }
            sweeps.insert(sweep.id.clone(), SweepEntry::of(sweep));
        }
        let mut heads = HashMap::new();
        for job in table.jobs() {
            if let Some(head) = store.checkpoint_head(&job.id)? {
                heads.insert(job.id.clone(), head);
            }
        }
        let workers: HashMap<_, _> = store.workers()?.into_iter().map(|w| (w.id.clone(), w)).collect();
        let sessions = Sessions::default();
        for w in workers.values() {
            sessions.bind(w.id.clone(), &w.session_digest);
        }
        let inner = Inner {
            table,
            specs,
            sweeps,
            aliases,
            holders: HashMap::new(),
            by_key: HashMap::new(),
            notes: HashMap::new(),
            heads,
            workers,
            dirty: HashSet::new(),
            pace: Pace::default(),
            live: HashMap::new(),
            quarantine: Quarantine::default(),
        };
        let mut inner = inner;
        for sweep in &stored {
            inner.index_keys(sweep);
        }
        // Leases go sweep by sweep, each in the order its runs were added.
        inner.table.rank(
            stored
                .iter()
                .flat_map(|s| (0..s.jobs.len()).filter(|&i| s.owns(i)).map(|i| s.run_id(i)))
                .collect::<Vec<_>>()
                .iter(),
        );
        inner.rebuild_holders();
        store.event("coordinator started")?;
        let compaction = Compaction::default();
        let growing = Mutex::new(());
        let writes = WriteOrder::default();
        let registrations = Mutex::default();
        let state =
            Self { store, inner: Mutex::new(inner), sessions, writes, growing, registrations, lease_ttl, compaction };
        state.shrink();
        // A crash may fall between a result and the decision after it:
        // every adaptive sweep decides again, from what is stored.
        state.grow_all();
        Ok(state)
    }

    /// The same, compacting the checkpoint database by `policy` instead of
    /// the default.
    pub fn with_compaction(mut self, policy: Compaction) -> Self {
        self.compaction = policy;
        self.shrink();
        self
    }

    /// Compacts the checkpoint database once retired runs have left most
    /// of its file dead ([`Compaction`]). Called
    /// with no lock held, after the retirement is durable; a failure costs
    /// disk only, so it is logged and never the caller's.
    fn shrink(&self) {
        let t = std::time::Instant::now();
        match self.store.compact_checkpoints_if(self.compaction) {
            Ok(Some(c)) => tracing::info!(
                before_mb = c.before / 1_000_000,
                after_mb = c.after / 1_000_000,
                live_mb = c.copied / 1_000_000,
                ms = t.elapsed().as_millis() as u64,
                "compacted the checkpoint database"
            ),
            Ok(None) => {}
            Err(e) => tracing::warn!(error = %e, "compacting the checkpoint database failed; it stays as it was"),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        lock(&self.inner)
    }

    /// Releases the table lock and runs `write` on the store in transition
    /// order: the ticket is taken before `inner` is dropped, the turn
    /// waited for after.
    fn write_behind<T>(
        &self,
        inner: MutexGuard<'_, Inner>,
        write: impl FnOnce(&Store) -> Result<T, StoreError>,
    ) -> Result<T, CoordError> {
        let ticket = self.writes.ticket();
        drop(inner);
        let _turn = self.writes.wait(ticket);
        Ok(write(&self.store)?)
    }

    /// The nets of `by`'s job's newest checkpoint, copied to its final
    /// networks ahead of the transition that retires it, if `by` holds the
    /// lease (else nothing: the transition will be refused or a duplicate).
    fn keep_final_nets(&self, by: &LeaseRef) -> Result<KeptNets, CoordError> {
        let head = {
            let inner = self.lock();
            let holder = inner.table.check(&by.job, &by.worker, by.attempt).is_ok();
            inner.heads.get(&by.job).copied().filter(|_| holder)
        };
        Ok(self.store.keep_final_nets(&by.job, head)?)
    }

    /// The store, for read-only queries.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// Validates and stores a sweep, or revises the stored one of its name
    /// ([`Scheduler::submit_with`], refusing a change of what its runs are).
    pub fn submit(&self, toml_text: &str) -> Result<Submitted, CoordError> {
        self.submit_with(toml_text, false, now_ms())
    }

    /// Stores a new sweep and its jobs; `sweep` is known by no name yet.
    /// Runs another sweep stored already are shared, not made again. Called
    /// in the turn at changing sweep records.
    fn create(&self, mut sweep: Sweep) -> Result<Submitted, CoordError> {
        {
            let inner = self.lock();
            let stored = inner.sweeps.len();
            if stored >= MAX_SWEEPS {
                let reason = format!("{stored} sweeps are stored, the most there may be; delete some first");
                return Err(CoordError::Invalid { field: "sweep".into(), reason });
            }
            let found = inner.elsewhere(sweep.keys.iter(), &sweep.id);
            for (i, key) in sweep.keys.iter().enumerate() {
                if let Some(id) = found.get(key) {
                    sweep.shared.insert(i as u32, id.clone());
                }
            }
        }
        let own: Vec<usize> = (0..sweep.jobs.len()).filter(|&i| sweep.owns(i)).collect();
        let jobs: Vec<Job> = own.iter().map(|&i| new_job(&sweep, i, &sweep.jobs[i])).collect();
        let (n, shared) = (sweep.jobs.len(), sweep.shared.len());
        // The store decides "new" in one write turn, so two racing
        // submissions of one sweep store its jobs once.
        let created = self.store.put_sweep_if_new(&sweep, &jobs)?;
        if created {
            let mut inner = self.lock();
            for (job, &i) in jobs.into_iter().zip(&own) {
                inner.specs.insert(job.id.clone(), sweep.jobs[i].clone());
                inner.table.insert(job);
            }
            inner.index_keys(&sweep);
            let entry = SweepEntry::of(&sweep);
            let members = entry.members.clone();
            inner.sweeps.insert(sweep.id.clone(), entry);
            inner.hold(&sweep.id, &members);
            // A shared run another sweep cancelled is wanted again.
            let why = format!("wanted by sweep {}", sweep.id);
            let back: Vec<JobId> =
                sweep.shared.values().filter(|id| inner.table.requeue_cancelled(id, &why)).cloned().collect();
            let back: Vec<Job> = back.iter().filter_map(|id| inner.table.get(id).cloned()).collect();
            let event = format!("sweep {} submitted: {n} jobs, {shared} of them shared with other sweeps", sweep.id);
            self.write_behind(inner, |s| {
                s.put_jobs(&back)?;
                s.event(&event)
            })?;
        }
        self.store.flush()?;
        Ok(Submitted { sweep: sweep.id, jobs: n, created, revised: None, shared })
    }

    /// Deletes a sweep: its jobs, results and checkpoints; refused while a
    /// job of it is leased, unless `force` (its worker is then told to stop
    /// at its next heartbeat, and its reports find no job). Returns the jobs
    /// removed.
    pub fn delete(&self, sweep: &SweepId, force: bool) -> Result<usize, CoordError> {
        // The turn at changing sweep records: no sweep comes to share a run
        // of this one while it goes.
        let _turn = lock(&self.growing);
        let mut inner = self.lock();
        let sweep = &Self::root(&inner, sweep)?;
        inner.check_unshared(sweep)?;
        let leased = inner.table.jobs().filter(|j| &j.sweep == sweep && matches!(j.state, JobState::Leased { .. }));
        let leased = leased.count();
        if leased > 0 && !force {
            return Err(CoordError::Invalid {
                field: "sweep".into(),
                reason: format!("{leased} of its jobs are running; cancel it first, or pass --force"),
            });
        }
        let jobs = inner.table.remove_sweep(sweep);
        inner.sweeps.remove(sweep);
        inner.aliases.retain(|_, root| root != sweep);
        let gone: HashSet<&JobId> = jobs.iter().map(|j| &j.id).collect();
        inner.by_key.retain(|_, id| !gone.contains(id));
        inner.rebuild_holders();
        for job in &jobs {
            inner.specs.remove(&job.id);
            inner.heads.remove(&job.id);
            inner.dirty.remove(&job.id);
            inner.pace.forget(&job.id);
        }
        let ids: Vec<JobId> = jobs.iter().map(|j| j.id.clone()).collect();
        let event = format!("sweep {sweep} deleted: {} jobs", ids.len());
        self.write_behind(inner, |s| {
            s.delete_sweep(sweep, &ids)?;
            s.event(&event)
        })?;
        self.store.flush()?;
        // The sweep is gone for good: its checkpoint bytes go after.
        for id in &ids {
            self.store.discard_all_checkpoints(id)?;
        }
        Ok(ids.len())
    }
}

/// The longest failure reason kept, in bytes: the rest of a longer one
/// (a worker controls it) is cut.
const MAX_REASON_BYTES: usize = 2000;

/// `text` cut to at most `max` bytes, on a character boundary.
fn truncate(text: &str, max: usize) -> String {
    if text.len() <= max {
        return text.to_owned();
    }
    let end = (0..=max).rev().find(|&i| text.is_char_boundary(i)).unwrap_or(0);
    format!("{}…", &text[..end])
}

fn sanitize(host: &str) -> String {
    let s: String = host.chars().filter(|c| c.is_ascii_alphanumeric() || *c == '-').take(32).collect();
    if s.is_empty() {
        "host".into()
    } else {
        s
    }
}

#[cfg(test)]
mod tests;

mod leases;
pub use leases::{MAX_HOSTNAME_BYTES, MAX_SLOTS};
mod views;

mod eta;

mod revise;

mod adapt;

mod shared;

mod checkpoints;
pub use checkpoints::Upload;
pub use revise::Retried;

/// Job `i` of `sweep`, queued, as a submission or revision adds it.
fn new_job(sweep: &Sweep, i: usize, spec: &JobSpec) -> Job {
    Job {
        id: sweep.run_id(i),
        sweep: sweep.id.clone(),
        state: JobState::Queued,
        attempt: Attempt(0),
        failures: 0,
        max_attempts: sweep.file.max_attempts,
        reasons: vec![],
        progress: (0, spec.train_steps + spec.test_steps),
        history: Vec::new(),
    }
}
