//! The sweep coordinator.

pub mod analysis;
pub mod fixture;
pub mod local_sweep;
pub mod output;
pub mod rpc;
pub mod sched;
