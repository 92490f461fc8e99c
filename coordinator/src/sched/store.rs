//! All coordinator state in sled, one tree per keyspace: `sweeps`, `jobs`
//! (the job table rows, leases and attempts included), `workers`,
//! `checkpoints` (each job's newest nets and state), `replay` (each job's
//! replay chunks), `results` (metrics, training records, traces) and
//! `events` (an append-only log). Writes that must land together, such as a
//! sweep with its jobs or a result with its job's state, are one transaction.
//!
//! A directory that is not a coordinator store, or is one of another format
//! version, is refused before anything is written to it.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use serde::{de::DeserializeOwned, Deserialize, Serialize};
use sled::transaction::{ConflictableTransactionError, TransactionError, Transactional};

use crate::sched::ids::{JobId, SweepId, WorkerId};
use crate::sched::jobs::Job;
use crate::sched::sweep_file::Sweep;

/// What this build writes in `meta/format`.
pub const FORMAT: &str = "mergesweep-coordinator/1";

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
    /// The directory was written by an incompatible version.
    #[error("{path} holds store format `{found}`, this coordinator reads `{FORMAT}`")]
    Incompatible {
        /// The directory.
        path: String,
        /// The format found.
        found: String,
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

impl From<TransactionError<StoreError>> for StoreError {
    fn from(e: TransactionError<StoreError>) -> Self {
        match e {
            TransactionError::Abort(e) => e,
            TransactionError::Storage(e) => StoreError::Sled(e),
        }
    }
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
}

/// A job's newest stored checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredCheckpoint {
    /// Its training step.
    pub step: u64,
    /// `(file name, bytes)`: replay chunks first, in order, then
    /// `ckpt-<step>/nets.safetensors` and `ckpt-<step>/state.json`.
    pub files: Vec<(String, Vec<u8>)>,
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
#[derive(Default)]
struct Durability {
    written: AtomicU64,
    durable: AtomicU64,
    flushing: Mutex<()>,
}

/// The store.
#[derive(Clone)]
pub struct Store {
    sync: Arc<Durability>,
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
/// never decode training records. Stores written before records had trees
/// of their own keep them here too.
#[derive(Serialize, Deserialize)]
struct StoredResult {
    metrics: sim_core::RunMetrics,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    records: Option<Vec<worker::EpisodeRecord>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    traces_json: Option<String>,
}

#[derive(Deserialize)]
struct MetricsOnly {
    metrics: sim_core::RunMetrics,
}

fn enc<T: Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec(v).expect("store values always serialise")
}

fn dec<T: DeserializeOwned>(tree: &'static str, bytes: &[u8]) -> Result<T, StoreError> {
    serde_json::from_slice(bytes).map_err(|e| StoreError::Corrupt { tree, reason: e.to_string() })
}

fn abort(e: StoreError) -> ConflictableTransactionError<StoreError> {
    ConflictableTransactionError::Abort(e)
}

impl Store {
    /// Opens (or creates) the store in `dir`.
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        let path = dir.display().to_string();
        if dir.exists() {
            if !dir.is_dir() {
                return Err(StoreError::NotOurs { path, reason: "it is a file".into() });
            }
            let entries: Vec<_> = std::fs::read_dir(dir)
                .map_err(|e| StoreError::NotOurs { path: path.clone(), reason: e.to_string() })?
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect();
            if !entries.is_empty() && !entries.iter().any(|e| e == "conf") {
                let reason = format!("it holds other files ({})", entries.join(", "));
                return Err(StoreError::NotOurs { path, reason });
            }
        }
        let db = sled::open(dir).map_err(|e| StoreError::NotOurs { path: path.clone(), reason: e.to_string() })?;
        let meta = db.open_tree("meta")?;
        match meta.get("format")? {
            Some(found) if found.as_ref() == FORMAT.as_bytes() => {}
            Some(found) => {
                return Err(StoreError::Incompatible { path, found: String::from_utf8_lossy(&found).into_owned() })
            }
            None if db.tree_names().len() > 2 || !db.is_empty() => {
                return Err(StoreError::NotOurs { path, reason: "a sled database without our format marker".into() })
            }
            None => {
                meta.insert("format", FORMAT)?;
            }
        }
        Ok(Self {
            sync: Arc::default(),
            sweeps: db.open_tree("sweeps")?,
            jobs: db.open_tree("jobs")?,
            workers: db.open_tree("workers")?,
            checkpoints: db.open_tree("checkpoints")?,
            replay: db.open_tree("replay")?,
            results: db.open_tree("results")?,
            records: db.open_tree("records")?,
            traces: db.open_tree("traces")?,
            events: db.open_tree("events")?,
            meta,
            db,
        })
    }

    /// Stores a new sweep and its jobs together.
    pub fn put_sweep(&self, sweep: &Sweep, jobs: &[Job]) -> Result<(), StoreError> {
        (&self.sweeps, &self.jobs).transaction(|(s, j)| {
            s.insert(sweep.id.0.as_bytes(), enc(sweep))?;
            for job in jobs {
                j.insert(job.id.0.as_bytes(), enc(job))?;
            }
            Ok(())
        })?;
        self.wrote();
        Ok(())
    }

    /// A sweep.
    pub fn sweep(&self, id: &SweepId) -> Result<Option<Sweep>, StoreError> {
        self.sweeps.get(id.0.as_bytes())?.map(|v| dec("sweeps", &v)).transpose()
    }

    /// Every sweep.
    pub fn sweeps(&self) -> Result<Vec<Sweep>, StoreError> {
        self.sweeps.iter().values().map(|v| dec("sweeps", &v?)).collect()
    }

    /// Every job row.
    pub fn jobs(&self) -> Result<Vec<Job>, StoreError> {
        self.jobs.iter().values().map(|v| dec("jobs", &v?)).collect()
    }

    /// Writes job rows. Each row stands alone, so they are plain inserts: a
    /// sled batch takes a tree-wide lock that waits for running flushes.
    pub fn put_jobs<'a>(&self, jobs: impl IntoIterator<Item = &'a Job>) -> Result<(), StoreError> {
        for job in jobs {
            self.jobs.insert(job.id.0.as_bytes(), enc(job))?;
        }
        self.wrote();
        Ok(())
    }

    /// Writes a worker.
    pub fn put_worker(&self, w: &WorkerRecord) -> Result<(), StoreError> {
        self.workers.insert(w.id.0.as_bytes(), enc(w))?;
        self.wrote();
        Ok(())
    }

    /// Every worker.
    pub fn workers(&self) -> Result<Vec<WorkerRecord>, StoreError> {
        self.workers.iter().values().map(|v| dec("workers", &v?)).collect()
    }

    /// Stores a checkpoint: the new replay chunks and the newest nets and
    /// state, replacing the previous ones, with the job row, atomically.
    pub fn put_checkpoint(&self, job: &Job, step: u64, files: &[(String, Vec<u8>)]) -> Result<(), StoreError> {
        let id = &job.id.0;
        (&self.checkpoints, &self.replay, &self.jobs).transaction(|(c, r, j)| {
            for (name, bytes) in files {
                if name.starts_with("replay-") {
                    r.insert(format!("{id}/{name}").as_bytes(), bytes.as_slice())?;
                } else {
                    let Some(base) = name.rsplit('/').next().filter(|b| *b == "nets.safetensors" || *b == "state.json")
                    else {
                        let reason = format!("unexpected checkpoint file `{name}`");
                        return Err(abort(StoreError::Corrupt { tree: "checkpoints", reason }));
                    };
                    c.insert(format!("{id}/{base}").as_bytes(), bytes.as_slice())?;
                }
            }
            c.insert(format!("{id}/step").as_bytes(), step.to_be_bytes().to_vec())?;
            j.insert(id.as_bytes(), enc(job))?;
            Ok(())
        })?;
        self.wrote();
        Ok(())
    }

    /// A job's newest checkpoint, if any.
    pub fn checkpoint(&self, job: &JobId) -> Result<Option<StoredCheckpoint>, StoreError> {
        let id = &job.0;
        let Some(step) = self.checkpoints.get(format!("{id}/step"))? else { return Ok(None) };
        let step = u64::from_be_bytes(
            step.as_ref()
                .try_into()
                .map_err(|_| StoreError::Corrupt { tree: "checkpoints", reason: format!("bad step of {id}") })?,
        );
        let mut files = Vec::new();
        for kv in self.replay.scan_prefix(format!("{id}/")) {
            let (k, v) = kv?;
            let name = String::from_utf8_lossy(&k[id.len() + 1..]).into_owned();
            files.push((name, v.to_vec()));
        }
        for base in ["nets.safetensors", "state.json"] {
            let v = self.checkpoints.get(format!("{id}/{base}"))?.ok_or_else(|| StoreError::Corrupt {
                tree: "checkpoints",
                reason: format!("{id} has a step but no {base}"),
            })?;
            files.push((format!("ckpt-{step:012}/{base}"), v.to_vec()));
        }
        Ok(Some(StoredCheckpoint { step, files }))
    }

    /// Records a result together with its job's new state: metrics,
    /// training records and traces in their own trees, in one transaction.
    pub fn put_result(&self, job: &Job, result: &JobResult) -> Result<(), StoreError> {
        let key = job.id.0.as_bytes();
        let metrics = enc(&StoredResult { metrics: result.metrics, records: None, traces_json: None });
        let records = enc(&result.records);
        (&self.results, &self.records, &self.traces, &self.jobs).transaction(|(r, rec, t, j)| {
            r.insert(key, metrics.as_slice())?;
            rec.insert(key, records.as_slice())?;
            t.insert(key, result.traces_json.as_bytes())?;
            j.insert(key, enc(job))?;
            Ok(())
        })?;
        self.wrote();
        Ok(())
    }

    /// A job's result, records and traces included.
    pub fn result(&self, job: &JobId) -> Result<Option<JobResult>, StoreError> {
        let key = job.0.as_bytes();
        let Some(stored) = self.results.get(key)?.map(|v| dec::<StoredResult>("results", &v)).transpose()? else {
            return Ok(None);
        };
        let records = match self.records.get(key)? {
            Some(v) => dec("records", &v)?,
            None => stored.records.unwrap_or_default(),
        };
        let traces_json = match self.traces.get(key)? {
            Some(v) => String::from_utf8(v.to_vec())
                .map_err(|e| StoreError::Corrupt { tree: "traces", reason: e.to_string() })?,
            None => stored.traces_json.unwrap_or_default(),
        };
        Ok(Some(JobResult { metrics: stored.metrics, records, traces_json }))
    }

    /// A job's test metrics alone: what aggregation reads.
    pub fn metrics(&self, job: &JobId) -> Result<Option<sim_core::RunMetrics>, StoreError> {
        Ok(self
            .results
            .get(job.0.as_bytes())?
            .map(|v| dec::<MetricsOnly>("results", &v))
            .transpose()?
            .map(|m| m.metrics))
    }

    /// Appends to the event log.
    pub fn event(&self, text: &str) -> Result<(), StoreError> {
        let id = self.db.generate_id()?;
        self.events.insert(id.to_be_bytes(), text.as_bytes())?;
        self.wrote();
        Ok(())
    }

    /// The event log, oldest first.
    pub fn events(&self) -> Result<Vec<String>, StoreError> {
        self.events.iter().values().map(|v| Ok(String::from_utf8_lossy(&v?).into_owned())).collect()
    }

    fn wrote(&self) {
        self.sync.written.fetch_add(1, Ordering::SeqCst);
    }

    /// Makes every write so far durable (fsync), sharing one flush among
    /// concurrent callers.
    pub fn flush(&self) -> Result<(), StoreError> {
        let target = self.sync.written.load(Ordering::SeqCst);
        if self.sync.durable.load(Ordering::SeqCst) >= target {
            return Ok(());
        }
        let _one_at_a_time = self.sync.flushing.lock().unwrap_or_else(|p| p.into_inner());
        if self.sync.durable.load(Ordering::SeqCst) >= target {
            return Ok(()); // the flush we waited for covered our write
        }
        let covered = self.sync.written.load(Ordering::SeqCst);
        self.db.flush()?;
        self.sync.durable.fetch_max(covered, Ordering::SeqCst);
        Ok(())
    }

    /// Whether `meta` was written by us (for tests).
    pub fn format(&self) -> Result<Option<String>, StoreError> {
        Ok(self.meta.get("format")?.map(|v| String::from_utf8_lossy(&v).into_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sched::jobs::JobState;

    fn job() -> Job {
        Job {
            id: JobId("abc-0000".into()),
            sweep: SweepId("abc".into()),
            state: JobState::Succeeded { attempt: crate::sched::ids::Attempt(1) },
            attempt: crate::sched::ids::Attempt(1),
            failures: 0,
            max_attempts: 3,
            reasons: vec![],
            progress: (10, 10),
        }
    }

    #[test]
    fn results_keep_metrics_apart_from_records_and_read_the_old_layout() {
        let d = std::env::temp_dir().join(format!("store-{}-results", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        let s = Store::open(&d).unwrap();
        let record =
            worker::EpisodeRecord { end_step: 9, episode_return: -1.5, length: 9, outcome: sim_core::Outcome::Stop };
        let r = JobResult {
            metrics: sim_core::RunMetrics { episodes: 3, avg_jerk: 2.5, ..Default::default() },
            records: vec![record],
            traces_json: "[[\"collision\",[]]]".into(),
        };
        s.put_result(&job(), &r).unwrap();
        assert_eq!(s.result(&job().id).unwrap(), Some(r.clone()));
        assert_eq!(s.metrics(&job().id).unwrap(), Some(r.metrics));
        // The `results` value holds the metrics alone.
        let raw = s.results.get(job().id.0.as_bytes()).unwrap().unwrap();
        assert!(!String::from_utf8_lossy(&raw).contains("records"));
        assert_eq!(s.result(&JobId("abc-0001".into())).unwrap(), None);

        // A value of the first layout: everything in `results`.
        let old = JobId("old-0000".into());
        s.results.insert(old.0.as_bytes(), serde_json::to_vec(&r).unwrap()).unwrap();
        assert_eq!(s.result(&old).unwrap(), Some(r.clone()));
        assert_eq!(s.metrics(&old).unwrap(), Some(r.metrics));
    }
}
