//! The sweep coordinator.
//!
//! - [`table`]: the job state machine, pure, time passed in.
//! - [`store`]: sled, one tree per keyspace.
//! - [`sweep`]: sweep files and their validation.
//! - [`state`]: the table written through to the store; what handlers call.
//! - [`service`]: the tonic adapter; [`server::run`] is the transport.
//! - [`view`]: status tables and JSON.

pub mod ids;
pub mod server;
pub mod service;
pub mod state;
pub mod store;
pub mod sweep;
pub mod table;
pub mod view;
