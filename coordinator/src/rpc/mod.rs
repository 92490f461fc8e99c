//! The gRPC layer, the only one that names protobuf types.

pub mod client;
pub mod server;
pub mod service;
