//! Checkpoint bytes in a sled database of their own, `<store>/checkpoints/`,
//! so that the metadata store stays small and opens fast however many
//! checkpoint bytes there are.
//!
//! Why not sled values in the metadata store: a value over a quarter of a
//! log segment becomes a blob file, which sled 0.34 unlinks only when the
//! segment that records its removal fills up, and reads back in full every
//! time it recovers the log. A store that had seen a study's checkpoints
//! kept 24 GB of dead blobs and took 11 s to open. Here every file is cut
//! into [`PIECE`]s inside 16 MiB segments, so no node reaches the blob
//! threshold: pieces live in the log, and sled's segment cleaner reuses
//! their space once they are removed.
//!
//! Why pieces this small: sled's cache keeps in memory, of each of its 256
//! shards, at least the page it touched last, whatever its capacity, and a
//! leaf holds up to 16 pieces. With 128 KiB pieces sled kept nearly every
//! piece written, 514 MB after 1 GiB even with a 32 MiB cache, and the
//! coordinator's memory grew with the bytes uploaded; with 16 KiB pieces
//! and [`CACHE`], 94 MB, at the same write speed (README, "Load"). Pieces
//! are read back in order and joined, so a database written with other
//! sizes reads the same.
//!
//! Why empty keys first: sled splits a leaf past 16 entries, writing both
//! halves whole, and cleans segments whose live share has fallen under
//! half by writing their live pages again. Pieces appended one by one were
//! written 4.1 times over (65 MB/s to the log for 16 MB/s taken in, load
//! bench with uploads). Each part's keys now go in empty first, so the
//! leaves split while they hold no bytes, then each piece replaces its
//! key's value in a leaf that no longer grows: 2.0 times (README, "Load").
//!
//! The metadata store keeps, under each file's key, a small pointer (the
//! file's length and piece count). The order makes every crash safe: bytes
//! are flushed here before the pointer is committed there; a pointer is
//! removed and flushed there before its bytes are removed here. A crash
//! leaves at worst pieces without a pointer, which `gc` removes.
//!
//! sled never shrinks its file: a compaction copies the live pieces into a
//! new generation of the database ([`crate::store::bulk::layout`]). Pointers
//! name keys, never offsets, so none changes.

pub(crate) mod layout;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock, RwLockReadGuard, TryLockError};

use crate::store::durable::Durable;
use crate::store::file_bytes::{for_each_piece, FileBytes};
use crate::store::StoreError;
use layout::Generation;

/// Where the pieces live, inside the store's directory.
pub(super) const DIR: &str = "checkpoints";
/// The bytes of each piece but a file's last (our choice: see above).
const PIECE: usize = 16 << 10;
const SEGMENT: usize = 16 << 20;
/// sled's cache capacity for this database (our choice). Pieces are read
/// only when a job resumes, once each, so a cache buys nothing; at this
/// size each of sled's 256 shards keeps about one leaf, the last it touched.
const CACHE: u64 = 32 << 20;
/// Starts every pointer; no safetensors file or JSON document can start so.
const MAGIC: &[u8; 16] = b"mergesweep-bulk\x01";

/// A pointer's contents.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Pointer {
    /// The file's bytes.
    pub len: u64,
    /// Its pieces.
    pub pieces: u32,
}

impl Pointer {
    pub(super) fn encode(self) -> Vec<u8> {
        let mut v = MAGIC.to_vec();
        v.extend_from_slice(&self.len.to_be_bytes());
        v.extend_from_slice(&self.pieces.to_be_bytes());
        v
    }

    /// The pointer a metadata value holds; `None` for anything else (the
    /// bytes themselves, in stores of format 1 before their upgrade).
    pub(super) fn decode(v: &[u8]) -> Option<Self> {
        let rest = v.strip_prefix(MAGIC)?;
        let (len, pieces) = (rest.get(..8)?, rest.get(8..12)?);
        (rest.len() == 12).then(|| Self {
            len: u64::from_be_bytes(len.try_into().unwrap_or_default()),
            pieces: u32::from_be_bytes(pieces.try_into().unwrap_or_default()),
        })
    }
}

/// Bytes held from a file's last part, then its next part.
struct Joined<'a, F: ?Sized>(&'a [u8], &'a F);

impl<F: FileBytes + ?Sized> FileBytes for Joined<'_, F> {
    fn slices(&self) -> impl Iterator<Item = &[u8]> {
        std::iter::once(self.0).chain(self.1.slices())
    }
}

fn piece_key(key: &[u8], i: u32) -> Vec<u8> {
    let mut k = key.to_vec();
    k.push(0);
    k.extend_from_slice(&i.to_be_bytes());
    k
}

/// One generation's sled database ([`layout`]).
struct Live {
    generation: Generation,
    db: sled::Db,
    pieces: sled::Tree,
    /// What makes its flushes durable ([`crate::store::durable`]).
    durable: Durable,
}

impl Live {
    fn open(root: &Path, generation: Generation) -> Result<Self, StoreError> {
        let at = generation.path(root);
        let db = crate::store::durable::config(&at).segment_size(SEGMENT).cache_capacity(CACHE).open()?;
        let durable = Durable::open(&at)
            .map_err(|e| StoreError::Access { path: at.display().to_string(), reason: e.to_string() })?;
        Ok(Self { generation, pieces: db.open_tree("pieces")?, db, durable })
    }
}

/// What a compaction did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Compacted {
    /// The database's bytes on disk before.
    pub before: u64,
    /// And after.
    pub after: u64,
    /// The live bytes copied.
    pub copied: u64,
}

/// The checkpoint database. Every call reads the live generation under a
/// shared lock; only a compaction takes it alone.
pub(super) struct Bulk {
    root: PathBuf,
    live: RwLock<Live>,
    /// Held by the one compaction at a time.
    compacting: Mutex<()>,
    /// Bytes written by uploads still under way ([`Staged`]): live, though
    /// no pointer names them yet.
    staged: Arc<AtomicU64>,
    /// What the last compaction left beyond the live bytes it was told of
    /// (pieces no pointer names, sled's own overhead): a copy cannot remove
    /// it, so it never counts as dead again (else every later check would
    /// copy it anew).
    residue: AtomicU64,
}

/// The bytes one upload has written so far, counted in its database's
/// staged bytes until it is dropped: once its pointers are committed, or
/// its pieces removed, or however else it ends.
#[derive(Debug, Default)]
pub(super) struct Staged {
    on: Option<Arc<AtomicU64>>,
    bytes: u64,
}

impl Staged {
    /// Counts `bytes` more, written into `bulk`.
    pub(super) fn add(&mut self, bulk: &Bulk, bytes: u64) {
        bulk.staged.fetch_add(bytes, Ordering::SeqCst);
        self.on.get_or_insert_with(|| bulk.staged.clone());
        self.bytes += bytes;
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        if let Some(on) = &self.on {
            on.fetch_sub(self.bytes, Ordering::SeqCst);
        }
    }
}

impl Bulk {
    /// Opens (or makes) the checkpoint database of the store in `store`.
    pub(super) fn open(store: &Path) -> Result<Self, StoreError> {
        let root = store.join(DIR);
        let (generation, new) = layout::settle(&root)?;
        let live = Live::open(&root, generation)?;
        if new {
            layout::point(&root, generation)?;
        }
        Ok(Self::with(root, live))
    }

    fn with(root: PathBuf, live: Live) -> Self {
        Self {
            root,
            live: RwLock::new(live),
            compacting: Mutex::new(()),
            staged: Arc::default(),
            residue: AtomicU64::new(0),
        }
    }

    fn live(&self) -> RwLockReadGuard<'_, Live> {
        self.live.read().unwrap_or_else(|p| p.into_inner())
    }

    /// Writes `bytes` under `key`; returns the pointer to commit. Not
    /// durable until [`Bulk::flush`].
    pub(super) fn put(&self, key: &[u8], bytes: &(impl FileBytes + ?Sized)) -> Result<Vec<u8>, StoreError> {
        let (pieces, _) = self.put_from(key, 0, &[], bytes, false)?;
        Ok(Pointer { len: bytes.total() as u64, pieces }.encode())
    }

    /// Writes the pieces of `held` followed by `bytes` under `key`, from
    /// piece `first` on, for a file that arrives in parts: with `hold`, a
    /// last piece short of [`PIECE`] is not written but handed back, to
    /// start the next part, so the pieces are those of the whole file.
    /// Returns the pieces written and the bytes held.
    pub(super) fn put_from(
        &self,
        key: &[u8],
        first: u32,
        held: &[u8],
        bytes: &(impl FileBytes + ?Sized),
        hold: bool,
    ) -> Result<(u32, Vec<u8>), StoreError> {
        let live = self.live();
        let joined = Joined(held, bytes);
        let whole = (joined.total() / PIECE) as u32;
        // Every whole piece's key goes in first, empty, so that the leaves
        // split while they hold no bytes; each piece then replaces its
        // key's value in a leaf that no longer grows (see the module's
        // doc: "Why empty keys first").
        for i in 0..whole {
            live.pieces.insert(piece_key(key, first + i), &[][..])?;
        }
        let (mut n, mut tail) = (0u32, Vec::new());
        for_each_piece(&joined, PIECE, |piece| {
            if hold && n == whole {
                tail = piece.into_owned();
            } else {
                live.pieces.insert(piece_key(key, first + n), piece.as_ref())?;
                n += 1;
            }
            Ok::<_, StoreError>(())
        })?;
        Ok((n, tail))
    }

    /// Bytes its database takes on disk.
    pub(super) fn size_on_disk(&self) -> Result<u64, StoreError> {
        Ok(self.live().db.size_on_disk()?)
    }

    /// Makes every write so far durable.
    pub(super) fn flush(&self) -> Result<(), StoreError> {
        let live = self.live();
        live.db.flush()?;
        live.durable.sync().map_err(|e| StoreError::Access {
            path: "the checkpoint database (fsync)".into(),
            reason: e.to_string(),
        })?;
        Ok(())
    }

    /// The bytes `pointer` describes, under `key`.
    pub(super) fn get(&self, key: &[u8], pointer: Pointer) -> Result<Vec<u8>, StoreError> {
        let live = self.live();
        let mut out = Vec::with_capacity(usize::try_from(pointer.len).unwrap_or(0).min(1 << 30));
        for i in 0..pointer.pieces {
            let piece = live.pieces.get(piece_key(key, i))?.ok_or_else(|| StoreError::Corrupt {
                tree: "checkpoint pieces",
                reason: format!("{} lacks piece {i}", String::from_utf8_lossy(key)),
            })?;
            out.extend_from_slice(&piece);
        }
        if out.len() as u64 != pointer.len {
            let reason = format!("{} has {} bytes, not {}", String::from_utf8_lossy(key), out.len(), pointer.len);
            return Err(StoreError::Corrupt { tree: "checkpoint pieces", reason });
        }
        Ok(out)
    }

    /// Removes every piece under `key`.
    pub(super) fn remove(&self, key: &[u8]) -> Result<(), StoreError> {
        let live = self.live();
        let mut prefix = key.to_vec();
        prefix.push(0);
        for k in live.pieces.scan_prefix(&prefix).keys() {
            live.pieces.remove(k?)?;
        }
        Ok(())
    }

    /// The keys that have pieces, each once, with their bytes.
    pub(super) fn files(&self) -> Result<Vec<(Vec<u8>, u64)>, StoreError> {
        let mut out: Vec<(Vec<u8>, u64)> = Vec::new();
        for kv in self.live().pieces.iter() {
            let (k, v) = kv?;
            let key = k.get(..k.len().saturating_sub(5)).unwrap_or_default();
            match out.last_mut() {
                Some((last, bytes)) if last.as_slice() == key => *bytes += v.len() as u64,
                _ => out.push((key.to_vec(), v.len() as u64)),
            }
        }
        Ok(out)
    }

    /// Compacts the database if `worth` says so of its bytes on disk
    /// (less the last compaction's residue) and its live bytes: those
    /// `pointed` names, and those uploads under way have staged (`worth`
    /// never says yes to more live bytes where it said no to fewer). `None`
    /// if it did not, or if another compaction is under way.
    pub(super) fn compact_if(
        &self,
        pointed: impl FnOnce() -> Result<u64, StoreError>,
        mut worth: impl FnMut(u64, u64) -> bool,
    ) -> Result<Option<Compacted>, StoreError> {
        let _one = match self.compacting.try_lock() {
            Ok(guard) => guard,
            Err(TryLockError::Poisoned(p)) => p.into_inner(),
            Err(TryLockError::WouldBlock) => return Ok(None),
        };
        let disk = layout::disk_bytes(&self.live().generation.path(&self.root));
        let disk = disk.saturating_sub(self.residue.load(Ordering::SeqCst));
        // Not worth it with nothing live is not worth it at all: then the
        // pointers, which every completion would scan, are never read.
        if !worth(disk, 0) {
            return Ok(None);
        }
        let live = pointed()? + self.staged.load(Ordering::SeqCst);
        if !worth(disk, live) {
            return Ok(None);
        }
        let done = self.compact()?;
        self.residue.store(done.after.saturating_sub(live), Ordering::SeqCst);
        Ok(Some(done))
    }

    /// Copies every piece into a new generation and makes it live, so that
    /// the file is as small as what it holds. Reads and writes wait
    /// meanwhile (heartbeats and leases never touch this database); the
    /// old generation is removed once sled has closed it. A failure before
    /// the switch leaves the old generation live and the new one for the
    /// next open to remove.
    fn compact(&self) -> Result<Compacted, StoreError> {
        let mut live = self.live.write().unwrap_or_else(|p| p.into_inner());
        let old = live.generation;
        let mut done = Compacted { before: layout::disk_bytes(&old.path(&self.root)), ..Default::default() };
        let next = old.next();
        let path = next.path(&self.root);
        if path.exists() {
            std::fs::remove_dir_all(&path)
                .map_err(|e| StoreError::Access { path: path.display().to_string(), reason: e.to_string() })?;
        }
        let fresh = Live::open(&self.root, next)?;
        for kv in live.pieces.iter() {
            let (k, v) = kv?;
            done.copied += v.len() as u64;
            fresh.pieces.insert(k, v)?;
        }
        fresh.db.flush()?;
        layout::point(&self.root, next)?;
        let replaced = std::mem::replace(&mut *live, fresh);
        drop(live);
        drop(replaced);
        // Until sled has let go of the old files, they stay for the next
        // open to remove.
        if layout::closed(&old.path(&self.root)) {
            layout::cleanup(&self.root, next)?;
        } else {
            tracing::warn!(
                generation = old.0,
                "the replaced checkpoint database is still open; the next open removes it"
            );
        }
        done.after = layout::disk_bytes(&path);
        Ok(done)
    }
}

#[cfg(test)]
mod tests;
