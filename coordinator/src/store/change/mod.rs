//! Writes that span trees of the metadata store, made atomic without sled
//! transactions, and the write turns that keep them so.
//!
//! Why not transactions: sled 0.34 guards every operation of every
//! database in the process with one reader-writer lock, armed the first
//! time anything asks for it as a writer (a transaction or a batch) and
//! armed for good after. Armed, a completion's transaction here waits for
//! every flush under way in the checkpoint database (a flush holds the lock
//! across its fsync, seconds while checkpoints stream in), and every read
//! and write of either database waits behind the waiting transaction. It
//! can also deadlock (a flush waits for its database's flusher, which waits
//! for the lock behind the transaction), which the release before this one
//! avoided by making every transaction wait for every flush. Nothing here
//! asks for the lock as a writer, so sled leaves it unarmed: a counter.
//!
//! Instead a [`Change`] is written as a redo record: the whole change,
//! encoded, under `meta/change`; then its operations, one plain write each;
//! then the record is removed. sled recovers a prefix of its log (recovery
//! stops at the first torn record), so after a crash either the record is
//! there and the change is applied again ([`Store::redo`], on open and
//! before the next change), each operation setting or removing its key as
//! the first time, or it is not, and every operation landed. Changes and
//! the plain writes to their trees take turns ([`Store::writing`]), so no
//! later write to a key a record names lands before the record is removed,
//! and a redo never undoes a newer write.

use std::sync::MutexGuard;

use sled::IVec;

use super::{Store, StoreError};

/// The key of the pending change in `meta`.
const RECORD: &[u8] = b"change";

/// A tree a [`Change`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Tree {
    Sweeps,
    Jobs,
    Results,
    Records,
    Traces,
    Checkpoints,
    Replay,
}

impl Tree {
    /// Every tree, in the order of their codes in a record (declared so).
    const ALL: [Tree; 7] =
        [Tree::Sweeps, Tree::Jobs, Tree::Results, Tree::Records, Tree::Traces, Tree::Checkpoints, Tree::Replay];

    fn code(self) -> u8 {
        self as u8
    }
}

/// Writes to land together: puts (`Some` value) and removals, in order.
#[derive(Debug, Default, Clone, PartialEq)]
pub(super) struct Change {
    ops: Vec<(Tree, IVec, Option<IVec>)>,
}

impl Change {
    /// Sets `key` in `tree` to `value`.
    pub(super) fn put(&mut self, tree: Tree, key: impl AsRef<[u8]>, value: impl Into<IVec>) {
        self.ops.push((tree, IVec::from(key.as_ref()), Some(value.into())));
    }

    /// Removes `key` from `tree`.
    pub(super) fn remove(&mut self, tree: Tree, key: impl AsRef<[u8]>) {
        self.ops.push((tree, IVec::from(key.as_ref()), None));
    }

    /// The record: per operation, the tree's code, 1 for a put or 0 for a
    /// removal, the key and (puts) the value, each after its length (u64,
    /// big-endian).
    fn encode(&self) -> Vec<u8> {
        let size: usize = self.ops.iter().map(|(_, k, v)| 18 + k.len() + v.as_ref().map_or(0, |v| 8 + v.len())).sum();
        let mut out = Vec::with_capacity(size);
        for (tree, key, value) in &self.ops {
            out.extend_from_slice(&[tree.code(), u8::from(value.is_some())]);
            for bytes in std::iter::once(key).chain(value) {
                out.extend_from_slice(&(bytes.len() as u64).to_be_bytes());
                out.extend_from_slice(bytes);
            }
        }
        out
    }

    /// Reads a record back; a record cut short or naming no tree is refused.
    fn decode(mut bytes: &[u8]) -> Result<Self, String> {
        fn take<'a>(bytes: &mut &'a [u8], n: usize) -> Result<&'a [u8], String> {
            if bytes.len() < n {
                return Err(format!("it ends {} bytes early", n - bytes.len()));
            }
            let (head, rest) = bytes.split_at(n);
            *bytes = rest;
            Ok(head)
        }
        fn field(bytes: &mut &[u8]) -> Result<IVec, String> {
            let len = take(bytes, 8)?;
            let len = u64::from_be_bytes(len.try_into().map_err(|_| "a length is not 8 bytes")?);
            // Checked against what is left before anything is allocated.
            let len = usize::try_from(len).ok().filter(|n| *n <= bytes.len());
            let len = len.ok_or_else(|| format!("a field is longer than the {} bytes left", bytes.len()))?;
            Ok(IVec::from(take(bytes, len)?))
        }
        let mut ops = Vec::new();
        while !bytes.is_empty() {
            let head = take(&mut bytes, 2)?;
            let tree = *Tree::ALL.get(usize::from(head[0])).ok_or_else(|| format!("no tree has code {}", head[0]))?;
            let key = field(&mut bytes)?;
            let value = match head[1] {
                0 => None,
                1 => Some(field(&mut bytes)?),
                other => return Err(format!("operation kind {other} is neither put nor removal")),
            };
            ops.push((tree, key, value));
        }
        Ok(Self { ops })
    }
}

/// The store's write turn: changes, and plain writes to a change's trees,
/// are made holding it. It guards sled calls only, never a flush.
pub(super) struct Writing<'a> {
    store: &'a Store,
    _turn: MutexGuard<'a, ()>,
}

impl Writing<'_> {
    /// Applies `change` atomically (module docs). A change of one operation
    /// is that write alone.
    pub(super) fn apply(&self, change: &Change) -> Result<(), StoreError> {
        let applied = self.apply_once(change);
        self.store.watched(applied)
    }

    fn apply_once(&self, change: &Change) -> Result<(), StoreError> {
        let store = self.store;
        // A change whose writes failed half-way is finished first: its
        // record would be overwritten.
        store.redo_held()?;
        let logged = change.ops.len() > 1;
        if logged {
            store.meta.insert(RECORD, change.encode())?;
        }
        store.ops(change)?;
        if logged {
            store.meta.remove(RECORD)?;
        }
        store.wrote();
        Ok(())
    }
}

impl Store {
    /// Takes the write turn (module docs).
    pub(super) fn writing(&self) -> Writing<'_> {
        Writing { store: self, _turn: self.turns.lock().unwrap_or_else(|p| p.into_inner()) }
    }

    /// Applies `change` atomically, in a turn of its own.
    pub(super) fn apply(&self, change: &Change) -> Result<(), StoreError> {
        self.writing().apply(change)
    }

    /// Applies again the change a crash (or a failed write) left pending,
    /// if any. Returns whether there was one.
    pub(super) fn redo(&self) -> Result<bool, StoreError> {
        let _turn = self.writing();
        self.redo_held()
    }

    fn redo_held(&self) -> Result<bool, StoreError> {
        let Some(record) = self.meta.get(RECORD)? else { return Ok(false) };
        let change = Change::decode(&record).map_err(|e| StoreError::Corrupt {
            tree: "meta",
            reason: format!("the record of a change a crash cut short is damaged: {e}"),
        })?;
        tracing::info!(writes = change.ops.len(), "applying again a change a crash cut short");
        self.ops(&change)?;
        self.meta.remove(RECORD)?;
        self.wrote();
        Ok(true)
    }

    fn ops(&self, change: &Change) -> Result<(), StoreError> {
        for (tree, key, value) in &change.ops {
            let tree = self.tree(*tree);
            match value {
                Some(v) => tree.insert(key, v.clone())?,
                None => tree.remove(key)?,
            };
        }
        Ok(())
    }

    fn tree(&self, tree: Tree) -> &sled::Tree {
        match tree {
            Tree::Sweeps => &self.sweeps,
            Tree::Jobs => &self.jobs,
            Tree::Results => &self.results,
            Tree::Records => &self.records,
            Tree::Traces => &self.traces,
            Tree::Checkpoints => &self.checkpoints,
            Tree::Replay => &self.replay,
        }
    }

    /// Writes `change`'s record and its first `done` operations, as a
    /// crash after them would leave the store.
    #[cfg(test)]
    pub(super) fn apply_cut_short(&self, change: &Change, done: usize) -> Result<(), StoreError> {
        let _turn = self.writing();
        self.meta.insert(RECORD, change.encode())?;
        self.ops(&Change { ops: change.ops[..done].to_vec() })?;
        self.wrote();
        Ok(())
    }

    /// The record of a pending change, raw (for tests).
    #[cfg(test)]
    pub(super) fn put_change_record(&self, bytes: &[u8]) -> Result<(), StoreError> {
        self.meta.insert(RECORD, bytes)?;
        Ok(())
    }
}

#[cfg(test)]
mod disk_tests;

#[cfg(test)]
mod tests {
    use super::{Change, Tree};

    #[test]
    fn tree_codes_are_their_places() {
        for (i, t) in Tree::ALL.iter().enumerate() {
            assert_eq!(usize::from(t.code()), i);
        }
    }

    #[test]
    fn a_record_reads_back_as_the_change_and_a_damaged_one_is_refused_with_its_fault() {
        let mut c = Change::default();
        c.put(Tree::Jobs, b"j1", b"row".to_vec());
        c.remove(Tree::Replay, b"j1/a000001/replay-0-9");
        c.put(Tree::Traces, b"", Vec::new());
        let bytes = c.encode();
        // tree, kind, key length and key; the value likewise.
        assert_eq!(&bytes[..13], &[1, 1, 0, 0, 0, 0, 0, 0, 0, 2, b'j', b'1', 0]);
        assert_eq!(Change::decode(&bytes).unwrap(), c);
        assert_eq!(Change::decode(&[]).unwrap(), Change::default());
        let cut = Change::decode(&bytes[..bytes.len() - 1]).unwrap_err();
        assert!(cut.contains("longer than") || cut.contains("early"), "{cut}");
        let mut bad = bytes.clone();
        bad[0] = 7;
        assert_eq!(Change::decode(&bad).unwrap_err(), "no tree has code 7");
        bad[0] = 1;
        bad[1] = 2;
        assert!(Change::decode(&bad).unwrap_err().contains("neither put nor removal"));
        // A length beyond the record allocates nothing.
        let mut huge = vec![1, 1];
        huge.extend_from_slice(&u64::MAX.to_be_bytes());
        assert!(Change::decode(&huge).unwrap_err().contains("longer than the 0 bytes left"));
    }
}
