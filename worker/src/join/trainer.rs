//! One leased job's training on an OS thread of its own ([`Trainer`]),
//! reporting its progress into the worker's lease table and its
//! checkpoints to the uploader.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use tokio::sync::mpsc;

use super::{lock, Leases};
use crate::runner::{run_job_with, JobError, Progress, Threads, ThreadsPerJob};
use crate::JobOutput;
use crate::JobSpec;

/// One leased job's training, on a thread of its own: its progress goes
/// to the job's entry in `leases`, its checkpoints to the uploader.
pub(super) struct Trainer {
    pub(super) leases: Leases,
    pub(super) id: String,
    pub(super) dir: PathBuf,
    pub(super) spec: JobSpec,
    pub(super) stop: Arc<AtomicBool>,
}

impl Trainer {
    pub(super) fn spawn(
        self,
        resume: bool,
        threads_per_job: ThreadsPerJob,
        ckpt_tx: mpsc::UnboundedSender<(u64, u64)>,
    ) -> std::io::Result<std::thread::JoinHandle<Result<JobOutput, JobError>>> {
        let Self { leases, id, dir, spec, stop } = self;
        std::thread::Builder::new().name(format!("train-{id}")).spawn(move || {
            let train_steps = spec.train_steps;
            let mut on_progress = |p: Progress| {
                if let (Progress::Train { records, .. }, Some(h)) = (p, lock(&leases).get_mut(&id)) {
                    h.trained(records);
                }
                let done = match p {
                    Progress::Train { step, .. } => Some(step),
                    Progress::Test { step, .. } => Some(train_steps + step),
                    Progress::Checkpointed { step, replay_pushed } => {
                        let _ = ckpt_tx.send((step, replay_pushed));
                        None
                    }
                };
                if let (Some(done), Some(h)) = (done, lock(&leases).get_mut(&id)) {
                    h.progress.0 = done;
                }
            };
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            let share = || cores / lock(&leases).len().max(1);
            let threads = match threads_per_job {
                ThreadsPerJob::Fixed(n) => Threads::fixed(n),
                ThreadsPerJob::Auto => Threads { max: cores, now: Some(&share) },
            };
            run_job_with(&spec, Some(&dir), resume, &mut on_progress, &stop, &threads)
        })
    }
}
