//! What a store holds, by kind (`coordinator du`), and collecting what no
//! query or resume needs (`coordinator gc`): the checkpoints of finished
//! runs (in stores from before runs retired them on completion) and
//! orphans, the files no head points at (staged by an attempt that lost
//! its lease before committing, or left by a crash between the steps of a
//! checkpoint's replacement), or of jobs that no longer exist.

use std::collections::HashMap;

use super::checkpoints::CheckpointHead;
use super::{Store, StoreError};
use crate::model::ids::JobId;
use crate::model::jobs::{Job, JobState};
use crate::store::bulk::layout::disk_bytes;
use crate::store::bulk::{self, Compacted, Pointer};

/// When compacting the checkpoint database pays (its values are our
/// choice): once more than `min_dead` bytes of its file are dead space, and
/// more than `dead_per_live` times what is live, with at most `max_live`
/// live, which bounds how long uploads and downloads wait for the copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Compaction {
    /// Dead bytes below which it never pays.
    pub min_dead: u64,
    /// Dead bytes per live byte needed.
    pub dead_per_live: u64,
    /// Live bytes above which it waits (for more runs to retire).
    pub max_live: u64,
}

impl Default for Compaction {
    /// 64 MiB dead, three times the live bytes, at most 256 MiB live
    /// (a copy of about a second here).
    fn default() -> Self {
        Self { min_dead: 64 << 20, dead_per_live: 3, max_live: 256 << 20 }
    }
}

impl Compaction {
    /// What `gc` does, with no coordinator waiting: compact once a log
    /// segment's worth is dead.
    pub const GC: Self = Self { min_dead: 16 << 20, dead_per_live: 0, max_live: u64::MAX };

    /// Whether a database of `disk` bytes on disk, `live` of them pointed
    /// at, is worth compacting.
    pub fn worth(&self, disk: u64, live: u64) -> bool {
        let dead = disk.saturating_sub(live);
        live <= self.max_live && dead > self.min_dead && dead > self.dead_per_live.saturating_mul(live)
    }
}

/// Bytes and values of one kind of data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Amount {
    /// Values stored.
    pub values: u64,
    /// Their bytes, keys included.
    pub bytes: u64,
}

impl Amount {
    fn add(&mut self, key: &[u8], value: &[u8]) {
        self.add_len(key, value.len() as u64);
    }

    fn add_len(&mut self, key: &[u8], len: u64) {
        self.values += 1;
        self.bytes += key.len() as u64 + len;
    }

    /// A checkpoint file's value: its pointer counts the bytes it points at.
    fn add_file(&mut self, key: &[u8], value: &[u8]) {
        self.add_len(key, Pointer::decode(value).map_or(0, |p| p.len));
    }
}

/// A store's contents by kind.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Usage {
    /// Sweeps, jobs, workers, the event log and run metrics.
    pub metadata: Amount,
    /// Per-episode training records.
    pub records: Amount,
    /// Test traces.
    pub traces: Amount,
    /// Nets and states of the checkpoints that open runs resume from.
    pub checkpoints: Amount,
    /// Replay chunks of those checkpoints.
    pub replay: Amount,
    /// The final networks finished runs keep.
    pub final_nets: Amount,
    /// Checkpoints of finished runs that `gc` retires.
    pub finished: Amount,
    /// Files nothing points at, which `gc` removes.
    pub orphans: Amount,
    /// The bytes of the store's files on disk (sled's logs and blobs).
    pub on_disk: u64,
    /// Of which the checkpoint database's.
    pub checkpoints_on_disk: u64,
}

impl Usage {
    /// The kinds, named, in the order `du` prints them.
    pub fn kinds(&self) -> [(&'static str, Amount); 8] {
        [
            ("metadata", self.metadata),
            ("records", self.records),
            ("traces", self.traces),
            ("checkpoints", self.checkpoints),
            ("replay", self.replay),
            ("final nets", self.final_nets),
            ("finished runs' checkpoints", self.finished),
            ("orphans", self.orphans),
        ]
    }
}

/// What `gc` removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Collected {
    /// Finished runs whose checkpoints were retired.
    pub runs: u64,
    /// Orphan values removed, and their bytes.
    pub orphans: Amount,
    /// The compaction of the checkpoint database that followed.
    pub compacted: Option<Compacted>,
}

/// Where a key of `checkpoints` or `replay` belongs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Owner {
    Live,
    Final,
    Finished,
    Orphan,
}

fn finished(job: &Job) -> bool {
    matches!(job.state, JobState::Succeeded { .. } | JobState::Failed { diverged: true })
}

/// The owner of `key` (`<job>/<rest>`), given the jobs and their heads.
fn owner(key: &[u8], jobs: &HashMap<JobId, (Job, Option<CheckpointHead>)>) -> Owner {
    let key = String::from_utf8_lossy(key);
    let Some((job, rest)) = key.split_once('/') else { return Owner::Orphan };
    let Some((row, head)) = jobs.get(&JobId(job.to_owned())) else { return Owner::Orphan };
    if rest.starts_with("final/") {
        return Owner::Final;
    }
    if finished(row) {
        return Owner::Finished;
    }
    if rest == "head" {
        return Owner::Live;
    }
    match head {
        Some(CheckpointHead { attempt: a, .. }) if rest.starts_with(&format!("a{:06}/", a.0)) => Owner::Live,
        _ => Owner::Orphan,
    }
}

impl Store {
    fn jobs_with_heads(&self) -> Result<HashMap<JobId, (Job, Option<CheckpointHead>)>, StoreError> {
        let mut out = HashMap::new();
        for job in self.jobs()? {
            let head = self.checkpoint_head(&job.id)?;
            out.insert(job.id.clone(), (job, head));
        }
        Ok(out)
    }

    /// Bytes in the checkpoint database that no pointer here names: written
    /// by an upload that never committed, or left by a crash before their
    /// removal. None in a read-only open.
    fn bulk_orphans(&self) -> Result<Vec<(Vec<u8>, u64)>, StoreError> {
        let Ok(bulk) = self.bulk() else { return Ok(vec![]) };
        let mut out = Vec::new();
        for (key, len) in bulk.files()? {
            if self.checkpoints.get(&key)?.is_none() && self.replay.get(&key)?.is_none() {
                out.push((key, len));
            }
        }
        Ok(out)
    }

    /// What the store holds, by kind: values here are read once, the
    /// checkpoint database's pieces are only counted.
    pub fn usage(&self, dir: &std::path::Path) -> Result<Usage, StoreError> {
        let jobs = self.jobs_with_heads()?;
        let mut u = Usage {
            on_disk: disk_bytes(dir),
            checkpoints_on_disk: disk_bytes(&dir.join(bulk::DIR)),
            ..Default::default()
        };
        for tree in [&self.sweeps, &self.jobs, &self.workers, &self.events, &self.meta, &self.results] {
            for kv in tree.iter() {
                let (k, v) = kv?;
                u.metadata.add(&k, &v);
            }
        }
        for (tree, amount) in [(&self.records, &mut u.records), (&self.traces, &mut u.traces)] {
            for kv in tree.iter() {
                let (k, v) = kv?;
                amount.add(&k, &v);
            }
        }
        for (tree, live) in [(&self.checkpoints, false), (&self.replay, true)] {
            for kv in tree.iter() {
                let (k, v) = kv?;
                let amount = match owner(&k, &jobs) {
                    Owner::Live if live => &mut u.replay,
                    Owner::Live => &mut u.checkpoints,
                    Owner::Final => &mut u.final_nets,
                    Owner::Finished => &mut u.finished,
                    Owner::Orphan => &mut u.orphans,
                };
                amount.add_file(&k, &v);
            }
        }
        for (key, len) in self.bulk_orphans()? {
            u.orphans.add_len(&key, len);
        }
        Ok(u)
    }

    /// Retires the checkpoints of finished runs (their final nets kept) and
    /// removes orphans, then flushes. For a store no coordinator is serving.
    pub fn collect_garbage(&self) -> Result<Collected, StoreError> {
        let jobs = self.jobs_with_heads()?;
        let mut done = Collected::default();
        let mut retire = Vec::new();
        // Pieces with no pointer first: the pointers removed below queue
        // their own pieces for the flush.
        for (key, len) in self.bulk_orphans()? {
            done.orphans.add_len(&key, len);
            self.bulk()?.remove(&key)?;
        }
        for tree in [&self.checkpoints, &self.replay] {
            for kv in tree.iter() {
                let (k, v) = kv?;
                match owner(&k, &jobs) {
                    Owner::Orphan => {
                        done.orphans.add_file(&k, &v);
                        tree.remove(&k)?;
                        self.forget([k.to_vec()]);
                    }
                    Owner::Finished => {
                        let id = String::from_utf8_lossy(&k).split_once('/').map(|(j, _)| j.to_owned());
                        retire.extend(id.map(JobId));
                    }
                    Owner::Live | Owner::Final => {}
                }
            }
        }
        retire.sort();
        retire.dedup();
        for id in retire {
            if let Some((row, head)) = jobs.get(&id) {
                self.retire(row, self.keep_final_nets(&id, *head)?)?;
                done.runs += 1;
            }
        }
        self.wrote();
        self.flush()?;
        done.compacted = self.compact_checkpoints_if(Compaction::GC)?;
        Ok(done)
    }

    /// The checkpoint bytes that pointers here name.
    fn pointed_bytes(&self) -> Result<u64, StoreError> {
        let mut live = 0;
        for tree in [&self.checkpoints, &self.replay] {
            for v in tree.iter().values() {
                live += Pointer::decode(&v?).map_or(0, |p| p.len);
            }
        }
        Ok(live)
    }

    /// Compacts the checkpoint database if `policy` says it pays: once
    /// runs have retired most of what it held. Live are the bytes pointers
    /// name and those uploads under way have written: counted dead, the
    /// latter made every completion copy the whole database while
    /// checkpoints streamed in (25 compactions in 30 s of the load bench).
    /// `None` if it did not (or in a read-only open, which has none).
    pub fn compact_checkpoints_if(&self, policy: Compaction) -> Result<Option<Compacted>, StoreError> {
        let Ok(bulk) = self.bulk() else { return Ok(None) };
        bulk.compact_if(|| self.pointed_bytes(), |disk, live| policy.worth(disk, live))
    }
}
