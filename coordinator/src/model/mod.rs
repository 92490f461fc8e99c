//! The domain model: typed ids, the job state machine and its attempts,
//! sweep files and their revisions, and worker session keys. Plain data and
//! the rules over it; no storage, no transport, no clock of its own beyond
//! [`jobs::now_ms`].

pub mod attempts;
pub mod grid;
pub mod ids;
pub mod jobs;
pub mod quoted;
pub mod revision;
pub mod sweep_file;
pub mod worker_keys;
