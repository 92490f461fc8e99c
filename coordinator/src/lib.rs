//! The sweep coordinator, in layers whose imports go one way only. From
//! the bottom:
//!
//! - [`analysis`]: pure statistics over runs (summaries, fronts,
//!   attainment, hypervolume). Depends on nothing else in the crate.
//! - [`model`]: the domain: typed ids, the job state machine and its
//!   attempts, sweep files and revisions, worker session keys. May use
//!   `analysis`.
//! - [`store`]: all state in sled, behind one interface; the only layer
//!   that names sled. May use `model` and `analysis`.
//! - [`error`]: [`CoordError`], why a request was refused, over the
//!   errors of `model` and `store`.
//! - [`query`]: read models (runs with results, one run's history and
//!   files, status snapshots, an adaptive sweep's standing), from the job
//!   table or a stored data directory alike. May use the layers above.
//! - [`sched`]: the [`Scheduler`], the job table in memory written through
//!   to the store, and the requests it answers. May use every layer above;
//!   names no protobuf, tonic or output type.
//! - [`runtime`]: the threads the coordinator creates for background work
//!   and their OS priority; blocking calls off the async threads. May use
//!   `error`.
//! - [`output`]: what people read: status tables, pareto tables, CSV,
//!   JSON, plots and the dashboard's pages, rendered from domain types.
//!   May use `store`, `query`, `sched` and the layers below, never `rpc`
//!   or `web`.
//! - [`web`]: HTTP beside gRPC: `/healthz`, `/metrics`, the JSON API and
//!   the dashboard, rendered by `output`. Never `rpc`: `rpc::server`
//!   mounts it on the gRPC listener and hands it the bearer rule.
//! - [`rpc`]: the gRPC service, its transport and the client; the only
//!   layer that names protobuf types (the `proto` crate).
//! - [`local_sweep`]: `coordinator sweep`, the whole product on one
//!   machine, on top of `rpc`, `web` (the host names its dashboard
//!   answers) and `sched`.
//!
//! `tests/layout.rs` checks these rules: no import cycle between files,
//! each layer importing only those it may, and `proto` named in `rpc`
//! alone.
//!
//! Status and results travel alike: a domain type (a
//! [`query::snapshot::Snapshot`], a [`query::runs::SweepData`]) is built
//! from memory, from a store or from the wire, and `output` renders it. The
//! binary (`src/bin/coordinator`) parses flags and calls these layers.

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
