//! Makes sled's blob files durable, which sled 0.34.7 itself never does.
//!
//! sled stores a value over a quarter of a log segment (128 KiB in the
//! metadata store) in a file of its own, `<db>/blobs/<lsn>`, and its log
//! only points at it. `flush` fsyncs the log, never the blob file nor its
//! directory (`pagecache/blob_io.rs`: `write_blob` has no sync; see also
//! spacejam/sled#1077). So after a power loss or a kernel crash, a flushed
//! log can point at a blob whose bytes never reached the disk: recovery
//! skips it as dangling, and an acknowledged value (a finished run's
//! training records, 0.2 MB packed) is silently gone. A killed process
//! loses nothing this way, since the page cache outlives it, so only this
//! module stands between a result and a machine that loses power.
//!
//! After every flush of the metadata store, [`BlobSync::sync`] fsyncs each
//! blob file not yet synced, then the directory, before the flush counts as
//! durable. A blob is written before its insert returns, so every blob of
//! a write the flush covers is on disk when it is acknowledged. The scan is
//! skipped while the directory is unchanged: its modification time is the
//! same as at the last scan and older than [`SETTLED`], so that a file made
//! within the timestamp's granularity of the last scan is not missed.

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

/// The blob files of one sled database already made durable.
pub(super) struct BlobSync {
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

impl BlobSync {
    /// For the sled database whose files are in `db_dir`.
    pub(super) fn new(db_dir: &Path) -> Self {
        Self { dir: db_dir.join("blobs"), state: Mutex::default() }
    }

    /// Fsyncs every blob file not synced yet, then their directory; returns
    /// how many files it synced.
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
            let name = entry?.file_name();
            if !state.synced.contains(&name) {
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

    /// Blob files on disk that no sync has covered.
    #[cfg(test)]
    pub(super) fn unsynced(&self) -> Vec<std::ffi::OsString> {
        let state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let mut names: Vec<_> = std::fs::read_dir(&self.dir)
            .map(|d| d.filter_map(|e| e.ok().map(|e| e.file_name())).collect())
            .unwrap_or_default();
        names.retain(|n| !state.synced.contains(n));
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
        let blobs = BlobSync::new(dir.path());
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
        let blobs = BlobSync::new(dir.path());
        assert_eq!(blobs.sync().unwrap(), 0, "no blobs directory at all");
        let db = sled::open(dir.path()).unwrap();
        db.insert("small", &b"x"[..]).unwrap();
        db.flush().unwrap();
        assert_eq!(blobs.sync().unwrap(), 0);
        assert!(blobs.unsynced().is_empty());
    }
}
