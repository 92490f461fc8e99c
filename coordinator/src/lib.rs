//! The sweep coordinator.
//!
//! - [`table`]: the job state machine, pure, time passed in.
//! - [`store`]: sled, one tree per keyspace.
//! - [`sweep`]: sweep files and their validation.
//! - [`state`]: the table written through to the store; what handlers call.
//! - [`service`]: the tonic adapter; [`server::run`] is the transport.
//! - [`view`]: status tables and JSON.
//! - [`stats`], [`pareto`], [`aggregate`]: the multi-seed Pareto results.

pub mod aggregate;
pub mod client;
pub mod fixture;
pub mod ids;
pub mod local;
pub mod pareto;
pub mod plot;
pub mod report;
pub mod results;
pub mod server;
pub mod service;
pub mod state;
pub mod stats;
pub mod store;
pub mod sweep;
pub mod table;
pub mod view;
