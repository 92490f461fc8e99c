//! The wire protocol between coordinator and workers, generated from
//! `proto/mergesweep/v1/*.proto`, and what both sides of it share. The
//! package is versioned; a worker sends [`PROTOCOL_VERSION`] on register and
//! the coordinator refuses any other.
//!
//! - [`auth`]: bearer tokens, from their files to the request header.
//! - [`chunks`]: checkpoints cut into stream messages and put back together.
//! - [`cli`]: what both binaries set up the same way (logging).
//! - [`endpoint`]: reaching a coordinator (URL, TLS, which failures to retry).

pub mod auth;
pub mod chunks;
pub mod cli;
pub mod endpoint;

pub use chunks::{
    checkpoint_chunks, checkpoint_chunks_of, Assembled, ChunkAssembler, ChunkError, Complete, CHUNK_BYTES,
    MAX_CHECKPOINT_BYTES,
};

/// Version 1 of the protocol.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod v1 {
    tonic::include_proto!("mergesweep.v1");
}

/// The protocol version of this build. Version 2: workers send the session
/// key that register gave them ([`SESSION_HEADER`]).
pub const PROTOCOL_VERSION: u32 = 2;

/// The metadata key under which a worker sends its session key on every
/// call it makes as that worker.
pub const SESSION_HEADER: &str = "x-mergesweep-session";

/// Most training episodes one heartbeat delivers for one lease (64 KiB):
/// more than finish between two heartbeats at any speed a worker reaches
/// (a 10 s heartbeat at 400 episodes a second). Should more finish (a
/// stall, a coordinator restart), the worker sends the oldest the
/// coordinator lacks, and the next heartbeats catch up.
pub const MAX_EPISODES_PER_BEAT: usize = 4096;

/// The encoded file descriptor set, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/descriptor.bin"));

/// Largest gRPC message, either way, on both sides: checkpoints are
/// streamed in [`CHUNK_BYTES`] pieces and results are a few MiB, so 64 MiB
/// bounds abuse with room.
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
