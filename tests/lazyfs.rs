//! A FUSE file system that loses, at a simulated power cut, every byte
//! that was written but never fsynced: LazyFS's model, in this process,
//! with the `fuser` crate. It passes a backing directory through, except
//! that file data is written into a page cache of its own and reaches the
//! backing file only on `fsync`/`fdatasync` of that file. Metadata
//! (creating, renaming, removing, truncating) goes through at once.
//! [`LazyFs::crash`] drops the cache and unmounts; a new mount over the
//! same backing directory sees what a machine sees after power returns.
//!
//! The page cache of the kernel is out of the way: without FUSE's
//! writeback cache, every `write` reaches this process at once, and
//! `sync_file_range` (what sled's flush calls) sends nothing, so it makes
//! nothing durable here, as it makes no metadata or drive cache durable
//! on a real disk.

use std::collections::{BTreeMap, HashMap};
use std::ffi::OsStr;
use std::fs::{File, OpenOptions};
use std::os::unix::fs::{FileExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use fuser::{
    FileAttr, FileType, Filesystem, MountOption, ReplyAttr, ReplyCreate, ReplyData, ReplyDirectory, ReplyEmpty,
    ReplyEntry, ReplyOpen, ReplyStatfs, ReplyWrite, Request, TimeOrNow,
};

const PAGE: u64 = 4096;
/// How long the kernel may cache names and attributes: not at all, so that
/// every size it sees is this process's.
const TTL: Duration = Duration::ZERO;

/// Unsynced bytes of one file.
#[derive(Default)]
struct Dirty {
    pages: BTreeMap<u64, Vec<u8>>,
    /// The file's size as written, when writes or truncation changed it.
    size: Option<u64>,
}

#[derive(Default)]
struct State {
    paths: HashMap<u64, PathBuf>,
    inos: HashMap<PathBuf, u64>,
    next: u64,
    dirty: HashMap<u64, Dirty>,
}

/// The file system; cheap to clone (shared state).
#[derive(Clone)]
struct Fs {
    root: PathBuf,
    state: Arc<Mutex<State>>,
}

/// A mounted LazyFs.
pub struct LazyFs {
    state: Arc<Mutex<State>>,
    session: Option<fuser::BackgroundSession>,
}

impl LazyFs {
    /// Mounts `backing` at `at`; `Err` says why it cannot be (not root, no
    /// /dev/fuse).
    pub fn mount(backing: &Path, at: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(backing)?;
        std::fs::create_dir_all(at)?;
        let mut st = State { next: 2, ..State::default() };
        st.paths.insert(fuser::FUSE_ROOT_ID, PathBuf::new());
        st.inos.insert(PathBuf::new(), fuser::FUSE_ROOT_ID);
        let state = Arc::new(Mutex::new(st));
        let fs = Fs { root: backing.to_owned(), state: state.clone() };
        let opts = [MountOption::FSName("lazyfs".into()), MountOption::RW];
        let session = fuser::spawn_mount2(fs, at, &opts)?;
        Ok(Self { state, session: Some(session) })
    }

    /// The power cut: every unsynced byte is gone, then the mount.
    pub fn crash(mut self) {
        self.state.lock().unwrap().dirty.clear();
        drop(self.session.take());
    }

    /// Unsynced bytes held now.
    pub fn unsynced_bytes(&self) -> u64 {
        self.state.lock().unwrap().dirty.values().map(|d| d.pages.len() as u64 * PAGE).sum()
    }
}

impl Drop for LazyFs {
    fn drop(&mut self) {
        if let Some(s) = self.session.take() {
            self.state.lock().unwrap().dirty.clear();
            drop(s);
        }
    }
}

fn errno(e: &std::io::Error) -> i32 {
    e.raw_os_error().unwrap_or(libc::EIO)
}

fn time(secs: i64, nsecs: i64) -> SystemTime {
    UNIX_EPOCH + Duration::new(secs.max(0) as u64, nsecs.clamp(0, 999_999_999) as u32)
}

impl Fs {
    fn path(&self, ino: u64) -> Option<PathBuf> {
        self.state.lock().unwrap().paths.get(&ino).cloned()
    }

    fn ino(&self, rel: &Path) -> u64 {
        let mut st = self.state.lock().unwrap();
        if let Some(&i) = st.inos.get(rel) {
            return i;
        }
        let i = st.next;
        st.next += 1;
        st.paths.insert(i, rel.to_owned());
        st.inos.insert(rel.to_owned(), i);
        i
    }

    fn child(&self, parent: u64, name: &OsStr) -> Option<PathBuf> {
        self.path(parent).map(|p| p.join(name))
    }

    fn attr(&self, rel: &Path) -> std::io::Result<FileAttr> {
        let m = std::fs::symlink_metadata(self.root.join(rel))?;
        let ino = self.ino(rel);
        let size = self.state.lock().unwrap().dirty.get(&ino).and_then(|d| d.size).unwrap_or(m.len());
        let kind = if m.is_dir() {
            FileType::Directory
        } else if m.file_type().is_symlink() {
            FileType::Symlink
        } else {
            FileType::RegularFile
        };
        Ok(FileAttr {
            ino,
            size,
            blocks: size.div_ceil(512),
            atime: time(m.atime(), m.atime_nsec()),
            mtime: time(m.mtime(), m.mtime_nsec()),
            ctime: time(m.ctime(), m.ctime_nsec()),
            crtime: time(m.ctime(), m.ctime_nsec()),
            kind,
            perm: (m.permissions().mode() & 0o7777) as u16,
            nlink: m.nlink() as u32,
            uid: m.uid(),
            gid: m.gid(),
            rdev: 0,
            blksize: PAGE as u32,
            flags: 0,
        })
    }

    /// Page `index` of `ino` as it reads now: cached, or from the backing file.
    fn page(&self, st: &State, ino: u64, file: Option<&File>, index: u64) -> Vec<u8> {
        if let Some(p) = st.dirty.get(&ino).and_then(|d| d.pages.get(&index)) {
            return p.clone();
        }
        let mut buf = vec![0u8; PAGE as usize];
        if let Some(f) = file {
            let mut got = 0;
            while got < buf.len() {
                match f.read_at(&mut buf[got..], index * PAGE + got as u64) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => got += n,
                }
            }
        }
        buf
    }

    /// Writes `ino`'s cached pages to its backing file and syncs it.
    fn persist(&self, ino: u64) -> std::io::Result<()> {
        let Some(rel) = self.path(ino) else { return Ok(()) };
        let dirty = self.state.lock().unwrap().dirty.remove(&ino);
        let f = OpenOptions::new().write(true).open(self.root.join(&rel))?;
        if let Some(d) = dirty {
            let size = d.size.unwrap_or(f.metadata()?.len());
            for (index, page) in &d.pages {
                let start = index * PAGE;
                if start < size {
                    let end = (size - start).min(PAGE) as usize;
                    f.write_all_at(&page[..end], start)?;
                }
            }
            f.set_len(size)?;
        }
        f.sync_all()
    }
}

impl Filesystem for Fs {
    fn lookup(&mut self, _req: &Request<'_>, parent: u64, name: &OsStr, reply: ReplyEntry) {
        match self.child(parent, name).map(|p| self.attr(&p)) {
            Some(Ok(a)) => reply.entry(&TTL, &a, 0),
            Some(Err(e)) => reply.error(errno(&e)),
            None => reply.error(libc::ENOENT),
        }
    }

    fn getattr(&mut self, _req: &Request<'_>, ino: u64, _fh: Option<u64>, reply: ReplyAttr) {
        match self.path(ino).map(|p| self.attr(&p)) {
            Some(Ok(a)) => reply.attr(&TTL, &a),
            Some(Err(e)) => reply.error(errno(&e)),
            None => reply.error(libc::ENOENT),
        }
    }

    fn setattr(
        &mut self,
        _req: &Request<'_>,
        ino: u64,
        mode: Option<u32>,
        _uid: Option<u32>,
        _gid: Option<u32>,
        size: Option<u64>,
        _atime: Option<TimeOrNow>,
        _mtime: Option<TimeOrNow>,
        _ctime: Option<SystemTime>,
        _fh: Option<u64>,
        _crtime: Option<SystemTime>,
        _chgtime: Option<SystemTime>,
        _bkuptime: Option<SystemTime>,
        _flags: Option<u32>,
        reply: ReplyAttr,
    ) {
        let Some(rel) = self.path(ino) else { return reply.error(libc::ENOENT) };
        let full = self.root.join(&rel);
        if let Some(mode) = mode {
            if let Err(e) = std::fs::set_permissions(&full, std::fs::Permissions::from_mode(mode)) {
                return reply.error(errno(&e));
            }
        }
        if let Some(size) = size {
            // Truncation is metadata: it goes through, and the cache follows.
            if let Err(e) = OpenOptions::new().write(true).open(&full).and_then(|f| f.set_len(size)) {
                return reply.error(errno(&e));
            }
            let mut st = self.state.lock().unwrap();
            if let Some(d) = st.dirty.get_mut(&ino) {
                d.pages.retain(|i, _| i * PAGE < size);
                if let Some(last) = d.pages.get_mut(&(size / PAGE)) {
                    last[(size % PAGE) as usize..].fill(0);
                }
                d.size = Some(size);
            }
        }
        match self.attr(&rel) {
            Ok(a) => reply.attr(&TTL, &a),
            Err(e) => reply.error(errno(&e)),
        }
    }

    fn mkdir(&mut self, _req: &Request<'_>, parent: u64, name: &OsStr, mode: u32, _umask: u32, reply: ReplyEntry) {
        let Some(rel) = self.child(parent, name) else { return reply.error(libc::ENOENT) };
        let made = std::fs::create_dir(self.root.join(&rel))
            .and_then(|()| std::fs::set_permissions(self.root.join(&rel), std::fs::Permissions::from_mode(mode)));
        match made.and_then(|()| self.attr(&rel)) {
            Ok(a) => reply.entry(&TTL, &a, 0),
            Err(e) => reply.error(errno(&e)),
        }
    }

    fn unlink(&mut self, _req: &Request<'_>, parent: u64, name: &OsStr, reply: ReplyEmpty) {
        let Some(rel) = self.child(parent, name) else { return reply.error(libc::ENOENT) };
        match std::fs::remove_file(self.root.join(&rel)) {
            Ok(()) => {
                let mut st = self.state.lock().unwrap();
                if let Some(ino) = st.inos.remove(&rel) {
                    st.paths.remove(&ino);
                    st.dirty.remove(&ino);
                }
                reply.ok()
            }
            Err(e) => reply.error(errno(&e)),
        }
    }

    fn rmdir(&mut self, _req: &Request<'_>, parent: u64, name: &OsStr, reply: ReplyEmpty) {
        let Some(rel) = self.child(parent, name) else { return reply.error(libc::ENOENT) };
        match std::fs::remove_dir(self.root.join(&rel)) {
            Ok(()) => {
                let mut st = self.state.lock().unwrap();
                if let Some(ino) = st.inos.remove(&rel) {
                    st.paths.remove(&ino);
                }
                reply.ok()
            }
            Err(e) => reply.error(errno(&e)),
        }
    }

    fn rename(
        &mut self,
        _req: &Request<'_>,
        parent: u64,
        name: &OsStr,
        newparent: u64,
        newname: &OsStr,
        _flags: u32,
        reply: ReplyEmpty,
    ) {
        let (Some(from), Some(to)) = (self.child(parent, name), self.child(newparent, newname)) else {
            return reply.error(libc::ENOENT);
        };
        if let Err(e) = std::fs::rename(self.root.join(&from), self.root.join(&to)) {
            return reply.error(errno(&e));
        }
        // The inode (and its unsynced bytes) moves with the name, and so do
        // those under a renamed directory; one the new name replaced is gone.
        let mut st = self.state.lock().unwrap();
        if let Some(gone) = st.inos.remove(&to) {
            st.paths.remove(&gone);
            st.dirty.remove(&gone);
        }
        let moved: Vec<(PathBuf, u64)> =
            st.inos.iter().filter(|(p, _)| p.starts_with(&from)).map(|(p, i)| (p.clone(), *i)).collect();
        for (old, ino) in moved {
            // (`join("")` would add a trailing slash: the renamed entry itself
            // takes the new name as it is.)
            let new = match old.strip_prefix(&from) {
                Ok(rest) if !rest.as_os_str().is_empty() => to.join(rest),
                _ => to.clone(),
            };
            st.inos.remove(&old);
            st.inos.insert(new.clone(), ino);
            st.paths.insert(ino, new);
        }
        reply.ok()
    }

    fn open(&mut self, _req: &Request<'_>, ino: u64, _flags: i32, reply: ReplyOpen) {
        match self.path(ino) {
            Some(_) => reply.opened(0, 0),
            None => reply.error(libc::ENOENT),
        }
    }

    fn read(
        &mut self,
        _req: &Request<'_>,
        ino: u64,
        _fh: u64,
        offset: i64,
        size: u32,
        _flags: i32,
        _lock_owner: Option<u64>,
        reply: ReplyData,
    ) {
        let Some(rel) = self.path(ino) else { return reply.error(libc::ENOENT) };
        let file = File::open(self.root.join(&rel)).ok();
        let len = match self.attr(&rel) {
            Ok(a) => a.size,
            Err(e) => return reply.error(errno(&e)),
        };
        let (start, end) = ((offset.max(0) as u64).min(len), (offset.max(0) as u64 + u64::from(size)).min(len));
        let st = self.state.lock().unwrap();
        let mut out = Vec::with_capacity((end - start) as usize);
        let mut at = start;
        while at < end {
            let page = self.page(&st, ino, file.as_ref(), at / PAGE);
            let from = (at % PAGE) as usize;
            let to = ((end - at) as usize + from).min(PAGE as usize);
            out.extend_from_slice(&page[from..to]);
            at += (to - from) as u64;
        }
        reply.data(&out)
    }

    fn write(
        &mut self,
        _req: &Request<'_>,
        ino: u64,
        _fh: u64,
        offset: i64,
        data: &[u8],
        _write_flags: u32,
        _flags: i32,
        _lock_owner: Option<u64>,
        reply: ReplyWrite,
    ) {
        let Some(rel) = self.path(ino) else { return reply.error(libc::ENOENT) };
        let file = File::open(self.root.join(&rel)).ok();
        let backing_len = file.as_ref().and_then(|f| f.metadata().ok()).map_or(0, |m| m.len());
        let mut st = self.state.lock().unwrap();
        let offset = offset.max(0) as u64;
        let mut done = 0usize;
        while done < data.len() {
            let at = offset + done as u64;
            let index = at / PAGE;
            let mut page = self.page(&st, ino, file.as_ref(), index);
            let from = (at % PAGE) as usize;
            let n = (PAGE as usize - from).min(data.len() - done);
            page[from..from + n].copy_from_slice(&data[done..done + n]);
            st.dirty.entry(ino).or_default().pages.insert(index, page);
            done += n;
        }
        let d = st.dirty.entry(ino).or_default();
        d.size = Some(d.size.unwrap_or(backing_len).max(offset + data.len() as u64));
        reply.written(data.len() as u32)
    }

    fn fsync(&mut self, _req: &Request<'_>, ino: u64, _fh: u64, _datasync: bool, reply: ReplyEmpty) {
        match self.persist(ino) {
            Ok(()) => reply.ok(),
            Err(e) => reply.error(errno(&e)),
        }
    }

    fn fsyncdir(&mut self, _req: &Request<'_>, _ino: u64, _fh: u64, _datasync: bool, reply: ReplyEmpty) {
        // Names went through at once: nothing is pending.
        reply.ok()
    }

    fn opendir(&mut self, _req: &Request<'_>, ino: u64, _flags: i32, reply: ReplyOpen) {
        match self.path(ino) {
            Some(_) => reply.opened(0, 0),
            None => reply.error(libc::ENOENT),
        }
    }

    fn readdir(&mut self, _req: &Request<'_>, ino: u64, _fh: u64, offset: i64, mut reply: ReplyDirectory) {
        let Some(rel) = self.path(ino) else { return reply.error(libc::ENOENT) };
        let entries = match std::fs::read_dir(self.root.join(&rel)) {
            Ok(d) => d.flatten().collect::<Vec<_>>(),
            Err(e) => return reply.error(errno(&e)),
        };
        let mut all = vec![(ino, FileType::Directory, ".".into()), (ino, FileType::Directory, "..".into())];
        for e in entries {
            let kind = match e.file_type() {
                Ok(t) if t.is_dir() => FileType::Directory,
                Ok(t) if t.is_symlink() => FileType::Symlink,
                _ => FileType::RegularFile,
            };
            all.push((self.ino(&rel.join(e.file_name())), kind, e.file_name()));
        }
        for (i, (ino, kind, name)) in all.into_iter().enumerate().skip(offset.max(0) as usize) {
            if reply.add(ino, (i + 1) as i64, kind, name) {
                break;
            }
        }
        reply.ok()
    }

    fn statfs(&mut self, _req: &Request<'_>, _ino: u64, reply: ReplyStatfs) {
        reply.statfs(1 << 24, 1 << 23, 1 << 23, 1 << 20, 1 << 19, PAGE as u32, 255, PAGE as u32)
    }

    fn create(
        &mut self,
        _req: &Request<'_>,
        parent: u64,
        name: &OsStr,
        mode: u32,
        _umask: u32,
        flags: i32,
        reply: ReplyCreate,
    ) {
        let Some(rel) = self.child(parent, name) else { return reply.error(libc::ENOENT) };
        let mut o = OpenOptions::new();
        o.write(true).create(true);
        if flags & libc::O_EXCL != 0 {
            o.create_new(true);
        }
        let made = o.open(self.root.join(&rel)).and_then(|f| f.set_permissions(std::fs::Permissions::from_mode(mode)));
        match made.and_then(|()| self.attr(&rel)) {
            Ok(a) => reply.created(&TTL, &a, 0, 0, 0),
            Err(e) => reply.error(errno(&e)),
        }
    }
}
