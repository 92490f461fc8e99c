//! Read models: what the scheduler and the store answer queries with.
//! Runs with their results ([`runs`]) and their setting groups ([`groups`]), one run's history ([`run_info`]) and
//! files ([`run_files`]), status snapshots ([`snapshot`]) and an adaptive
//! sweep's standing ([`standing`]), each built from the job table or from a
//! store, so that a live coordinator and a stored data directory answer
//! alike.

pub mod curves;
pub mod groups;
pub mod run_files;
pub mod run_info;
pub mod runs;
pub mod snapshot;
pub mod standing;
