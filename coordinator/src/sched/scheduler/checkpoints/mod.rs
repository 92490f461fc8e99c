//! Checkpoints in and out of the scheduler, in phases that say which may
//! take the table lock.
//!
//! The bytes of an upload or a download move on threads at a low OS
//! priority (`sched::bulk_pool`), so that they take only the CPU that
//! heartbeats and leases leave. Such a thread must never hold the table
//! lock: the kernel may leave it waiting for the CPU while it does, and
//! then every heartbeat waits for it too, however short the section (a
//! priority inversion). So each transfer is cut in three:
//! - a memory-only check under the lock ([`Scheduler::holds`],
//!   [`Scheduler::checkpoint_head`]), which the caller makes where
//!   heartbeats are answered;
//! - the bytes, with no lock ([`Scheduler::stage_part`] as an upload
//!   arrives, [`Scheduler::stage_checkpoint`] for a whole one,
//!   [`crate::store::Store::checkpoint_files`]), on the
//!   low-priority threads;
//! - for an upload, the commit of the head that points at them
//!   ([`Scheduler::commit_checkpoint`]), under the lock and in a write
//!   turn, at normal priority.
//!
//! [`Scheduler::put_checkpoint`] and [`Scheduler::checkpoint`] run the
//! phases in turn on one thread, for callers that have no such threads.
//! A child module of `scheduler`, so it reads `Inner` without widening it.

use worker::checkpoint;

use super::Scheduler;
use crate::error::CoordError;
use crate::sched::requests::LeaseRef;
use crate::store::file_bytes::FileBytes;
use crate::store::{CheckpointHead, Staging, StoredCheckpoint};

/// An upload staged as it arrives ([`Scheduler::stage_part`]).
#[derive(Debug)]
pub struct Upload {
    by: LeaseRef,
    step: u64,
    staging: Staging,
}

impl Upload {
    /// Whose it is.
    pub fn by(&self) -> &LeaseRef {
        &self.by
    }

    /// The checkpoint's training step.
    pub fn step(&self) -> u64 {
        self.step
    }
}

impl Scheduler {
    /// Whether `by` holds its job's lease now. Memory only.
    pub fn holds(&self, by: &LeaseRef) -> Result<(), CoordError> {
        self.lock().table.check(&by.job, &by.worker, by.attempt)?;
        Ok(())
    }

    /// Starts staging `by`'s checkpoint of `step` as it arrives. The
    /// caller checked [`Scheduler::holds`] first, so that a stale attempt
    /// stores nothing.
    pub fn stage_begin(&self, by: &LeaseRef, step: u64) -> Upload {
        Upload { by: by.clone(), step, staging: self.store.stage_begin(&by.job, by.attempt) }
    }

    /// Checks the name of an upload's next part and stages its bytes.
    /// Takes no lock (module docs). A name that is no file of the
    /// checkpoint, or a file named again after another, is refused before
    /// any of its bytes are stored.
    pub fn stage_part(&self, up: &mut Upload, name: &str, bytes: &(impl FileBytes + ?Sized)) -> Result<(), CoordError> {
        checkpoint::check_name(up.step, name).map_err(invalid_file)?;
        if up.staging.closed(name) {
            let reason = format!("`{name}` comes twice in one checkpoint, with another file between");
            return Err(CoordError::Invalid { field: "file".into(), reason });
        }
        Ok(self.store.stage_part(&mut up.staging, name, bytes)?)
    }

    /// Removes what a cut-short or refused upload stored.
    pub fn stage_abort(&self, up: Upload) {
        self.store.stage_abort(up.staging);
    }

    /// Checks that an upload is a whole checkpoint, and makes its files
    /// durable under its attempt, where no head points at them yet
    /// ([`Scheduler::commit_checkpoint`] then does). Takes no lock.
    pub fn stage_finish(&self, up: Upload) -> Result<(), CoordError> {
        if let Err(e) = checkpoint::check_files(up.step, up.staging.names()) {
            self.store.stage_abort(up.staging);
            return Err(invalid_file(e));
        }
        Ok(self.store.stage_finish(up.staging)?)
    }

    /// Checks an upload's file names and stages its bytes under its
    /// attempt, where no head points at them yet. Takes no lock (module
    /// docs); the caller checked [`Scheduler::holds`] first, so that a
    /// stale attempt stores nothing.
    pub fn stage_checkpoint(
        &self,
        by: &LeaseRef,
        step: u64,
        files: &[(String, impl FileBytes)],
    ) -> Result<(), CoordError> {
        check_names(step, files)?;
        self.store.stage_checkpoint(&by.job, by.attempt, files)?;
        Ok(())
    }

    /// Commits the head that points at the files staged for `step`, if
    /// `by` still holds the lease, and drops what that head replaced; a
    /// superseded upload's files are dropped instead.
    pub fn commit_checkpoint(&self, by: &LeaseRef, step: u64) -> Result<(), CoordError> {
        let inner = self.lock();
        let row = match inner.table.check(&by.job, &by.worker, by.attempt) {
            Ok(row) => row.clone(),
            Err(e) => {
                // Superseded while its bytes were written: nothing will point
                // at them. The committed head may still be this attempt's
                // own (from before it lost the lease): then only the nets
                // and state of this step go, since its replay chunks are
                // that head's too (extra ones are ignored by the loader).
                let head = inner.heads.get(&by.job).copied();
                drop(inner);
                match head {
                    Some(h) if h.attempt == by.attempt => {
                        if h.step != step {
                            self.store.discard_step(&by.job, by.attempt, step)?;
                        }
                    }
                    _ => self.store.discard_checkpoint(&by.job, by.attempt)?,
                }
                return Err(e.into());
            }
        };
        let head = CheckpointHead { attempt: by.attempt, step };
        let mut inner = inner;
        let before = inner.heads.insert(by.job.clone(), head);
        self.write_behind(inner, |s| s.commit_checkpoint(&row, head))?;
        self.store.flush()?;
        // The new head is durable: what it replaced can go (a crash before
        // this leaves files unreferenced, never a head without its files).
        match before {
            Some(old) if old.attempt != head.attempt => self.store.discard_checkpoint(&by.job, old.attempt)?,
            Some(old) if old.step != head.step => self.store.discard_step(&by.job, by.attempt, old.step)?,
            _ => {}
        }
        Ok(())
    }

    /// Stores a checkpoint uploaded by the lease holder, all phases on the
    /// calling thread: its bytes are staged under the attempt with no lock
    /// held, then the head that points at them is committed if the attempt
    /// still holds the lease.
    pub fn put_checkpoint(&self, by: &LeaseRef, step: u64, files: &[(String, Vec<u8>)]) -> Result<(), CoordError> {
        self.holds(by)?;
        self.stage_checkpoint(by, step, files)?;
        self.commit_checkpoint(by, step)
    }

    /// The head of the newest checkpoint, if `by` holds the lease. Memory
    /// only; its files are read with
    /// [`crate::store::Store::checkpoint_files`]. Only the holder
    /// commits a new head, and it downloads before it trains, so those
    /// files stay put while they are read.
    pub fn checkpoint_head(&self, by: &LeaseRef) -> Result<Option<CheckpointHead>, CoordError> {
        let inner = self.lock();
        inner.table.check(&by.job, &by.worker, by.attempt)?;
        Ok(inner.heads.get(&by.job).copied())
    }

    /// The newest checkpoint, for the lease holder resuming the job.
    pub fn checkpoint(&self, by: &LeaseRef) -> Result<Option<StoredCheckpoint>, CoordError> {
        let head = self.checkpoint_head(by)?;
        Ok(head.map(|h| self.store().checkpoint_files(&by.job, h)).transpose()?)
    }
}

/// Refuses file names outside the worker's checkpoint layout.
fn check_names(step: u64, files: &[(String, impl FileBytes)]) -> Result<(), CoordError> {
    checkpoint::check_files(step, files.iter().map(|(name, _)| name.as_str())).map_err(invalid_file)
}

fn invalid_file(e: checkpoint::LayoutError) -> CoordError {
    CoordError::Invalid { field: "file".into(), reason: e.to_string() }
}

#[cfg(test)]
mod tests;
