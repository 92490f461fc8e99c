//! The directory layout of the checkpoint database, `<store>/checkpoints/`:
//! which generation of it is live, and removing what others left.
//!
//! sled reuses the space of removed values but never shrinks its file, so a
//! database that once held a study's open checkpoints keeps their size on
//! disk after they retire. It is shrunk by copying what is live into a new
//! sled database, a *generation*, beside it (`gen-000002/`), and then
//! pointing the file `CURRENT` at it: the rename that replaces `CURRENT` is
//! the one atomic step. A crash before it leaves the old generation live
//! and a partial new one, removed at the next open; a crash after it leaves
//! the old one, removed likewise. (Stores of the release before
//! generations kept the database in `checkpoints/` itself; the upgrade of
//! format 1 stores moves it, `store::migrate`.)

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::store::StoreError;

/// Names the live generation.
const CURRENT: &str = "CURRENT";
/// `CURRENT` being written.
const NEXT: &str = "CURRENT.next";

/// A generation of the checkpoint database.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Generation(pub u32);

impl Generation {
    /// Its directory under `root` (`<store>/checkpoints`).
    pub(super) fn path(self, root: &Path) -> PathBuf {
        root.join(self.name())
    }

    /// The one after it.
    pub(super) fn next(self) -> Self {
        Self(self.0 + 1)
    }

    fn name(self) -> String {
        format!("gen-{:06}", self.0)
    }

    fn parse(name: &str) -> Option<Self> {
        let n: u32 = name.strip_prefix("gen-")?.parse().ok()?;
        (n > 0 && Self(n).name() == name).then_some(Self(n))
    }
}

fn access(path: &Path, e: &std::io::Error) -> StoreError {
    StoreError::Access { path: path.display().to_string(), reason: e.to_string() }
}

/// The live generation under `root`, and whether it is the first of a new
/// database, which the caller [`point`]s at once sled has made it. What an
/// interrupted or finished compaction left is removed.
pub(super) fn settle(root: &Path) -> Result<(Generation, bool), StoreError> {
    std::fs::create_dir_all(root).map_err(|e| access(root, &e))?;
    // No pointer: a new database (perhaps made before a crash, its first
    // generation not yet pointed at).
    let live = current(root)?.map_or((Generation(1), true), |g| (g, false));
    cleanup(root, live.0)?;
    Ok(live)
}

/// The generation `CURRENT` under `root` names, checked to be there;
/// `None` when there is no `CURRENT` (no database yet). Reads only.
pub(super) fn current(root: &Path) -> Result<Option<Generation>, StoreError> {
    match std::fs::read_to_string(root.join(CURRENT)) {
        Ok(text) => {
            let g = Generation::parse(text.trim()).ok_or_else(|| StoreError::Damaged {
                path: root.display().to_string(),
                reason: format!("{CURRENT} names no generation: {:?}", text.chars().take(40).collect::<String>()),
            })?;
            if !g.path(root).join("conf").is_file() {
                let reason = format!("{CURRENT} names {}, which is missing", g.name());
                return Err(StoreError::Damaged { path: root.display().to_string(), reason });
            }
            Ok(Some(g))
        }
        // sled's files in the root itself: a database of format 1 that was
        // not upgraded. Removing them as leftovers would lose it.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && root.join("conf").is_file() => {
            let reason = "its sled database is not in a generation (a store of format 1 not upgraded)".into();
            Err(StoreError::Damaged { path: root.display().to_string(), reason })
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(access(root, &e)),
    }
}

/// Copies the live generation under `root`, if any, and its `CURRENT` into
/// `to` (a scratch directory), reading `root` only: a read-only command
/// opens the copy, whose recovery writes to it alone.
pub(crate) fn copy_live(root: &Path, to: &Path) -> Result<bool, StoreError> {
    let Some(g) = current(root)? else { return Ok(false) };
    let (from, into) = (g.path(root), g.path(to));
    std::fs::create_dir_all(&into).map_err(|e| access(to, &e))?;
    for entry in std::fs::read_dir(&from).map_err(|e| access(&from, &e))? {
        let entry = entry.map_err(|e| access(&from, &e))?;
        let name = entry.file_name();
        let text = name.to_string_lossy();
        // sled's files; its lock is taken on `db`, so a copy holds no lock.
        if text == "conf" || text == "db" || text.starts_with("snap.") {
            std::fs::copy(entry.path(), into.join(&name)).map_err(|e| access(&from, &e))?;
        }
    }
    std::fs::write(to.join(CURRENT), format!("{}\n", g.name())).map_err(|e| access(to, &e))?;
    Ok(true)
}

/// Makes `g` the live generation, durably.
pub(super) fn point(root: &Path, g: Generation) -> Result<(), StoreError> {
    let next = root.join(NEXT);
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&next)?;
        writeln!(f, "{}", g.name())?;
        f.sync_all()?;
        std::fs::rename(&next, root.join(CURRENT))?;
        std::fs::File::open(root)?.sync_all()
    };
    write().map_err(|e| access(root, &e))
}

/// Removes everything under `root` but `live` and `CURRENT`: generations
/// that were replaced or never made live, and a half-written `CURRENT`.
pub(super) fn cleanup(root: &Path, live: Generation) -> Result<(), StoreError> {
    for entry in std::fs::read_dir(root).map_err(|e| access(root, &e))?.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name == CURRENT || name == live.name() {
            continue;
        }
        let path = entry.path();
        let gone = if path.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) };
        gone.map_err(|e| access(&path, &e))?;
    }
    Ok(())
}

/// Waits (a few seconds at most) until sled has closed the database in
/// `dir`, which it holds an exclusive `flock` on while open; `false` if it
/// did not.
pub(super) fn closed(dir: &Path) -> bool {
    let Ok(db) = std::fs::File::open(dir.join("db")) else { return true };
    for _ in 0..500 {
        // flock(2), sled's lock; closing `db` releases it.
        if db.try_lock().is_ok() {
            return true;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    false
}

/// The bytes of every file under `dir`.
pub(crate) fn disk_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir).map_or(0, |entries| {
        entries
            .flatten()
            .map(|e| match e.metadata() {
                Ok(m) if m.is_dir() => disk_bytes(&e.path()),
                Ok(m) => m.len(),
                Err(_) => 0,
            })
            .sum()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(root: &Path) -> Vec<String> {
        let mut v: Vec<String> =
            std::fs::read_dir(root).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
        v.sort();
        v
    }

    #[test]
    fn generations_are_named_one_way() {
        assert_eq!(Generation::parse("gen-000002"), Some(Generation(2)));
        for bad in ["gen-0", "gen-000000", "gen-00000x", "gen-+00002", "conf", ""] {
            assert_eq!(Generation::parse(bad), None, "{bad}");
        }
        assert_eq!(Generation(7).next().name(), "gen-000008");
    }

    #[test]
    fn a_new_root_gets_the_first_generation_and_leftovers_go() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("checkpoints");
        assert_eq!(settle(&root).unwrap(), (Generation(1), true));
        assert!(names(&root).is_empty());
        std::fs::create_dir(root.join("gen-000001")).unwrap();
        std::fs::write(root.join("gen-000001/conf"), "x").unwrap();
        // Made but not yet pointed at: the same again.
        assert_eq!(settle(&root).unwrap(), (Generation(1), true));
        assert_eq!(names(&root), ["gen-000001"]);
        point(&root, Generation(1)).unwrap();
        // An interrupted compaction: a new generation never made live, and
        // a half-written pointer.
        std::fs::create_dir(root.join("gen-000002")).unwrap();
        std::fs::write(root.join(NEXT), "gen-000002").unwrap();
        assert_eq!(settle(&root).unwrap(), (Generation(1), false));
        assert_eq!(names(&root), ["CURRENT", "gen-000001"]);
        // A finished one: the old generation stayed.
        std::fs::create_dir(root.join("gen-000002")).unwrap();
        std::fs::write(root.join("gen-000002/conf"), "x").unwrap();
        point(&root, Generation(2)).unwrap();
        assert_eq!(settle(&root).unwrap(), (Generation(2), false));
        assert_eq!(names(&root), ["CURRENT", "gen-000002"]);
    }

    #[test]
    fn a_database_in_the_root_itself_is_refused_and_kept() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().to_owned();
        for f in ["conf", "db", "snap.0000000000001234"] {
            std::fs::write(root.join(f), "x").unwrap();
        }
        let e = settle(&root).unwrap_err().to_string();
        assert!(e.contains("format 1 not upgraded"), "{e}");
        assert_eq!(names(&root), ["conf", "db", "snap.0000000000001234"]);
    }

    #[test]
    fn a_damaged_pointer_is_named_and_nothing_goes() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().to_owned();
        std::fs::create_dir(root.join("gen-000001")).unwrap();
        std::fs::write(root.join(CURRENT), "gen-00000\u{1}").unwrap();
        let e = settle(&root).unwrap_err().to_string();
        assert!(e.contains("CURRENT names no generation"), "{e}");
        std::fs::write(root.join(CURRENT), "gen-000003\n").unwrap();
        let e = settle(&root).unwrap_err().to_string();
        assert!(e.contains("names gen-000003, which is missing"), "{e}");
        assert_eq!(names(&root), ["CURRENT", "gen-000001"]);
    }
}
