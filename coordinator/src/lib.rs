//! The sweep coordinator, in layers whose imports go one way only:
//!
//! - [`analysis`]: pure statistics over runs (summaries, fronts,
//!   attainment, hypervolume). Depends on nothing else in the crate.
//! - [`sched`]: jobs and their lifecycle: ids, the job state machine,
//!   sweep files, the sled store and the [`Scheduler`] over them. May use
//!   `analysis`; names no protobuf, tonic or output type.
//! - [`rpc`]: the gRPC service, its transport and the client; the only
//!   layer that names protobuf types. May use `sched` and `analysis`.
//! - [`output`]: what people read: status tables, pareto tables, CSV,
//!   JSON and plots, rendered from domain types. May use `sched` and
//!   `analysis`, never `rpc`.
//! - [`web`]: HTTP beside gRPC: `/healthz` and the JSON API, rendered by
//!   `output`. May use `sched`, `analysis` and `output`, never `rpc`;
//!   `rpc::server` mounts it on the gRPC listener.
//! - [`local_sweep`]: `coordinator sweep`, the whole product on one
//!   machine, on top of `rpc` and `sched`.
//!
//! Status and results travel alike: a domain type (a [`sched::snapshot::Snapshot`],
//! a [`sched::runs::SweepData`]) is built from memory, from a store or from
//! the wire, and `output` renders it. The binary (`src/bin/coordinator`)
//! parses flags and calls these layers.

pub mod analysis;
pub mod error;
#[cfg(feature = "fixture")]
pub mod fixture;
#[cfg(any(test, feature = "fuzzing"))]
pub mod fuzzing;
pub mod local_sweep;
pub mod model;
pub mod output;
pub mod query;
pub mod rpc;
pub mod runtime;
pub mod sched;
pub mod store;
pub mod web;

pub use error::CoordError;
pub use sched::scheduler::Scheduler;
