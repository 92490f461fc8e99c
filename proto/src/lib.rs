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

/// Client-side bearer-token authentication, shared by the `coordinator`
/// client subcommands and `worker join`.
pub mod auth {
    use tonic::metadata::{Ascii, MetadataValue};
    use tonic::service::interceptor::InterceptedService;

    /// A coordinator client whose every request carries the token.
    pub type Client<T> = crate::v1::coordinator_client::CoordinatorClient<InterceptedService<T, BearerToken>>;

    /// Adds `authorization: Bearer <token>` to every request (nothing when
    /// there is no token).
    #[derive(Clone, Debug, Default)]
    pub struct BearerToken(Option<MetadataValue<Ascii>>);

    /// The token cannot be sent as an HTTP header value.
    #[derive(Debug)]
    pub struct InvalidToken;

    impl std::fmt::Display for InvalidToken {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("the token is not a valid header value (printable ASCII only)")
        }
    }

    impl std::error::Error for InvalidToken {}

    impl BearerToken {
        /// The interceptor for `token`.
        pub fn new(token: Option<&str>) -> Result<Self, InvalidToken> {
            token.map(|t| format!("Bearer {t}").parse().map_err(|_| InvalidToken)).transpose().map(Self)
        }
    }

    impl tonic::service::Interceptor for BearerToken {
        fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
            if let Some(t) = &self.0 {
                req.metadata_mut().insert("authorization", t.clone());
            }
            Ok(req)
        }
    }
}

/// Size of the data pieces a checkpoint is streamed in, both ways.
pub const CHUNK_BYTES: usize = 1 << 20;

/// The chunk stream of a checkpoint: every file in order, cut into
/// [`CHUNK_BYTES`] pieces (an empty file is one empty piece), the job on the
/// first chunk only and `last` on the final one.
pub fn checkpoint_chunks(job: v1::JobRef, step: u64, files: &[(String, Vec<u8>)]) -> Vec<v1::CheckpointChunk> {
    let mut chunks = Vec::new();
    for (i, (name, data)) in files.iter().enumerate() {
        let pieces: Vec<&[u8]> = if data.is_empty() { vec![&[][..]] } else { data.chunks(CHUNK_BYTES).collect() };
        let last_piece = pieces.len() - 1;
        for (k, piece) in pieces.into_iter().enumerate() {
            chunks.push(v1::CheckpointChunk {
                job: chunks.is_empty().then(|| job.clone()),
                step,
                file: name.clone(),
                data: piece.to_vec(),
                last: i + 1 == files.len() && k == last_piece,
            });
        }
    }
    chunks
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoints_are_cut_into_pieces_with_the_job_first_and_last_marked() {
        let job = v1::JobRef { worker_id: "w".into(), job_id: "j".into(), attempt: 2 };
        let files = vec![("a".to_owned(), vec![7u8; CHUNK_BYTES + 3]), ("b".to_owned(), vec![])];
        let c = checkpoint_chunks(job.clone(), 9, &files);
        let shape: Vec<(&str, usize, bool, bool)> =
            c.iter().map(|c| (c.file.as_str(), c.data.len(), c.job.is_some(), c.last)).collect();
        assert_eq!(shape, [("a", CHUNK_BYTES, true, false), ("a", 3, false, false), ("b", 0, false, true)]);
        assert!(c.iter().all(|c| c.step == 9) && c[0].job == Some(job));
    }
}
