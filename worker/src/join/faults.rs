//! Whose fault a failed job is, as the worker reports it
//! ([`pb::Fault`]): the job's (its spec cannot run, it diverged, its
//! checkpoint is not one this worker reads), this worker's own (a local
//! I/O error such as a full disk, a training thread that died) or the
//! coordinator's (it refused or lost what the job needed). Only the job's
//! count toward its retries; after a fault of its own the worker waits
//! ([`Backoff`]) before it leases again, so a bad disk does not spend a
//! sweep's work in seconds. Reasons name files relative to the work
//! directory ([`relative`]): they are shown in status, the dashboard and
//! the event log, where a worker's absolute paths have no business.

use std::path::Path;
use std::time::Duration;

use proto::v1 as pb;

use crate::checkpoint::CheckpointError;
use crate::runner::JobError;

/// The first wait after a fault of the worker's own (our choice).
pub const FIRST_BACKOFF: Duration = Duration::from_secs(1);
/// The longest (our choice).
pub const MAX_BACKOFF: Duration = Duration::from_secs(60);

/// Whose fault a job's own error is.
pub fn of_job_error(e: &JobError) -> pb::Fault {
    match e {
        JobError::Checkpoint(CheckpointError::Io { .. }) => pb::Fault::Worker,
        JobError::Spec(_) | JobError::Diverged { .. } | JobError::Checkpoint(_) | JobError::Mismatch { .. } => {
            pb::Fault::Job
        }
        // Not a failure: the job was stopped and is given back.
        JobError::Stopped { .. } => pb::Fault::Worker,
    }
}

/// Whose fault an error around a job is (preparing its directory, fetching
/// its checkpoint, its training thread): the coordinator's when it answered
/// with an error, else this worker's own when a local I/O error is in the
/// chain; the coordinator's otherwise (what it sent could not be used).
pub fn of_local_error(e: &anyhow::Error) -> pb::Fault {
    if e.chain().any(|c| c.downcast_ref::<tonic::Status>().is_some()) {
        pb::Fault::Coordinator
    } else if e.chain().any(|c| c.downcast_ref::<std::io::Error>().is_some() || c.is::<LocalFault>()) {
        pb::Fault::Worker
    } else {
        pb::Fault::Coordinator
    }
}

/// A marker for errors that are this worker's own though no
/// `std::io::Error` is in their chain (a training thread that panicked).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct LocalFault(pub String);

/// `reason` with every path inside `work_dir` named relative to it.
pub fn relative(reason: &str, work_dir: &Path) -> String {
    let mut out = reason.to_owned();
    let mut prefixes = vec![work_dir.to_path_buf()];
    if let Ok(abs) = std::fs::canonicalize(work_dir) {
        prefixes.push(abs);
    }
    if let Ok(abs) = std::path::absolute(work_dir) {
        prefixes.push(abs);
    }
    // Longest first, so that a relative prefix does not cut into an
    // absolute one that contains it.
    prefixes.sort_by_key(|p| std::cmp::Reverse(p.as_os_str().len()));
    for p in prefixes {
        let text = p.to_string_lossy();
        let text = text.trim_end_matches('/');
        if !text.is_empty() {
            out = out.replace(&format!("{text}/"), "");
        }
    }
    out
}

/// The waits after faults of the worker's own: doubling from
/// [`FIRST_BACKOFF`] to [`MAX_BACKOFF`], back to none after a job goes well.
#[derive(Debug, Default)]
pub struct Backoff {
    faults: u32,
}

impl Backoff {
    /// Counts a fault; the wait before the next lease.
    pub fn fault(&mut self) -> Duration {
        self.faults = self.faults.saturating_add(1);
        (FIRST_BACKOFF * (1u32 << (self.faults - 1).min(10))).min(MAX_BACKOFF)
    }

    /// A job ended well: no wait next time.
    pub fn reset(&mut self) {
        self.faults = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_inside_the_work_dir_are_named_relative_to_it() {
        let dir = tempfile::tempdir().unwrap();
        let work = dir.path().join("work");
        std::fs::create_dir_all(&work).unwrap();
        let abs = std::fs::canonicalize(&work).unwrap();
        let reason = format!(
            "checkpoint I/O on {}/j-a1/checkpoints/ckpt-00000100/replay.safetensors: No space left on device (os error 28)",
            abs.display()
        );
        let r = relative(&reason, &work);
        assert_eq!(
            r,
            "checkpoint I/O on j-a1/checkpoints/ckpt-00000100/replay.safetensors: No space left on device (os error 28)"
        );
        assert!(!r.contains(&*dir.path().to_string_lossy()));
        // A path outside it is left as it is.
        assert_eq!(relative("reading /etc/hosts", &work), "reading /etc/hosts");
    }

    #[test]
    fn io_errors_are_the_workers_and_the_rest_the_jobs_or_the_coordinators() {
        let io = CheckpointError::Io { path: "x".into(), source: std::io::Error::from_raw_os_error(28) };
        assert_eq!(of_job_error(&JobError::Checkpoint(io)), pb::Fault::Worker);
        let corrupt = CheckpointError::Corrupt { path: "x".into(), reason: "bad".into() };
        assert_eq!(of_job_error(&JobError::Checkpoint(corrupt)), pb::Fault::Job);
        let disk = anyhow::Error::new(std::io::Error::from_raw_os_error(28)).context("creating work/j-a1");
        assert_eq!(of_local_error(&disk), pb::Fault::Worker);
        let refused = anyhow::Error::new(tonic::Status::not_found("no checkpoint")).context("downloading");
        assert_eq!(of_local_error(&refused), pb::Fault::Coordinator);
        assert_eq!(of_local_error(&anyhow::anyhow!("a chunk out of order")), pb::Fault::Coordinator);
        assert_eq!(of_local_error(&anyhow::Error::new(LocalFault("panicked".into()))), pb::Fault::Worker);
    }

    #[test]
    fn the_backoff_doubles_to_its_cap_and_resets() {
        let mut b = Backoff::default();
        assert_eq!((b.fault(), b.fault(), b.fault()), (FIRST_BACKOFF, 2 * FIRST_BACKOFF, 4 * FIRST_BACKOFF));
        for _ in 0..20 {
            b.fault();
        }
        assert_eq!(b.fault(), MAX_BACKOFF);
        b.reset();
        assert_eq!(b.fault(), FIRST_BACKOFF);
    }
}
