//! Checkpoint bytes in a sled database of their own, `<store>/checkpoints/`,
//! so that the metadata store stays small and opens fast however many
//! checkpoint bytes there are.
//!
//! Why not sled values in the metadata store: a value over a quarter of a
//! log segment becomes a blob file, which sled 0.34 unlinks only when the
//! segment that records its removal fills up, and reads back in full every
//! time it recovers the log. A store that had seen a study's checkpoints
//! kept 24 GB of dead blobs and took 11 s to open. Here every file is cut
//! into 128 KiB pieces inside 16 MiB segments, so no node reaches the blob
//! threshold: pieces live in the log, and sled's segment cleaner reuses
//! their space once they are removed.
//!
//! The metadata store keeps, under each file's key, a small pointer (the
//! file's length and piece count). The order makes every crash safe: bytes
//! are flushed here before the pointer is committed there; a pointer is
//! removed and flushed there before its bytes are removed here. A crash
//! leaves at worst pieces without a pointer, which `gc` removes.

use std::path::Path;

use super::store::StoreError;

/// Where the pieces live, inside the store's directory.
pub(super) const DIR: &str = "checkpoints";
const PIECE: usize = 128 << 10;
const SEGMENT: usize = 16 << 20;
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
    fn encode(self) -> Vec<u8> {
        let mut v = MAGIC.to_vec();
        v.extend_from_slice(&self.len.to_be_bytes());
        v.extend_from_slice(&self.pieces.to_be_bytes());
        v
    }

    /// The pointer a metadata value holds; `None` for the bytes themselves
    /// (stores written before the checkpoint database).
    pub(super) fn decode(v: &[u8]) -> Option<Self> {
        let rest = v.strip_prefix(MAGIC)?;
        let (len, pieces) = (rest.get(..8)?, rest.get(8..12)?);
        (rest.len() == 12).then(|| Self {
            len: u64::from_be_bytes(len.try_into().unwrap_or_default()),
            pieces: u32::from_be_bytes(pieces.try_into().unwrap_or_default()),
        })
    }
}

fn piece_key(key: &[u8], i: u32) -> Vec<u8> {
    let mut k = key.to_vec();
    k.push(0);
    k.extend_from_slice(&i.to_be_bytes());
    k
}

/// The checkpoint database.
pub(super) struct Bulk {
    db: sled::Db,
    pieces: sled::Tree,
}

impl Bulk {
    /// Opens (or makes) the checkpoint database of the store in `store`.
    pub(super) fn open(store: &Path) -> Result<Self, StoreError> {
        let db = sled::Config::new().path(store.join(DIR)).segment_size(SEGMENT).open()?;
        Ok(Self { pieces: db.open_tree("pieces")?, db })
    }

    /// Writes `bytes` under `key`; returns the pointer to commit. Not
    /// durable until [`Bulk::flush`].
    pub(super) fn put(&self, key: &[u8], bytes: &[u8]) -> Result<Vec<u8>, StoreError> {
        let mut n = 0u32;
        for piece in bytes.chunks(PIECE) {
            self.pieces.insert(piece_key(key, n), piece)?;
            n += 1;
        }
        Ok(Pointer { len: bytes.len() as u64, pieces: n }.encode())
    }

    /// Makes every write so far durable.
    pub(super) fn flush(&self) -> Result<(), StoreError> {
        self.db.flush()?;
        Ok(())
    }

    /// The bytes `pointer` describes, under `key`.
    pub(super) fn get(&self, key: &[u8], pointer: Pointer) -> Result<Vec<u8>, StoreError> {
        let mut out = Vec::with_capacity(usize::try_from(pointer.len).unwrap_or(0).min(1 << 30));
        for i in 0..pointer.pieces {
            let piece = self.pieces.get(piece_key(key, i))?.ok_or_else(|| StoreError::Corrupt {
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
        let mut prefix = key.to_vec();
        prefix.push(0);
        for k in self.pieces.scan_prefix(&prefix).keys() {
            self.pieces.remove(k?)?;
        }
        Ok(())
    }

    /// The keys that have pieces, each once, with their bytes.
    pub(super) fn files(&self) -> Result<Vec<(Vec<u8>, u64)>, StoreError> {
        let mut out: Vec<(Vec<u8>, u64)> = Vec::new();
        for kv in self.pieces.iter() {
            let (k, v) = kv?;
            let key = k.get(..k.len().saturating_sub(5)).unwrap_or_default();
            match out.last_mut() {
                Some((last, bytes)) if last.as_slice() == key => *bytes += v.len() as u64,
                _ => out.push((key.to_vec(), v.len() as u64)),
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_go_in_pieces_and_come_back_whole() {
        let d = tempfile::tempdir().unwrap();
        let b = Bulk::open(d.path()).unwrap();
        let bytes: Vec<u8> = (0..(3 * PIECE + 17)).map(|i| (i % 251) as u8).collect();
        let p = Pointer::decode(&b.put(b"j/a000001/x", &bytes).unwrap()).unwrap();
        assert_eq!(p, Pointer { len: bytes.len() as u64, pieces: 4 });
        b.put(b"j/a000001/y", b"small").unwrap();
        assert_eq!(b.get(b"j/a000001/x", p).unwrap(), bytes);
        assert_eq!(
            b.files().unwrap(),
            vec![(b"j/a000001/x".to_vec(), bytes.len() as u64), (b"j/a000001/y".to_vec(), 5)]
        );
        b.remove(b"j/a000001/x").unwrap();
        assert!(matches!(b.get(b"j/a000001/x", p), Err(StoreError::Corrupt { .. })));
        assert_eq!(b.files().unwrap().len(), 1);
        // The bytes themselves (an older store's values) are no pointer.
        assert_eq!(Pointer::decode(b"{\"step\": 1}"), None);
        assert_eq!(Pointer::decode(&[0x50, 1, 0, 0, 0, 0, 0, 0, b'{']), None);
    }
}
