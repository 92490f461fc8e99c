//! The gRPC layer, the only one that names protobuf types: conversions
//! ([`convert`]), the service and its transport (`service`,
//! [`server::run`], the connections of [`incoming`], whom they admit
//! (`admission`) and their [`tls`]),
//! checkpoint bytes moving on `sched::bulk_pool`'s threads at the pace of
//! [`intake`], and the client side of the user subcommands ([`client`]).

mod admission;
pub mod client;
mod conn;
pub mod convert;
pub mod incoming;
pub mod intake;
pub mod server;
mod service;
pub mod tls;
