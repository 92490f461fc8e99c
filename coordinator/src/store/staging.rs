//! A checkpoint staged as its upload arrives: each part's bytes go into
//! the checkpoint database as soon as they are received, so an upload
//! holds at most one part in memory, never the whole checkpoint (20 full
//! replays in flight held 3 GB). The order of [`super::checkpoints`]
//! holds: the pointers are committed, in one change, only once every
//! file's bytes are flushed; an upload cut short has its pieces removed
//! ([`Store::stage_abort`]), and a crash leaves pieces that no pointer
//! names, which `gc` removes.

use super::change::{Change, Tree};
use super::checkpoints::{is_replay, scope};
use super::{Store, StoreError};
use crate::model::ids::{Attempt, JobId};
use crate::store::bulk::{Pointer, Staged};
use crate::store::file_bytes::FileBytes;

/// One checkpoint's files as far as they have arrived
/// ([`Store::stage_part`]).
#[derive(Debug)]
pub(crate) struct Staging {
    scope: String,
    /// Files whose bytes are all written: name, key and pointer.
    done: Vec<(String, Vec<u8>, Vec<u8>)>,
    open: Option<Open>,
    /// Its bytes written so far, live for a compaction's reckoning until
    /// it ends, though no pointer names them yet.
    staged: Staged,
}

/// The file being written.
#[derive(Debug)]
struct Open {
    name: String,
    key: Vec<u8>,
    len: u64,
    pieces: u32,
    /// Its last bytes short of a whole piece, written with the next part.
    held: Vec<u8>,
}

impl Staging {
    /// Whether a file of `name` was written already and closed: a stream
    /// names each file in one run of chunks.
    pub(crate) fn closed(&self, name: &str) -> bool {
        self.done.iter().any(|(n, _, _)| n == name)
    }

    /// The names of the files so far, in stream order.
    pub(crate) fn names(&self) -> impl Iterator<Item = &str> {
        self.done.iter().map(|(n, _, _)| n.as_str()).chain(self.open.iter().map(|o| o.name.as_str()))
    }
}

impl Store {
    /// Starts staging a checkpoint of `attempt` of `job`.
    pub(crate) fn stage_begin(&self, job: &JobId, attempt: Attempt) -> Staging {
        Staging { scope: scope(job, attempt), done: Vec::new(), open: None, staged: Staged::default() }
    }

    /// Writes the next part of file `name` (a new file if the one before
    /// had another name). Not durable until [`Store::stage_finish`].
    pub(crate) fn stage_part(
        &self,
        st: &mut Staging,
        name: &str,
        bytes: &(impl FileBytes + ?Sized),
    ) -> Result<(), StoreError> {
        let bulk = self.bulk()?;
        if st.open.as_ref().is_none_or(|o| o.name != name) {
            self.close(st)?;
            let key = format!("{}{name}", st.scope).into_bytes();
            // Never let a queued removal take bytes that are written anew.
            self.pending.lock().unwrap_or_else(|p| p.into_inner()).retain(|k| *k != key);
            st.open = Some(Open { name: name.to_owned(), key, len: 0, pieces: 0, held: Vec::new() });
        }
        let Some(open) = st.open.as_mut() else { return Ok(()) };
        st.staged.add(bulk, bytes.total() as u64);
        let (n, held) = bulk.put_from(&open.key, open.pieces, &open.held, bytes, true)?;
        open.pieces += n;
        open.len += bytes.total() as u64;
        open.held = held;
        Ok(())
    }

    /// Writes the open file's held bytes and closes it.
    fn close(&self, st: &mut Staging) -> Result<(), StoreError> {
        let Some(open) = st.open.take() else { return Ok(()) };
        let (n, _) = self.bulk()?.put_from(&open.key, open.pieces, &open.held, &[][..], false)?;
        let pointer = Pointer { len: open.len, pieces: open.pieces + n }.encode();
        st.done.push((open.name, open.key, pointer));
        Ok(())
    }

    /// Makes every staged byte durable, then writes the pointers to them,
    /// in one change. Nothing reads them until
    /// [`Store::commit_checkpoint`].
    pub(crate) fn stage_finish(&self, mut st: Staging) -> Result<(), StoreError> {
        self.close(&mut st)?;
        let flushed = self.bulk()?.flush();
        self.watched(flushed)?;
        let mut c = Change::default();
        for (name, key, pointer) in &st.done {
            let tree = if is_replay(name) { Tree::Replay } else { Tree::Checkpoints };
            c.put(tree, key, pointer.as_slice());
        }
        self.apply(&c)
    }

    /// Removes what `st` wrote, for an upload that ends without its last
    /// chunk or fails: every file's pieces but those a committed pointer
    /// names (a replay chunk sent again, bytes for bytes the same). Costs
    /// only disk if it fails, so failures are logged: `gc` finds the rest.
    pub(crate) fn stage_abort(&self, st: Staging) {
        let Ok(bulk) = self.bulk() else { return };
        let keys = st.done.iter().map(|(_, key, _)| key).chain(st.open.iter().map(|o| &o.key));
        for key in keys {
            let committed = self.checkpoints.contains_key(key).and_then(|c| Ok(c || self.replay.contains_key(key)?));
            let removed = match committed {
                Ok(true) => Ok(()),
                Ok(false) => bulk.remove(key),
                Err(e) => Err(e.into()),
            };
            if let Err(e) = removed {
                tracing::warn!(key = %String::from_utf8_lossy(key), error = %e, "removing a cut-short upload's bytes failed");
            }
        }
    }

    /// Stages the files of `attempt`'s checkpoint, whole: the replay
    /// chunks, the nets and the state, with names of the worker's layout,
    /// checked by the caller.
    pub(crate) fn stage_checkpoint(
        &self,
        job: &JobId,
        attempt: Attempt,
        files: &[(String, impl FileBytes)],
    ) -> Result<(), StoreError> {
        let mut st = self.stage_begin(job, attempt);
        for (name, bytes) in files {
            self.stage_part(&mut st, name, bytes)?;
        }
        self.stage_finish(st)
    }
}
