//! All coordinator state in sled, one tree per keyspace: `sweeps`, `jobs`
//! (the job table rows, leases and attempts included), `workers`,
//! `checkpoints` (each job's newest nets and state), `replay` (each job's
//! replay chunks), `results` (metrics, training records, traces) and
//! `events` (an append-only log). Writes that must land together, such as a
//! sweep with its jobs or a result with its job's state, are one change,
//! atomic without sled transactions ([`change`]).
//!
//! A checkpoint is written in two steps, so that its bytes never wait on
//! (or hold up) the job table: its files are staged under the uploading
//! attempt, `<job>/a<attempt>/<file>` in `replay` and `checkpoints`, and then
//! `<job>/head` (attempt and step) is committed with the job row. Readers
//! follow the head, so a staged checkpoint that is never committed (a
//! superseded attempt) is never read. Stores of earlier layouts are
//! upgraded when opened for writing, in one module ([`migrate`]).
//!
//! A directory that is not a coordinator store, or is one of another format
//! version, or a store damaged so that opening it would lose acknowledged
//! writes, is refused before anything is written to it ([`store_open`]).
//!
//! [`store_open`]: crate::store::open

pub(crate) mod bulk;
mod durable;
pub mod file_bytes;
pub mod fsync_times;
mod migrate;
mod open;
mod records;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::model::ids::{JobId, SweepId, WorkerId};
use crate::model::jobs::Job;
use crate::model::sweep_file::Sweep;
use crate::store::bulk::Bulk;
use crate::store::durable::Durable;
use open::Seal;

/// What this build writes in `meta/format`. Format 1 stores are upgraded
/// to it when opened for writing ([`migrate`]).
pub const FORMAT: &str = "mergesweep-coordinator/2";

/// Why the store failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The directory holds something else.
    #[error("{path} is not a coordinator data directory: {reason}")]
    NotOurs {
        /// The directory.
        path: String,
        /// What was found.
        reason: String,
    },
    /// A read-only command was pointed at a path with no store in it.
    #[error("{path} holds no coordinator store ({reason}); pass the --data directory of `serve` or `sweep`")]
    Missing {
        /// The path.
        path: String,
        /// What is there instead.
        reason: &'static str,
    },
    /// Another process holds the store (sled locks it).
    #[error(
        "{path} is in use by another process (a running coordinator?): stop it, or query it with --coordinator URL"
    )]
    Locked {
        /// The directory.
        path: String,
    },
    /// The directory or its files cannot be read or written.
    #[error("cannot open {path}: {reason}")]
    Access {
        /// The directory.
        path: String,
        /// The operating system's reason.
        reason: String,
    },
    /// sled found its files damaged.
    #[error("{path} is damaged: {reason}")]
    Damaged {
        /// The directory.
        path: String,
        /// sled's reason.
        reason: String,
    },
    /// The directory was written by an incompatible version.
    #[error("{path} holds store format `{found}`, this coordinator reads `{FORMAT}`")]
    Incompatible {
        /// The directory.
        path: String,
        /// The format found.
        found: String,
    },
    /// A read-only command was pointed at a store of an earlier format,
    /// which only an open for writing upgrades.
    #[error(
        "{path} holds a store of format `{found}` (an earlier release): upgrade it in place once with \
         `coordinator migrate --data {path}` (or by starting `coordinator serve` or `sweep` on it), then query it"
    )]
    Outdated {
        /// The directory.
        path: String,
        /// The format found.
        found: &'static str,
    },
    /// sled failed.
    #[error("store: {0}")]
    Sled(#[from] sled::Error),
    /// A stored value does not decode.
    #[error("store: corrupt value in `{tree}`: {reason}")]
    Corrupt {
        /// The tree.
        tree: &'static str,
        /// The decode error.
        reason: String,
    },
}

/// A registered worker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkerRecord {
    /// Its id.
    pub id: WorkerId,
    /// Its host, as it said.
    pub hostname: String,
    /// Jobs it runs at once.
    pub slots: u32,
    /// Last time it was heard from, ms since the epoch.
    pub last_seen: u64,
    /// SHA-256 of its session key, hex ([`crate::model::worker_keys`]); empty in
    /// records of releases before sessions.
    #[serde(default)]
    pub session_digest: String,
}

/// A result encoded for the store, done before any lock is taken.
#[derive(Debug, Clone)]
pub(crate) struct EncodedResult {
    metrics: Vec<u8>,
    records: Vec<u8>,
    traces: Vec<u8>,
}

/// One event of the log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Event {
    /// Its number: later events have larger ones (`event_log`'s `after`).
    pub id: u64,
    /// When it was logged (Unix milliseconds); `None` for events logged
    /// before their times were kept.
    pub at: Option<crate::model::ids::Millis>,
    /// What happened.
    pub text: String,
}

/// An event as stored.
#[derive(Serialize, Deserialize)]
struct StoredEvent {
    at: crate::model::ids::Millis,
    text: String,
}

/// The result of a finished job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobResult {
    /// `sim_core::RunMetrics`.
    pub metrics: sim_core::RunMetrics,
    /// Training records as JSON (`worker::EpisodeRecord`s).
    pub records: Vec<worker::EpisodeRecord>,
    /// Named traces as JSON.
    pub traces_json: String,
}

/// Group commit: writes bump `written`; a flush makes everything written
/// before it started durable, so a writer whose write is already covered by
/// a finished (or running) flush does not fsync again.
struct Durability {
    written: AtomicU64,
    durable: AtomicU64,
    /// The number of the last flush, under the lock that serialises them.
    flushing: Mutex<u64>,
    /// How long each fsync of the store took.
    times: crate::store::fsync_times::FsyncTimes,
    /// Why the store can write no more ([`Store::failed`]).
    failed: Mutex<Option<String>>,
    /// What makes each flush durable, which sled's is not
    /// ([`crate::store::durable`]).
    files: Durable,
}

/// The store.
#[derive(Clone)]
pub struct Store {
    sync: Arc<Durability>,
    /// Where each flush is sealed; `None` for a read-only scratch copy.
    seal: Option<Arc<Seal>>,
    /// The scratch copy a read-only open queries, removed with the last
    /// handle.
    _scratch: Option<Arc<tempfile::TempDir>>,
    /// The checkpoint bytes ([`crate::store::bulk`]); `None` in a read-only
    /// open, which never reads them.
    bulk: Option<Arc<Bulk>>,
    /// Keys whose bytes go from `bulk` once their pointers' removal is
    /// durable (at the next flush).
    pending: Arc<Mutex<Vec<Vec<u8>>>>,
    /// What opening it upgraded, if it was of an earlier format.
    upgraded: Option<Upgraded>,
    /// The write turn ([`Store::writing`]).
    turns: Arc<Mutex<()>>,
    db: sled::Db,
    meta: sled::Tree,
    sweeps: sled::Tree,
    jobs: sled::Tree,
    workers: sled::Tree,
    checkpoints: sled::Tree,
    replay: sled::Tree,
    results: sled::Tree,
    records: sled::Tree,
    traces: sled::Tree,
    events: sled::Tree,
}

/// A `results` value: the metrics alone, so that queries of a sweep's front
/// never decode training records.
#[derive(Serialize, Deserialize)]
struct StoredResult {
    metrics: sim_core::RunMetrics,
    /// The training curve in [`SPARK_POINTS`] blocks of episodes, each its
    /// mean return: what the run table's sparkline draws without reading
    /// the records. Absent in results stored before it was kept.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    spark: Vec<f32>,
}

/// Points of a stored result's sparkline.
pub const SPARK_POINTS: usize = 24;

/// `records`' returns in at most [`SPARK_POINTS`] consecutive blocks of
/// (nearly) equal size, each its mean.
pub fn spark(records: &[worker::EpisodeRecord]) -> Vec<f32> {
    let n = records.len();
    let blocks = n.min(SPARK_POINTS);
    (0..blocks)
        .map(|b| {
            let block = &records[b * n / blocks..(b + 1) * n / blocks];
            (block.iter().map(|r| r.episode_return).sum::<f64>() / block.len() as f64) as f32
        })
        .collect()
}

fn enc<T: Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec(v).expect("store values always serialise")
}

fn dec<T: DeserializeOwned>(tree: &'static str, bytes: &[u8]) -> Result<T, StoreError> {
    serde_json::from_slice(bytes).map_err(|e| StoreError::Corrupt { tree, reason: e.to_string() })
}

impl Store {
    /// Stores a sweep and its jobs together, unless the sweep is stored
    /// already (then nothing is written: its jobs may have moved on).
    /// Returns whether it was new.
    pub(crate) fn put_sweep_if_new(&self, sweep: &Sweep, jobs: &[Job]) -> Result<bool, StoreError> {
        let change = Self::sweep_change(sweep, jobs);
        let turn = self.writing();
        if self.sweeps.get(sweep.id.0.as_bytes())?.is_some() {
            return Ok(false);
        }
        turn.apply(&change)?;
        Ok(true)
    }

    /// Stores a revised sweep with the job rows it adds or changes, in one
    /// change (the scheduler has checked, in memory, that the sweep's
    /// revision is still the one it revised).
    pub(crate) fn put_revision(&self, sweep: &Sweep, jobs: &[Job]) -> Result<(), StoreError> {
        self.apply(&Self::sweep_change(sweep, jobs))
    }

    /// A sweep with the job rows it adds or changes.
    fn sweep_change(sweep: &Sweep, jobs: &[Job]) -> Change {
        let mut c = Change::default();
        c.put(Tree::Sweeps, sweep.id.0.as_bytes(), enc(sweep));
        for job in jobs {
            c.put(Tree::Jobs, job.id.0.as_bytes(), enc(job));
        }
        c
    }

    /// Removes a sweep with its job rows and results, atomically.
    pub(crate) fn delete_sweep(&self, sweep: &SweepId, jobs: &[JobId]) -> Result<(), StoreError> {
        let mut c = Change::default();
        c.remove(Tree::Sweeps, sweep.0.as_bytes());
        for id in jobs {
            for tree in [Tree::Jobs, Tree::Results, Tree::Records, Tree::Traces] {
                c.remove(tree, id.0.as_bytes());
            }
        }
        self.apply(&c)
    }

    /// A sweep.
    pub fn sweep(&self, id: &SweepId) -> Result<Option<Sweep>, StoreError> {
        self.sweeps.get(id.0.as_bytes())?.map(|v| dec("sweeps", &v)).transpose()
    }

    /// Every sweep.
    pub fn sweeps(&self) -> Result<Vec<Sweep>, StoreError> {
        self.sweeps.iter().values().map(|v| dec("sweeps", &v?)).collect()
    }

    /// A job row.
    pub fn job(&self, id: &JobId) -> Result<Option<Job>, StoreError> {
        self.jobs.get(id.0.as_bytes())?.map(|v| dec("jobs", &v)).transpose()
    }

    /// Every job row.
    pub fn jobs(&self) -> Result<Vec<Job>, StoreError> {
        self.jobs.iter().values().map(|v| dec("jobs", &v?)).collect()
    }

    /// Writes job rows. Each row stands alone, so they are plain inserts: a
    /// sled batch takes a tree-wide lock that waits for running flushes.
    pub fn put_jobs<'a>(&self, jobs: impl IntoIterator<Item = &'a Job>) -> Result<(), StoreError> {
        let _turn = self.writing();
        for job in jobs {
            self.jobs.insert(job.id.0.as_bytes(), enc(job))?;
        }
        self.wrote();
        Ok(())
    }

    /// Writes a worker.
    pub(crate) fn put_worker(&self, w: &WorkerRecord) -> Result<(), StoreError> {
        self.workers.insert(w.id.0.as_bytes(), enc(w))?;
        self.wrote();
        Ok(())
    }

    /// Every worker.
    pub fn workers(&self) -> Result<Vec<WorkerRecord>, StoreError> {
        self.workers.iter().values().map(|v| dec("workers", &v?)).collect()
    }

    /// Encodes a result for [`Store::put_result`].
    pub(crate) fn encode_result(result: &JobResult) -> EncodedResult {
        EncodedResult {
            metrics: enc(&StoredResult { metrics: result.metrics, spark: spark(&result.records) }),
            records: records::pack(&result.records),
            traces: result.traces_json.as_bytes().to_vec(),
        }
    }

    /// Records a result together with its job's new state: metrics,
    /// training records and traces in their own trees, atomically.
    pub(crate) fn put_result(&self, job: &Job, result: &EncodedResult, kept: KeptNets) -> Result<(), StoreError> {
        let key = job.id.0.as_bytes();
        let turn = self.writing();
        // The run is over: its checkpoints retire in the same change.
        let plan = self.retirement(&job.id, kept)?;
        let mut c = Change::default();
        c.put(Tree::Results, key, result.metrics.as_slice());
        c.put(Tree::Records, key, result.records.as_slice());
        c.put(Tree::Traces, key, result.traces.as_slice());
        c.put(Tree::Jobs, key, enc(job));
        plan.add_to(&mut c);
        turn.apply(&c)?;
        drop(turn);
        self.forget(plan.removed());
        Ok(())
    }

    /// A job's result, records and traces included.
    pub fn result(&self, job: &JobId) -> Result<Option<JobResult>, StoreError> {
        let key = job.0.as_bytes();
        let Some(stored) = self.results.get(key)?.map(|v| dec::<StoredResult>("results", &v)).transpose()? else {
            return Ok(None);
        };
        let records = match self.records.get(key)? {
            Some(v) => records::unpack(&v).map_err(|reason| StoreError::Corrupt { tree: "records", reason })?,
            None => Vec::new(),
        };
        let traces_json = match self.traces.get(key)? {
            Some(v) => String::from_utf8(v.to_vec())
                .map_err(|e| StoreError::Corrupt { tree: "traces", reason: e.to_string() })?,
            None => String::new(),
        };
        Ok(Some(JobResult { metrics: stored.metrics, records, traces_json }))
    }

    /// A finished job's sparkline points ([`spark`]); empty for results
    /// stored before they were kept.
    pub fn spark(&self, job: &JobId) -> Result<Vec<f32>, StoreError> {
        Ok(self
            .results
            .get(job.0.as_bytes())?
            .map(|v| dec::<StoredResult>("results", &v))
            .transpose()?
            .map_or(vec![], |r| r.spark))
    }

    /// A job's test metrics alone: what aggregation reads.
    pub fn metrics(&self, job: &JobId) -> Result<Option<sim_core::RunMetrics>, StoreError> {
        Ok(self
            .results
            .get(job.0.as_bytes())?
            .map(|v| dec::<StoredResult>("results", &v))
            .transpose()?
            .map(|m| m.metrics))
    }

    /// Appends to the event log, with the time now.
    pub(crate) fn event(&self, text: &str) -> Result<(), StoreError> {
        let id = self.db.generate_id()?;
        let stored = StoredEvent { at: crate::model::jobs::now_ms(), text: text.to_owned() };
        self.events.insert(id.to_be_bytes(), serde_json::to_vec(&stored).unwrap_or_default())?;
        self.wrote();
        Ok(())
    }

    /// The event log's texts, oldest first.
    pub fn events(&self) -> Result<Vec<String>, StoreError> {
        Ok(self.event_log(None, usize::MAX)?.into_iter().map(|e| e.text).collect())
    }

    /// At most `limit` events after event `after` (from the first without
    /// it), oldest first.
    pub fn event_log(&self, after: Option<u64>, limit: usize) -> Result<Vec<Event>, StoreError> {
        let from = after.map_or(0, |a| a.saturating_add(1));
        let mut out = Vec::new();
        for kv in self.events.range(from.to_be_bytes()..).take(limit) {
            let (k, v) = kv?;
            let id = k.as_ref().try_into().map(u64::from_be_bytes).unwrap_or(0);
            // Events before their times were kept are the bare text.
            let (at, text) = match serde_json::from_slice::<StoredEvent>(&v) {
                Ok(e) => (Some(e.at), e.text),
                Err(_) => (None, String::from_utf8_lossy(&v).into_owned()),
            };
            out.push(Event { id, at, text });
        }
        Ok(out)
    }

    fn wrote(&self) {
        self.sync.written.fetch_add(1, Ordering::SeqCst);
    }

    /// What opening the store upgraded: `None` when it was of this format.
    pub fn upgraded(&self) -> Option<Upgraded> {
        self.upgraded
    }

    /// How long the store's fsyncs have taken.
    pub fn fsync_times(&self) -> crate::store::fsync_times::FsyncReading {
        self.sync.times.read()
    }

    /// Bytes the store's databases take on disk, as sled counts them.
    pub fn disk_bytes(&self) -> u64 {
        let bulk = self.bulk.as_ref().and_then(|b| b.size_on_disk().ok()).unwrap_or(0);
        self.db.size_on_disk().unwrap_or(0) + bulk
    }

    /// Bytes free on the store's file system, for the headroom checkpoint
    /// bytes must leave (`serve --min-free-mb`).
    pub fn free_bytes(&self) -> Result<u64, StoreError> {
        self.sync
            .files
            .free_bytes()
            .map_err(|e| StoreError::Access { path: "the store's disk".into(), reason: e.to_string() })
    }

    /// Makes every write so far durable (fsync), sharing one flush among
    /// concurrent callers. A flush that fails leaves the store failed for
    /// good ([`Store::failed`]).
    pub fn flush(&self) -> Result<(), StoreError> {
        let flushed = self.flush_once();
        self.watched(flushed)
    }

    /// Why the store can write no more, if a flush failed: sled 0.34.7
    /// keeps the first I/O error of its write path (a full disk) and fails
    /// every later write with it, and a failed fsync leaves the state of
    /// the page cache unknown. Only a new process mends either: `serve`
    /// exits then, with a code of its own, for its supervisor to restart
    /// it (docs/operations.md, "Exit codes").
    pub fn failed(&self) -> Option<String> {
        self.sync.failed.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// `r`, recording an I/O error as the store's failure
    /// ([`Store::failed`]).
    pub(crate) fn watched<T>(&self, r: Result<T, StoreError>) -> Result<T, StoreError> {
        let io = matches!(&r, Err(StoreError::Sled(sled::Error::Io(_)) | StoreError::Access { .. }));
        if let (true, Err(e)) = (io, &r) {
            let mut failed = self.sync.failed.lock().unwrap_or_else(|p| p.into_inner());
            if failed.is_none() {
                tracing::error!("the store failed: {e}");
                *failed = Some(e.to_string());
            }
        }
        r
    }

    fn flush_once(&self) -> Result<(), StoreError> {
        let target = self.sync.written.load(Ordering::SeqCst);
        if self.sync.durable.load(Ordering::SeqCst) >= target {
            return Ok(());
        }
        let mut seq = self.sync.flushing.lock().unwrap_or_else(|p| p.into_inner());
        if self.sync.durable.load(Ordering::SeqCst) >= target {
            return Ok(()); // the flush we waited for covered our write
        }
        let covered = self.sync.written.load(Ordering::SeqCst);
        // The number lands with this flush; the seal names it once it has.
        self.meta.insert("seq", &(*seq + 1).to_be_bytes())?;
        let start = std::time::Instant::now();
        self.db.flush()?;
        // Before the flush counts: the log it made durable may point at them.
        self.sync
            .files
            .sync()
            .map_err(|e| StoreError::Access { path: "the store's files (fsync)".into(), reason: e.to_string() })?;
        self.sync.times.observe(start.elapsed());
        *seq += 1;
        if let Some(seal) = &self.seal {
            seal.write(*seq).map_err(|e| StoreError::Access { path: "seal".into(), reason: e.to_string() })?;
        }
        self.sync.durable.fetch_max(covered, Ordering::SeqCst);
        // Pointers removed before this flush are gone for good: so can
        // their bytes be. (Lost on a crash, they are orphans for `gc`.)
        let gone = std::mem::take(&mut *self.pending.lock().unwrap_or_else(|p| p.into_inner()));
        if let Some(bulk) = &self.bulk {
            for key in gone {
                bulk.remove(&key)?;
            }
        }
        Ok(())
    }
}

mod checkpoints;
impl Store {
    /// Queues the bytes of checkpoint files whose pointers were just
    /// removed, for removal after the next flush.
    pub(crate) fn forget(&self, keys: impl IntoIterator<Item = Vec<u8>>) {
        if self.bulk.is_some() {
            self.pending.lock().unwrap_or_else(|p| p.into_inner()).extend(keys);
        }
    }

    /// The checkpoint database, or why there is none.
    fn bulk(&self) -> Result<&Bulk, StoreError> {
        self.bulk.as_deref().ok_or_else(|| StoreError::Corrupt {
            tree: "checkpoints",
            reason: "checkpoint bytes are not opened by a read-only open".into(),
        })
    }
}

mod change;
mod staging;
mod usage;
pub use crate::store::bulk::Compacted;
use change::{Change, Tree};
pub(crate) use checkpoints::KeptNets;
pub use checkpoints::{CheckpointHead, StoredCheckpoint};
pub use migrate::Upgraded;
pub(crate) use staging::Staging;
pub use usage::{Amount, Collected, Compaction, Usage};

#[cfg(test)]
mod tests;

/// Runs `open` until sled's lock on the directory is free, for up to 10 s.
/// A handle dropped in this process can hold it a moment longer: its last
/// log write may still be running on sled's I/O pool, which owns the file.
#[cfg(test)]
pub(crate) fn once_released<T>(open: impl Fn() -> Result<T, StoreError>) -> Result<T, StoreError> {
    let start = std::time::Instant::now();
    loop {
        match open() {
            // `Locked` from a store's open; sled's own error from a bare
            // database's (`bulk`).
            Err(e) if held(&e) && start.elapsed() < std::time::Duration::from_secs(10) => {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            other => return other,
        }
    }
}

#[cfg(test)]
fn held(e: &StoreError) -> bool {
    match e {
        StoreError::Locked { .. } => true,
        StoreError::Sled(sled::Error::Io(io)) => io.to_string().contains("could not acquire lock"),
        _ => false,
    }
}
