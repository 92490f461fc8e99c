//! Pause points for the tests (cargo feature `test-hooks`, which only the
//! workspace's tests enable: no product build has them).
//!
//! A test that needs a job in a given state (mid-training when a signal
//! comes, a live curve to read, a kill at a chosen step) holds the job
//! there, instead of racing the machine's training speed: a CPU four
//! times faster, or one shared with other work, then sees the same states.
//!
//! The environment of a process that trains says where to pause:
//! - `MERGESWEEP_PAUSE_DIR`: a directory the test watches;
//! - `MERGESWEEP_PAUSE_AT`: training steps, comma-separated (`3000,6000`),
//!   or `every` for each step a progress report falls on (every
//!   1,000 steps and the last training step).
//!
//! At such a step, after its progress report and before its checkpoint,
//! the trainer writes `<pid>-<n>.paused` into the directory (`step=S
//! w_j=W seed=N episodes=E`) and waits until the test removes that file (a release),
//! until `released` exists in the directory (every pause from then on
//! passes at once), or until the job is asked to stop, which then goes on
//! exactly as it would have without the pause. Pausing only waits: the
//! job's bits are those of an unpaused run.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::OnceLock;
use std::time::Duration;

use crate::JobSpec;

/// The variable naming the directory of pause files.
pub const DIR_VAR: &str = "MERGESWEEP_PAUSE_DIR";
/// The variable naming the steps to pause at.
pub const AT_VAR: &str = "MERGESWEEP_PAUSE_AT";
/// The file whose presence ends every pause.
pub const RELEASED: &str = "released";

/// Where to pause.
#[derive(Debug, Clone, PartialEq, Eq)]
enum At {
    /// At each step a progress report falls on.
    Every,
    /// At these training steps.
    Steps(Vec<u64>),
}

#[derive(Debug)]
struct Pauses {
    dir: PathBuf,
    at: At,
}

/// The pauses the environment asks for, read once per process. A
/// malformed value is a broken test, so it panics with the variable named.
fn configured() -> Option<&'static Pauses> {
    static PAUSES: OnceLock<Option<Pauses>> = OnceLock::new();
    PAUSES
        .get_or_init(|| {
            let dir = std::env::var_os(DIR_VAR)?;
            let at = std::env::var(AT_VAR).unwrap_or_default();
            let at = parse(&at).unwrap_or_else(|e| panic!("{AT_VAR}={at:?}: {e}"));
            Some(Pauses { dir: PathBuf::from(dir), at })
        })
        .as_ref()
}

fn parse(text: &str) -> Result<At, String> {
    if text.trim() == "every" {
        return Ok(At::Every);
    }
    let steps: Result<Vec<u64>, _> = text.split(',').map(|s| s.trim().parse::<u64>()).collect();
    match steps {
        Ok(steps) if !steps.is_empty() => Ok(At::Steps(steps)),
        _ => Err("expected `every` or training steps separated by commas".into()),
    }
}

impl At {
    fn holds(&self, step: u64, reported: bool) -> bool {
        match self {
            At::Every => reported,
            At::Steps(steps) => steps.contains(&step),
        }
    }
}

/// Called by the trainer after training step `step` (`reported`: a
/// progress report fell on it), `episodes` training episodes finished;
/// returns once the pause, if any, ends.
pub fn at(step: u64, reported: bool, episodes: usize, spec: &JobSpec, stop: &AtomicBool) {
    if let Some(p) = configured().filter(|p| p.at.holds(step, reported)) {
        hold(&p.dir, (step, episodes), spec, stop);
    }
}

fn hold(dir: &Path, (step, episodes): (u64, usize), spec: &JobSpec, stop: &AtomicBool) {
    static SEQ: AtomicU64 = AtomicU64::new(0);
    if dir.join(RELEASED).exists() {
        return;
    }
    let name = format!("{}-{}.paused", std::process::id(), SEQ.fetch_add(1, Ordering::Relaxed));
    let (path, partial) = (dir.join(&name), dir.join(format!("{name}.partial")));
    // Renamed into place, so that a test never reads half a file.
    let what = format!("step={step} w_j={} seed={} episodes={episodes}\n", spec.w_j, spec.seed);
    if let Err(e) = std::fs::write(&partial, what).and_then(|()| std::fs::rename(&partial, &path)) {
        panic!("{DIR_VAR}: writing {}: {e}", path.display());
    }
    while path.exists() && !dir.join(RELEASED).exists() && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let _ = std::fs::remove_file(&path);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_and_every_parse_and_anything_else_is_refused() {
        assert_eq!(parse("every"), Ok(At::Every));
        assert_eq!(parse("3000, 6000"), Ok(At::Steps(vec![3000, 6000])));
        for bad in ["", "3000,", "soon", "-1"] {
            assert!(parse(bad).is_err(), "{bad:?}");
        }
        assert!(At::Every.holds(1000, true) && !At::Every.holds(1001, false));
        assert!(At::Steps(vec![5]).holds(5, false) && !At::Steps(vec![5]).holds(6, true));
    }

    #[test]
    fn a_pause_holds_until_its_file_is_removed_or_the_job_stops() {
        let dir = tempfile::tempdir().unwrap();
        let spec = JobSpec::study(0.5, 7);
        let stop = AtomicBool::new(false);
        std::thread::scope(|s| {
            let held = s.spawn(|| hold(dir.path(), (3000, 7), &spec, &stop));
            let file = loop {
                let found = std::fs::read_dir(dir.path())
                    .unwrap()
                    .flatten()
                    .map(|e| e.path())
                    .find(|p| p.extension().is_some_and(|e| e == "paused"));
                if let Some(f) = found {
                    break f;
                }
                std::thread::sleep(Duration::from_millis(1));
            };
            assert_eq!(std::fs::read_to_string(&file).unwrap(), "step=3000 w_j=0.5 seed=7 episodes=7\n");
            assert!(!held.is_finished(), "held while the file is there");
            std::fs::remove_file(&file).unwrap();
            held.join().unwrap();
        });
        // A stop ends a pause and leaves no file behind.
        stop.store(true, Ordering::Relaxed);
        hold(dir.path(), (4000, 9), &spec, &stop);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        // Once released, nothing pauses.
        std::fs::write(dir.path().join(RELEASED), "").unwrap();
        stop.store(false, Ordering::Relaxed);
        hold(dir.path(), (5000, 11), &spec, &stop);
    }
}
