//! Small disks for the tests that fill one: a tmpfs of a given size,
//! filled to a chosen number of free bytes and freed again. Mounting
//! needs root: elsewhere [`Tmpfs::mount`] says so and the caller skips,
//! except under CI=true, which must be able to.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use crate::util::{under_ci, wait_until, Coordinator};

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

/// On a coordinator whose disk is full: submits sweep `name` of 2,000
/// runs (written into `dir`), which must be refused, after which `serve`
/// must exit 75, the code a supervisor restarts on. Returns the sweep
/// file, for a test to submit again once there is room.
pub fn a_refused_sweep_makes_serve_exit_75(c: &mut Coordinator, dir: &Path, name: &str) -> PathBuf {
    let file = dir.join(format!("{name}.toml"));
    let runs =
        "w_j = [0.0, 0.001, 0.002, 0.003]\nseeds = 500\ntrain_steps = 10\ntest_steps = 10\ncheckpoint_every = 10\n";
    std::fs::write(&file, format!("name = \"{name}\"\n{runs}")).unwrap();
    let o = c.cli(&["submit", file.to_str().unwrap()]);
    assert!(!o.status.success(), "a sweep stored on a full disk: {}", String::from_utf8_lossy(&o.stdout));
    let why = String::from_utf8_lossy(&o.stderr).trim().to_owned();
    eprintln!("refused on a full disk: {why}");
    let mut code = None;
    wait_until(&format!("serve to exit on its full disk, after {why:?}"), Duration::from_secs(30), || {
        code = c.child.try_wait().unwrap().map(|s| s.code());
        code.is_some()
    });
    assert_eq!(code, Some(Some(75)), "a full disk's exit code, which a supervisor restarts on");
    file
}
