//! The scheduler's requests and answers, in domain types: what `rpc`
//! converts protobuf messages into and out of.

use worker::JobSpec;

use crate::model::ids::{Attempt, JobId, Millis, SweepId, WorkerId};
use crate::model::jobs::Job;
use crate::sched::live::EpisodeEnd;

/// The answer to a lease request.
#[derive(Debug, Clone, PartialEq)]
pub enum LeaseReply {
    /// A job to run.
    Job {
        /// The job row after leasing.
        job: Box<Job>,
        /// Its spec.
        spec: Box<JobSpec>,
        /// Whether a checkpoint exists to resume from.
        has_checkpoint: bool,
    },
    /// Nothing to do now; leased jobs may come back.
    Wait,
    /// Every job is final.
    Done,
    /// This worker is quarantined ([`crate::sched::quarantine`]).
    Quarantined {
        /// Milliseconds until it ends.
        for_ms: Millis,
        /// Why.
        reason: String,
    },
}

/// One progress report inside a heartbeat.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaseProgress {
    /// The job.
    pub job: JobId,
    /// The reporter's attempt.
    pub attempt: Attempt,
    /// Steps done (training then test).
    pub step: u64,
    /// Steps in all.
    pub total: u64,
    /// Training episodes finished so far.
    pub episodes: u64,
    /// Some of them in order, from episode number `first` (1-based) on.
    pub recent: Vec<EpisodeEnd>,
    /// The number of `recent`'s first episode.
    pub first: u64,
}

/// A heartbeat's answer.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Beat {
    /// The leases the worker must stop: expired, superseded or cancelled.
    pub revoked: Vec<(JobId, Attempt)>,
    /// For each lease renewed, the episodes its live curve holds.
    pub held: Vec<(JobId, u64)>,
}

/// What a submission did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Submitted {
    /// The sweep's id.
    pub sweep: SweepId,
    /// Its jobs.
    pub jobs: usize,
    /// False when the same sweep was stored already.
    pub created: bool,
    /// What it did to a stored sweep of the same name, if it revised one.
    pub revised: Option<Revised>,
    /// Of the runs it stored or added, those another sweep had stored
    /// already: shared, not trained again.
    pub shared: usize,
}

/// What a revision did: its number and its runs' counts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Revised {
    /// Its number (2 for the first revision).
    pub number: u32,
    /// Runs queued: new ones, and dropped ones back in the grid.
    pub added: usize,
    /// Runs of the last revision this one holds too.
    pub kept: usize,
    /// Runs of the last revision this one lacks.
    pub dropped: usize,
}

/// A report's claim to hold a job's lease: checked on every report, so
/// that a superseded attempt changes nothing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LeaseRef {
    /// The reporting worker.
    pub worker: WorkerId,
    /// The job.
    pub job: JobId,
    /// The reporter's attempt.
    pub attempt: Attempt,
}
