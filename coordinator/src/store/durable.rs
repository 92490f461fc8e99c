//! Makes a sled flush durable, which sled 0.34.7's own `flush` is not.
//! The one place of the store that fsyncs sled's files: [`Durable::sync`]
//! runs after every flush that precedes an acknowledgement, of the
//! metadata store and of the checkpoint database alike.
//!
//! What sled leaves out, and so this module does:
//! - **The log.** On Linux, without io_uring, sled writes its log with
//!   `pwrite` and `sync_file_range` (`pagecache/iobuf.rs`), which flushes
//!   neither the file's metadata nor the drive's cache; its `sync_all`
//!   runs in a background thread every 500 ms and on some segment
//!   changes, not before `flush()` returns. So an acknowledged completion
//!   could be lost to a power cut. [`Durable::sync`] `fdatasync`s the log
//!   file (`<db>/db`) every time.
//! - **Blob files.** sled stores a value over a quarter of a log segment
//!   (128 KiB in the metadata store) in a file of its own,
//!   `<db>/blobs/<lsn>`, and its log only points at it. `flush` never
//!   syncs the blob file nor its directory (`pagecache/blob_io.rs`:
//!   `write_blob` has no sync; see also spacejam/sled#1077), so a flushed
//!   log could point at a blob whose bytes never reached the disk:
//!   recovery skips it as dangling, and an acknowledged value (a finished
//!   run's training records, 0.2 MB packed) would be silently gone.
//! - **New files and their names.** `conf`, the log itself and snapshots
//!   are made once; each is synced once, and its directory, so that the
//!   names are found after a power cut.
//!
//! A killed process loses nothing of this, since the page cache outlives
//! it: only a power cut or a kernel crash shows it, which
//! `tests/power_loss.rs` simulates on a file system that drops what was
//! never synced.
//!
//! New files are found by scanning a directory, skipped while it is
//! unchanged: its modification time is the same as at the last scan and
//! older than [`SETTLED`], so that a file made within the timestamp's
//! granularity of the last scan is not missed.

use std::collections::HashSet;
use std::fs::File;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, SystemTime};

/// How old the directory's modification time must be before an unchanged
/// one is trusted to mean no new file (our choice): far above ext4's
/// timestamp granularity (a jiffy, 1 to 10 ms).
const SETTLED: Duration = Duration::from_secs(1);

/// Makes a sled database's flushes durable ([`Durable::sync`]).
pub(super) struct Durable {
    /// The log, `<db>/db`, opened once.
    log: File,
    /// The database's own directory: `conf`, the log, snapshots.
    files: NewFiles,
    /// Its blob files.
    blobs: NewFiles,
}

impl Durable {
    /// For the sled database whose files are in `db_dir`, once sled has
    /// opened it.
    /// Syncs what sled made there so far (its `conf` and log, and their
    /// names), so that a store created just before a power cut still opens.
    pub(super) fn open(db_dir: &Path) -> io::Result<Self> {
        let log = File::open(db_dir.join("db"))?;
        let durable = Self { log, files: NewFiles::new(db_dir.to_owned()), blobs: NewFiles::new(db_dir.join("blobs")) };
        durable.sync()?;
        Ok(durable)
    }

    /// After a sled `flush`: blob files first, since the log points at
    /// them and must never be durable before they are; then the log's
    /// bytes; then every other new file and the names of new ones. Only
    /// then is the flush durable. (sled's own background `sync_all` of the
    /// log, which could make it durable before its blobs, is off: see
    /// [`config`].)
    pub(super) fn sync(&self) -> io::Result<()> {
        self.blobs.sync()?;
        self.log.sync_data()?;
        self.files.sync()?;
        Ok(())
    }

    /// Bytes free to unprivileged writers on the file system of the log.
    pub(super) fn free_bytes(&self) -> io::Result<u64> {
        use std::os::fd::AsRawFd;
        // SAFETY: fstatvfs fills the struct we own from an fd we hold open.
        let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
        if unsafe { libc::fstatvfs(self.log.as_raw_fd(), &mut st) } != 0 {
            return Err(io::Error::last_os_error());
        }
        Ok(st.f_bavail.saturating_mul(st.f_frsize))
    }
}

/// sled's configuration for a database at `path` whose flushes this module
/// makes durable: sled's periodic flusher off, which would `sync_all` the
/// log every 500 ms whatever its blob files (every flush that matters is
/// the store's own, and goes through [`Durable::sync`]).
pub(super) fn config(path: &Path) -> sled::Config {
    sled::Config::new().path(path).flush_every_ms(None)
}

#[cfg(test)]
impl Durable {
    /// Files, blobs included, that no sync has covered.
    pub(super) fn unsynced(&self) -> Vec<std::ffi::OsString> {
        let mut all = self.files.unsynced();
        all.extend(self.blobs.unsynced());
        all
    }
}

/// The files of one directory already made durable.
pub(super) struct NewFiles {
    dir: PathBuf,
    state: Mutex<State>,
}

#[derive(Default)]
struct State {
    /// The directory's modification time at the last scan.
    scanned_at: Option<SystemTime>,
    /// Names of the files synced, as far as the last scan saw them.
    synced: HashSet<std::ffi::OsString>,
}

impl NewFiles {
    /// For the files of `dir`.
    pub(super) fn new(dir: PathBuf) -> Self {
        Self { dir, state: Mutex::default() }
    }

    /// Fsyncs every file not synced yet, then the directory; returns how
    /// many files it synced.
    pub(super) fn sync(&self) -> io::Result<usize> {
        let mut state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let modified = match std::fs::metadata(&self.dir) {
            Ok(m) => m.modified()?,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(0),
            Err(e) => return Err(e),
        };
        let settled = SystemTime::now().duration_since(modified).is_ok_and(|age| age > SETTLED);
        if state.scanned_at == Some(modified) && settled {
            return Ok(0);
        }
        let mut present = HashSet::new();
        let mut fresh = 0;
        for entry in std::fs::read_dir(&self.dir)? {
            let entry = entry?;
            let name = entry.file_name();
            if !state.synced.contains(&name) && entry.file_type()?.is_file() {
                match File::open(self.dir.join(&name)) {
                    Ok(f) => f.sync_data()?,
                    // Removed by sled meanwhile: nothing left to keep.
                    Err(e) if e.kind() == io::ErrorKind::NotFound => continue,
                    Err(e) => return Err(e),
                }
                fresh += 1;
            }
            present.insert(name);
        }
        if fresh > 0 {
            // The files' names, so that recovery finds them.
            File::open(&self.dir)?.sync_all()?;
        }
        state.synced = present;
        state.scanned_at = Some(modified);
        Ok(fresh)
    }

    /// Files on disk that no sync has covered.
    #[cfg(test)]
    pub(super) fn unsynced(&self) -> Vec<std::ffi::OsString> {
        let state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let mut names: Vec<_> = std::fs::read_dir(&self.dir)
            .map(|d| d.filter_map(|e| e.ok().map(|e| e.file_name())).collect())
            .unwrap_or_default();
        names.retain(|n| !state.synced.contains(n) && self.dir.join(n).is_file());
        names
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A value sled keeps as a blob file (over 128 KiB, with the default
    /// 512 KiB segments).
    fn big(fill: u8) -> Vec<u8> {
        vec![fill; 300_000]
    }

    #[test]
    fn each_blob_is_synced_once_and_a_new_one_right_after_a_scan_is_not_missed() {
        let dir = tempfile::tempdir().unwrap();
        let db = sled::open(dir.path()).unwrap();
        let blobs = NewFiles::new(dir.path().join("blobs"));
        db.insert("a", big(1)).unwrap();
        db.flush().unwrap();
        assert_eq!(blobs.unsynced().len(), 1, "sled made no blob file: the test tests nothing");
        assert_eq!(blobs.sync().unwrap(), 1);
        assert!(blobs.unsynced().is_empty());
        assert_eq!(blobs.sync().unwrap(), 0, "a synced file is synced again");
        // Within the directory timestamp's granularity of the last scan.
        db.insert("b", big(2)).unwrap();
        db.flush().unwrap();
        assert_eq!(blobs.unsynced().len(), 1);
        assert_eq!(blobs.sync().unwrap(), 1, "a blob made right after a scan was missed");
        assert!(blobs.unsynced().is_empty());
    }

    #[test]
    fn a_database_without_blobs_costs_one_stat() {
        let dir = tempfile::tempdir().unwrap();
        let blobs = NewFiles::new(dir.path().join("blobs"));
        assert_eq!(blobs.sync().unwrap(), 0, "no blobs directory at all");
        let db = sled::open(dir.path()).unwrap();
        db.insert("small", &b"x"[..]).unwrap();
        db.flush().unwrap();
        assert_eq!(blobs.sync().unwrap(), 0);
        assert!(blobs.unsynced().is_empty());
    }
}
