//! Small disks for the tests that fill one: a tmpfs of a given size,
//! filled to a chosen number of free bytes and freed again. Mounting
//! needs root: elsewhere [`Tmpfs::mount`] says so and the caller skips,
//! except under CI=true, which must be able to.

use std::process::Command;

use crate::util::under_ci;

/// A tmpfs of `size` mounted on `at`, unmounted when dropped.
pub struct Tmpfs(std::path::PathBuf);

impl Tmpfs {
    pub fn mount(at: &std::path::Path, size: &str) -> Option<Self> {
        std::fs::create_dir_all(at).unwrap();
        let o = Command::new("mount").args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"]).arg(at).output();
        match o {
            Ok(o) if o.status.success() => Some(Self(at.to_owned())),
            other => {
                let why =
                    other.map_or_else(|e| e.to_string(), |o| String::from_utf8_lossy(&o.stderr).trim().to_owned());
                assert!(!under_ci(), "CI=true must be able to mount a tmpfs: {why}");
                eprintln!("skipping a full-disk case: cannot mount a tmpfs here ({why})");
                None
            }
        }
    }

    /// Fills it: a file that grows until the disk says no more.
    pub fn fill(&self) {
        self.fill_leaving("filler", 0);
    }

    /// Fills it with file `name` until at most `leave` bytes are free.
    pub fn fill_leaving(&self, name: &str, leave: u64) {
        use std::io::Write;
        let mut f = std::fs::File::create(self.0.join(name)).unwrap();
        let block = vec![0u8; 64 * 1024];
        while self.free() > leave {
            match f.write(&block) {
                Ok(0) => break,
                Ok(_) => {}
                Err(e) => {
                    assert_eq!(e.raw_os_error(), Some(libc::ENOSPC), "{e}");
                    break;
                }
            }
        }
        let _ = f.sync_all();
    }
}

impl Tmpfs {
    /// Bytes free on it.
    pub fn free(&self) -> u64 {
        let c = std::ffi::CString::new(self.0.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: statvfs fills the struct we own from a valid C path.
        let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
        assert_eq!(unsafe { libc::statvfs(c.as_ptr(), &mut st) }, 0);
        st.f_bavail * st.f_frsize
    }

    /// Removes file `name` from it.
    pub fn remove(&self, name: &str) {
        std::fs::remove_file(self.0.join(name)).unwrap();
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}
