//! The wire protocol between coordinator and workers, generated from
//! `proto/mergesweep/v1/*.proto`. The package is versioned; a worker sends
//! [`PROTOCOL_VERSION`] on register and the coordinator refuses any other.

/// Version 1 of the protocol.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod v1 {
    tonic::include_proto!("mergesweep.v1");
}

/// The protocol version of this build.
pub const PROTOCOL_VERSION: u32 = 1;

/// The encoded file descriptor set, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/descriptor.bin"));
