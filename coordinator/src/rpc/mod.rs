//! The gRPC layer, the only one that names protobuf types: conversions
//! ([`convert`]), the service and its transport (`service`,
//! [`server::run`], the connections of [`incoming`] and their [`tls`]), the threads checkpoint bytes move on (`bulk_pool`),
//! and the client side of the user subcommands
//! ([`client`]).

mod bulk_pool;
pub mod client;
pub mod convert;
pub mod incoming;
pub mod server;
mod service;
pub mod tls;
