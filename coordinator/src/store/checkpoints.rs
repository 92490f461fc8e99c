//! The store's checkpoints: staged under the uploading attempt, committed
//! through `<job>/head`, read by following the head, discarded by attempt.
//! A finished run's are retired: its replay and checkpoints go, and only
//! its final networks stay, as `<job>/final/ckpt-<step>/nets.safetensors`.

use serde::{Deserialize, Serialize};
use sled::IVec;
use worker::checkpoint::FileKind;

use super::change::{Change, Tree};
use super::{dec, enc, Store, StoreError};
use crate::model::ids::{Attempt, JobId};
use crate::model::jobs::Job;
use crate::store::bulk::Pointer;

/// A job's newest stored checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredCheckpoint {
    /// Its training step.
    pub step: u64,
    /// `(file name, bytes)`: replay chunks first, in order, then
    /// `ckpt-<step>/nets.safetensors` and `ckpt-<step>/state.json`.
    pub files: Vec<(String, Vec<u8>)>,
}

/// Where a job's committed checkpoint is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CheckpointHead {
    /// The attempt whose staged files it is (attempt 0: files a store of
    /// the first layout kept with no attempt, moved there by the upgrade
    /// of format 1 stores).
    pub attempt: Attempt,
    /// Its training step.
    pub step: u64,
}

impl Store {
    /// A job's committed checkpoint, if any.
    pub fn checkpoint_head(&self, job: &JobId) -> Result<Option<CheckpointHead>, StoreError> {
        let v = self.checkpoints.get(format!("{}/head", job.0))?;
        v.map(|v| dec("checkpoints", &v)).transpose()
    }

    /// Points the job at a staged checkpoint, with its row, atomically.
    pub(crate) fn commit_checkpoint(&self, job: &Job, head: CheckpointHead) -> Result<(), StoreError> {
        let id = &job.id.0;
        let mut c = Change::default();
        c.put(Tree::Checkpoints, format!("{id}/head"), enc(&head));
        c.put(Tree::Jobs, id.as_bytes(), enc(job));
        self.apply(&c)
    }

    /// Deletes the files of one attempt's checkpoints: a superseded head,
    /// or staged files never committed.
    pub(crate) fn discard_checkpoint(&self, job: &JobId, attempt: Attempt) -> Result<(), StoreError> {
        self.discard_prefix(&scope(job, attempt))
    }

    /// Deletes the nets and state of one step of an attempt: a superseded
    /// step of the same attempt (its replay chunks belong to later steps).
    pub(crate) fn discard_step(&self, job: &JobId, attempt: Attempt, step: u64) -> Result<(), StoreError> {
        let scope = scope(job, attempt);
        let keys: Vec<Vec<u8>> = [FileKind::Nets { step }, FileKind::State { step }]
            .map(|k| format!("{scope}{}", k.name()).into_bytes())
            .into();
        let turn = self.writing();
        for key in &keys {
            self.checkpoints.remove(key)?;
        }
        drop(turn);
        self.wrote();
        self.forget(keys);
        Ok(())
    }

    /// The keys of a job in the `checkpoints` tree (for tests).
    #[cfg(test)]
    pub(crate) fn checkpoint_keys(&self, job: &JobId) -> Result<Vec<String>, StoreError> {
        let prefix = job_prefix(job);
        self.checkpoints
            .scan_prefix(prefix.as_bytes())
            .keys()
            .map(|k| Ok(String::from_utf8_lossy(&k?).into_owned()))
            .collect()
    }

    /// Deletes every checkpoint file and the head of a job that is gone.
    pub(crate) fn discard_all_checkpoints(&self, job: &JobId) -> Result<(), StoreError> {
        self.discard_prefix(&job_prefix(job))
    }

    /// Deletes every key under `prefix` in `replay` and `checkpoints`; their
    /// bytes go after the next flush.
    fn discard_prefix(&self, prefix: &str) -> Result<(), StoreError> {
        let mut gone = Vec::new();
        let turn = self.writing();
        for tree in [&self.replay, &self.checkpoints] {
            for key in tree.scan_prefix(prefix.as_bytes()).keys() {
                let key = key?;
                tree.remove(&key)?;
                gone.push(key.to_vec());
            }
        }
        drop(turn);
        self.wrote();
        self.forget(gone);
        Ok(())
    }

    /// The files of the checkpoint `head` of `job`: replay chunks in order,
    /// then the nets and the state, named as the worker writes them.
    pub fn checkpoint_files(&self, job: &JobId, head: CheckpointHead) -> Result<StoredCheckpoint, StoreError> {
        let scope = scope(job, head.attempt);
        let mut files = Vec::new();
        for kv in self.replay.scan_prefix(scope.as_bytes()) {
            let (k, v) = kv?;
            let bytes = self.file_bytes(&k, &v)?;
            files.push((String::from_utf8_lossy(&k[scope.len()..]).into_owned(), bytes));
        }
        let step = head.step;
        files.extend(self.checkpoint_files_named(job, head, &[FileKind::Nets { step }, FileKind::State { step }])?);
        Ok(StoredCheckpoint { step, files })
    }

    /// A checkpoint file's bytes from its value here, a pointer into the
    /// checkpoint database.
    fn file_bytes(&self, key: &[u8], value: &[u8]) -> Result<Vec<u8>, StoreError> {
        let pointer = Pointer::decode(value).ok_or_else(|| StoreError::Corrupt {
            tree: "checkpoints",
            reason: format!("{} holds no pointer into the checkpoint database", String::from_utf8_lossy(key)),
        })?;
        self.bulk()?.get(key, pointer)
    }

    /// The nets or state files `kinds` of the checkpoint `head` of `job`.
    fn checkpoint_files_named(
        &self,
        job: &JobId,
        head: CheckpointHead,
        kinds: &[FileKind],
    ) -> Result<Vec<(String, Vec<u8>)>, StoreError> {
        let scope = scope(job, head.attempt);
        let mut files = Vec::new();
        for kind in kinds {
            let name = kind.name();
            let key = format!("{scope}{name}");
            let v = self.checkpoints.get(key.as_bytes())?.ok_or_else(|| StoreError::Corrupt {
                tree: "checkpoints",
                reason: format!("checkpoint {} of {job} has no {name}", head.step),
            })?;
            files.push((name, self.file_bytes(key.as_bytes(), &v)?));
        }
        Ok(files)
    }

    /// A job's newest checkpoint, if any.
    pub fn checkpoint(&self, job: &JobId) -> Result<Option<StoredCheckpoint>, StoreError> {
        self.checkpoint_head(job)?.map(|head| self.checkpoint_files(job, head)).transpose()
    }
}

/// What retiring a finished job's checkpoints removes and keeps, read in
/// the write turn of the change that records its end.
#[derive(Debug, Default)]
pub(crate) struct Retirement {
    /// Keys to remove from `checkpoints`: heads and every staged file.
    checkpoints: Vec<IVec>,
    /// Keys to remove from `replay`.
    replay: Vec<IVec>,
    /// The final networks to keep: key and bytes.
    keep: Option<(String, IVec)>,
}

impl Retirement {
    /// The keys it removes, whose bytes go once that is durable.
    pub(crate) fn removed(&self) -> Vec<Vec<u8>> {
        self.checkpoints.iter().chain(&self.replay).map(|k| k.to_vec()).collect()
    }

    /// Adds its removals and the kept nets' pointer to `c`.
    pub(super) fn add_to(&self, c: &mut Change) {
        for k in &self.checkpoints {
            c.remove(Tree::Checkpoints, k);
        }
        for k in &self.replay {
            c.remove(Tree::Replay, k);
        }
        if let Some((k, v)) = &self.keep {
            c.put(Tree::Checkpoints, k, v.clone());
        }
    }
}

/// The final networks a retirement keeps: key and pointer, their bytes
/// already durable in the checkpoint database.
#[derive(Debug, Default)]
pub(crate) struct KeptNets(Option<(String, IVec)>);

/// The prefix of a job's final networks.
fn final_prefix(job: &JobId) -> String {
    format!("{job}/final/")
}

impl Store {
    /// Copies the nets of `job`'s checkpoint `head` to its final networks
    /// in the checkpoint database, durably, ahead of the retirement that
    /// commits their pointer. Call it with no lock held (it moves bytes); if
    /// no retirement follows, the copy is an orphan for `gc`.
    pub(crate) fn keep_final_nets(&self, job: &JobId, head: Option<CheckpointHead>) -> Result<KeptNets, StoreError> {
        let Some(head) = head else { return Ok(KeptNets::default()) };
        let nets = self.checkpoint_files_named(job, head, &[FileKind::Nets { step: head.step }])?;
        let Some((name, bytes)) = nets.into_iter().next() else { return Ok(KeptNets::default()) };
        let key = format!("{}{name}", final_prefix(job));
        let bulk = self.bulk()?;
        // Pieces of an earlier copy that was never committed.
        bulk.remove(key.as_bytes())?;
        let pointer = bulk.put(key.as_bytes(), &bytes)?;
        self.watched(bulk.flush())?;
        Ok(KeptNets(Some((key, IVec::from(pointer)))))
    }

    /// What retiring `job` removes and keeps: everything under the job in
    /// `checkpoints` and `replay` goes, but for the final networks `kept`
    /// ([`Store::keep_final_nets`]) and any kept before. Reads keys only.
    pub(crate) fn retirement(&self, job: &JobId, kept: KeptNets) -> Result<Retirement, StoreError> {
        let keep = kept.0;
        let (all, fin) = (job_prefix(job), final_prefix(job));
        let mut out = Retirement { keep, ..Default::default() };
        for k in self.checkpoints.scan_prefix(all.as_bytes()).keys() {
            let k = k?;
            if !k.starts_with(fin.as_bytes()) {
                out.checkpoints.push(k);
            }
        }
        for k in self.replay.scan_prefix(all.as_bytes()).keys() {
            out.replay.push(k?);
        }
        Ok(out)
    }

    /// Retires a finished job's checkpoints ([`Store::retirement`]) and
    /// writes its row, in one change.
    pub(crate) fn retire(&self, job: &Job, kept: KeptNets) -> Result<(), StoreError> {
        let turn = self.writing();
        let plan = self.retirement(&job.id, kept)?;
        let mut c = Change::default();
        plan.add_to(&mut c);
        c.put(Tree::Jobs, job.id.0.as_bytes(), enc(job));
        turn.apply(&c)?;
        drop(turn);
        self.forget(plan.removed());
        Ok(())
    }

    /// Whether `job` kept final networks (reads no bytes).
    pub fn has_final_nets(&self, job: &JobId) -> Result<bool, StoreError> {
        Ok(self.checkpoints.scan_prefix(final_prefix(job).as_bytes()).next().transpose()?.is_some())
    }

    /// A finished run's final networks: its step and the nets file.
    pub fn final_nets(&self, job: &JobId) -> Result<Option<(u64, Vec<u8>)>, StoreError> {
        let prefix = final_prefix(job);
        let Some(kv) = self.checkpoints.scan_prefix(prefix.as_bytes()).next() else { return Ok(None) };
        let (k, v) = kv?;
        let name = String::from_utf8_lossy(&k[prefix.len()..]).into_owned();
        match FileKind::of(&name) {
            Some(FileKind::Nets { step }) => Ok(Some((step, self.file_bytes(&k, &v)?))),
            _ => Err(StoreError::Corrupt { tree: "checkpoints", reason: format!("final nets of {job} named {name}") }),
        }
    }
}

/// The key prefix of an attempt's checkpoint files.
pub(super) fn scope(job: &JobId, attempt: Attempt) -> String {
    format!("{job}/a{:06}/", attempt.0)
}

/// The key prefix of everything a job has in `checkpoints` and `replay`.
pub(super) fn job_prefix(job: &JobId) -> String {
    format!("{job}/")
}

pub(super) fn is_replay(name: &str) -> bool {
    matches!(FileKind::of(name), Some(FileKind::Replay { .. }))
}
