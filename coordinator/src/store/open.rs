//! Opening a store without harming it. sled repairs its log when it opens:
//! it ends the log at the first record that fails its checksum and
//! overwrites everything after it. After a crash that is right (only a
//! torn, unacknowledged tail is lost), but a store damaged in the middle
//! would be cut short silently, even emptied, and then refused or, worse,
//! served with its results gone.
//!
//! So two things guard an open:
//! - **The seal.** Every flush writes a sequence number into the store
//!   (`meta/seq`) and then into the small file `seal` beside sled's files.
//!   A log whose recovered sequence is behind the seal has lost writes that
//!   were acknowledged: the store is damaged.
//! - **A trial on a scratch copy.** sled first recovers a copy (its `conf`,
//!   `db` and snapshots copied, its blob files linked, never written) in a
//!   temporary directory. Only a store that passes there is opened itself,
//!   so a refused store is left exactly as it was. Read-only commands query
//!   the copy and never write to the store at all.

use std::os::unix::fs::FileExt;
use std::path::Path;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};

use super::bulk::{self, Bulk};
use super::durable::Durable;
use super::{migrate, Durability, Store, StoreError, FORMAT};

/// The seal file, beside sled's own files.
pub(super) const SEAL_FILE: &str = "seal";

/// The sequence number the seal holds; 0 where there is no seal (a new
/// store, or one written before seals).
pub(super) fn sealed(dir: &Path) -> Result<u64, StoreError> {
    let path = dir.join(SEAL_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(access(dir, &e)),
    };
    // Empty: made, but no flush sealed yet.
    if text.trim().is_empty() {
        return Ok(0);
    }
    text.trim().parse().map_err(|_| StoreError::Damaged {
        path: dir.display().to_string(),
        reason: format!("its {SEAL_FILE} file does not hold a number: {:?}", text.chars().take(40).collect::<String>()),
    })
}

/// Refuses a store whose recovered log is behind its seal.
pub(super) fn check_seal(dir: &Path, recovered: u64) -> Result<(), StoreError> {
    let sealed = sealed(dir)?;
    if recovered < sealed {
        return Err(StoreError::Damaged {
            path: dir.display().to_string(),
            reason: format!(
                "its log ends at flush {recovered}, before flush {sealed}, the last one acknowledged: \
                 opening it would discard acknowledged writes. Nothing was changed; restore it from a \
                 backup, or move it aside to start afresh"
            ),
        });
    }
    Ok(())
}

/// The seal of an open store: rewritten in place after every flush.
pub(super) struct Seal(std::fs::File);

impl Seal {
    pub(super) fn open(dir: &Path) -> Result<Self, StoreError> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(dir.join(SEAL_FILE))
            .map_err(|e| access(dir, &e))?;
        Ok(Self(file))
    }

    /// Records that flush `seq` is durable. Fixed width, one write, no
    /// fsync: a seal that lags (after a power cut) only checks less.
    pub(super) fn write(&self, seq: u64) -> std::io::Result<()> {
        self.0.write_all_at(format!("{seq:020}\n").as_bytes(), 0)
    }
}

/// Refuses at once a store that another process holds (sled `flock`s its
/// `db` file), before anything is copied. The lock is let go again so that
/// sled can take it.
pub(super) fn check_unlocked(dir: &Path) -> Result<(), StoreError> {
    let db = match std::fs::File::open(dir.join("db")) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(access(dir, &e)),
    };
    // `try_lock` is flock(2) with LOCK_EX | LOCK_NB on Linux, the lock sled
    // takes.
    match db.try_lock() {
        Ok(()) => Ok(()), // closing `db` releases the lock
        Err(std::fs::TryLockError::WouldBlock) => Err(StoreError::Locked { path: dir.display().to_string() }),
        Err(std::fs::TryLockError::Error(e)) => Err(access(dir, &e)),
    }
}

/// A scratch copy of the store in `dir` for sled to recover: `conf`, `db`
/// and snapshots copied; each blob file a symbolic link to the original
/// (sled only reads blobs, and its recovery only unlinks them).
pub(super) fn scratch_copy(dir: &Path) -> Result<tempfile::TempDir, StoreError> {
    let scratch = tempfile::Builder::new().prefix("mergesweep-open-").tempdir().map_err(|e| access(dir, &e))?;
    let blobs = scratch.path().join("blobs");
    std::fs::create_dir(&blobs).map_err(|e| access(dir, &e))?;
    for entry in std::fs::read_dir(dir).map_err(|e| access(dir, &e))? {
        let entry = entry.map_err(|e| access(dir, &e))?;
        let name = entry.file_name();
        let text = name.to_string_lossy();
        if text == "conf" || text == "db" || text.starts_with("snap.") {
            std::fs::copy(entry.path(), scratch.path().join(&name)).map_err(|e| access(dir, &e))?;
        }
    }
    if let Ok(entries) = std::fs::read_dir(dir.join("blobs")) {
        for entry in entries.flatten() {
            let target = std::fs::canonicalize(entry.path()).map_err(|e| access(dir, &e))?;
            std::os::unix::fs::symlink(target, blobs.join(entry.file_name())).map_err(|e| access(dir, &e))?;
        }
    }
    Ok(scratch)
}

fn access(dir: &Path, e: &std::io::Error) -> StoreError {
    StoreError::Access { path: dir.display().to_string(), reason: e.to_string() }
}

impl Store {
    /// Opens the store that `dir` holds, for the commands that only read:
    /// `dir` is a store (`serve --data`), or a data directory of `coordinator
    /// sweep`, whose store is `dir/store`. A path with no store is refused;
    /// none is created. The queries read a recovered scratch copy, so that
    /// the store itself is never written.
    pub fn open_existing(dir: &Path) -> Result<Self, StoreError> {
        let found = Self::locate(dir)?;
        check_unlocked(&found)?;
        let scratch = scratch_copy(&found)?;
        let (mut store, format_1) = Self::open_db(scratch.path(), &found, false)?;
        if format_1 {
            return Err(StoreError::Outdated { path: found.display().to_string(), found: migrate::FORMAT_1 });
        }
        store._scratch = Some(Arc::new(scratch));
        Ok(store)
    }

    /// [`Store::open_existing`], with a scratch copy of the checkpoint
    /// database too, for `download --data`: the final nets live there.
    /// The copy costs the database's size on disk (a finished sweep's is
    /// mostly its final nets), paid only by the command that needs it.
    pub fn open_existing_with_nets(dir: &Path) -> Result<Self, StoreError> {
        let mut store = Self::open_existing(dir)?;
        let found = Self::locate(dir)?;
        let scratch = store._scratch.clone().ok_or_else(|| StoreError::Access {
            path: found.display().to_string(),
            reason: "a read-only open made no scratch copy".into(),
        })?;
        // Beside the copy of the metadata store, as in the store itself.
        if bulk::layout::copy_live(&found.join(bulk::DIR), &scratch.path().join(bulk::DIR))? {
            store.bulk = Some(Arc::new(Bulk::open(scratch.path())?));
        }
        Ok(store)
    }

    /// The store that `dir` holds: `dir` itself (`serve --data`) or
    /// `dir/store` (`sweep --data`). A path with no store is refused.
    pub fn locate(dir: &Path) -> Result<std::path::PathBuf, StoreError> {
        if dir.join("conf").is_file() {
            return Ok(dir.to_owned());
        }
        if dir.join("store").join("conf").is_file() {
            return Ok(dir.join("store"));
        }
        let reason = match std::fs::read_dir(dir).map(|mut entries| entries.next().is_none()) {
            Err(_) if !dir.exists() => "it does not exist",
            Err(_) => "it cannot be read",
            Ok(true) => "it is empty",
            Ok(false) => "it holds other files",
        };
        Err(StoreError::Missing { path: dir.display().to_string(), reason })
    }

    /// Opens (or creates) the store in `dir`. An existing store is first
    /// recovered on a scratch copy: one that fails there is refused and
    /// left as it was.
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        let path = dir.display().to_string();
        let mut exists = false;
        if dir.exists() {
            if !dir.is_dir() {
                return Err(StoreError::NotOurs { path, reason: "it is a file".into() });
            }
            let entries: Vec<_> = std::fs::read_dir(dir)
                .map_err(|e| StoreError::NotOurs { path: path.clone(), reason: e.to_string() })?
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect();
            exists = entries.iter().any(|e| e == "conf");
            if !entries.is_empty() && !exists {
                let reason = format!("it holds other files ({})", entries.join(", "));
                return Err(StoreError::NotOurs { path, reason });
            }
        }
        if exists {
            check_unlocked(dir)?;
            let scratch = scratch_copy(dir)?;
            drop(Self::open_db(scratch.path(), dir, false)?);
        }
        let (mut store, format_1) = Self::open_db(dir, dir, !exists)?;
        store.seal = Some(Arc::new(Seal::open(dir)?));
        let generation = format_1 && migrate::checkpoint_dir(dir)?;
        store.bulk = Some(Arc::new(Bulk::open(dir)?));
        if format_1 {
            store.upgraded = Some(migrate::upgrade(&store, generation)?);
        }
        Ok(store)
    }

    /// Lets sled open (and recover) the store files in `at`, which are
    /// those of the store in `dir` or a copy of them, and checks the format
    /// marker and the seal; `true` with a store of format 1, which
    /// [`migrate`] upgrades. Only a `new` store gets the marker.
    fn open_db(at: &Path, dir: &Path, new: bool) -> Result<(Self, bool), StoreError> {
        let path = dir.display().to_string();
        let db = super::durable::config(at).open().map_err(|e| open_error(&path, e))?;
        let meta = db.open_tree("meta")?;
        let recovered = match meta.get("seq")? {
            Some(v) => u64::from_be_bytes(v.as_ref().try_into().map_err(|_| StoreError::Damaged {
                path: path.clone(),
                reason: "its flush sequence number is not 8 bytes".into(),
            })?),
            None => 0,
        };
        check_seal(dir, recovered)?;
        let format_1 = match meta.get("format")? {
            Some(found) if found.as_ref() == FORMAT.as_bytes() => false,
            Some(found) if found.as_ref() == migrate::FORMAT_1.as_bytes() => true,
            Some(found) => {
                return Err(StoreError::Incompatible { path, found: String::from_utf8_lossy(&found).into_owned() })
            }
            None if db.tree_names().len() > 2 || !db.is_empty() => {
                return Err(StoreError::NotOurs { path, reason: "a sled database without our format marker".into() })
            }
            None if new => {
                meta.insert("format", FORMAT)?;
                db.flush()?;
                false
            }
            None => {
                return Err(StoreError::NotOurs { path, reason: "a sled database without our format marker".into() })
            }
        };
        let sync = Durability {
            written: AtomicU64::default(),
            durable: AtomicU64::default(),
            flushing: Mutex::new(recovered),
            times: Default::default(),
            failed: Mutex::default(),
            files: Durable::open(at).map_err(|e| access(dir, &e))?,
        };
        let store = Self {
            sync: Arc::new(sync),
            seal: None,
            _scratch: None,
            bulk: None,
            upgraded: None,
            pending: Arc::default(),
            turns: Arc::default(),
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
        };
        store.redo()?;
        Ok((store, format_1))
    }
}

/// Says what kept sled from opening `path`: a lock held by another
/// process, permissions, or damage.
fn open_error(path: &str, e: sled::Error) -> StoreError {
    let path = path.to_owned();
    match e {
        // sled words its failed `flock` so, wrapping EWOULDBLOCK.
        sled::Error::Io(io)
            if io.kind() == std::io::ErrorKind::WouldBlock || io.to_string().contains("acquire lock") =>
        {
            StoreError::Locked { path }
        }
        sled::Error::Io(io) => StoreError::Access { path, reason: io.to_string() },
        sled::Error::Corruption { .. } => StoreError::Damaged { path, reason: e.to_string() },
        other => StoreError::Sled(other),
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;
    use std::path::PathBuf;

    use super::*;
    use crate::store::{once_released, Store};

    /// Every file under `dir` with its bytes.
    fn files(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
        let mut out = BTreeMap::new();
        for entry in std::fs::read_dir(dir).unwrap().flatten() {
            let p = entry.path();
            if p.is_dir() {
                out.extend(files(&p));
            } else {
                out.insert(p.clone(), std::fs::read(&p).unwrap());
            }
        }
        out
    }

    /// A store with `n` flushed events, closed.
    fn store_with_events(dir: &Path, n: usize) {
        let s = Store::open(dir).unwrap();
        for i in 0..n {
            s.event(&format!("event {i} {}", "x".repeat(200))).unwrap();
            s.flush().unwrap();
        }
    }

    #[test]
    fn each_flush_is_sealed_and_a_healthy_store_reopens_with_everything() {
        let d = tempfile::tempdir().unwrap();
        store_with_events(d.path(), 5);
        assert_eq!(sealed(d.path()).unwrap(), 5);
        let s = once_released(|| Store::open(d.path())).unwrap();
        assert_eq!(s.events().unwrap().len(), 5);
        s.event("one more").unwrap();
        s.flush().unwrap();
        assert_eq!(sealed(d.path()).unwrap(), 6, "numbering goes on from the recovered flush");
    }

    #[test]
    fn a_read_only_open_never_writes_to_the_store() {
        let d = tempfile::tempdir().unwrap();
        store_with_events(d.path(), 3);
        let before = files(d.path());
        let s = once_released(|| Store::open_existing(d.path())).unwrap();
        assert_eq!(s.events().unwrap().len(), 3);
        drop(s);
        assert_eq!(files(d.path()), before, "sled recovered a scratch copy, not the store");
    }

    #[test]
    fn a_store_damaged_mid_log_is_refused_by_every_open_and_left_byte_for_byte() {
        let d = tempfile::tempdir().unwrap();
        store_with_events(d.path(), 20);
        // Flip bytes well inside the log: sled would end the log there
        // and overwrite what follows.
        let db = d.path().join("db");
        let mut bytes = std::fs::read(&db).unwrap();
        let at = bytes.len() / 3;
        for b in &mut bytes[at..at + 8] {
            *b ^= 0xff;
        }
        std::fs::write(&db, bytes).unwrap();
        let before = files(d.path());
        for e in [once_released(|| Store::open(d.path())).err(), once_released(|| Store::open_existing(d.path())).err()]
        {
            let e = e.expect("refused");
            assert!(matches!(e, StoreError::Damaged { .. }), "{e}");
            assert!(e.to_string().contains("before flush 20"), "{e}");
        }
        assert_eq!(files(d.path()), before, "a refused store is left as it was");
    }

    #[test]
    fn a_store_from_before_seals_opens_and_a_garbled_seal_is_named() {
        let d = tempfile::tempdir().unwrap();
        store_with_events(d.path(), 2);
        std::fs::remove_file(d.path().join(SEAL_FILE)).unwrap();
        let s = once_released(|| Store::open(d.path())).unwrap();
        assert_eq!(s.events().unwrap().len(), 2);
        s.event("x").unwrap();
        s.flush().unwrap();
        assert_eq!(sealed(d.path()).unwrap(), 3);
        drop(s);
        std::fs::write(d.path().join(SEAL_FILE), "garbage").unwrap();
        let e = once_released(|| Store::open(d.path())).err().expect("refused");
        assert!(matches!(e, StoreError::Damaged { .. }) && e.to_string().contains("seal"), "{e}");
    }
}
