//! Checkpoints on the wire, both ways: a checkpoint's files cut into
//! [`CHUNK_BYTES`] stream messages ([`checkpoint_chunks`]), and those
//! messages put back together with a size limit ([`ChunkAssembler`]).

use prost::bytes::Bytes;

use crate::v1;

/// Size of the data pieces a checkpoint is streamed in, both ways.
pub const CHUNK_BYTES: usize = 1 << 20;

/// The most chunks a stream of at most `limit` bytes may take: one per
/// 4 KiB of the limit, plus 1,024 (each file's last, short chunk). A
/// sender cuts its files into [`CHUNK_BYTES`] chunks, so this never binds
/// it; 263,168 for [`MAX_CHECKPOINT_BYTES`].
pub fn most_chunks(limit: usize) -> usize {
    limit / (4 << 10) + 1024
}

/// Largest checkpoint either side accepts in one stream: the coordinator on
/// upload, a worker on download (so whatever was stored comes back).
pub const MAX_CHECKPOINT_BYTES: usize = 1 << 30;

/// The chunk stream of a checkpoint: every file in order, cut into
/// [`CHUNK_BYTES`] pieces (an empty file is one empty piece), the job on the
/// first chunk only and `last` on the final one.
pub fn checkpoint_chunks(job: v1::JobRef, step: u64, files: &[(String, Vec<u8>)]) -> Vec<v1::CheckpointChunk> {
    let shared = files.iter().map(|(name, data)| (name.clone(), Bytes::copy_from_slice(data))).collect();
    checkpoint_chunks_of(job, step, shared)
}

/// [`checkpoint_chunks`] of files already owned: the chunks are slices of
/// them, never copies.
pub fn checkpoint_chunks_of(job: v1::JobRef, step: u64, files: Vec<(String, Bytes)>) -> Vec<v1::CheckpointChunk> {
    let mut chunks = Vec::new();
    let n = files.len();
    for (i, (name, data)) in files.into_iter().enumerate() {
        let pieces = data.len().div_ceil(CHUNK_BYTES).max(1);
        for k in 0..pieces {
            let piece = data.slice((k * CHUNK_BYTES).min(data.len())..((k + 1) * CHUNK_BYTES).min(data.len()));
            chunks.push(v1::CheckpointChunk {
                job: chunks.is_empty().then(|| job.clone()),
                step,
                file: name.clone(),
                data: piece,
                last: i + 1 == n && k + 1 == pieces,
            });
        }
    }
    chunks
}

/// Why a chunk stream does not make a checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ChunkError {
    /// More bytes than the receiver accepts.
    #[error("checkpoint larger than {limit} bytes")]
    TooLarge {
        /// The receiver's limit.
        limit: usize,
    },
    /// More chunks than a stream of this size may take ([`most_chunks`]).
    #[error("checkpoint stream of more than {most} chunks")]
    TooManyChunks {
        /// The most it may take.
        most: usize,
    },
    /// A chunk names no file.
    #[error("`file` is required")]
    NoFileName,
    /// A chunk came after the one marked `last`.
    #[error("checkpoint stream goes on after its `last` chunk")]
    AfterLast,
    /// The stream held no chunk at all.
    #[error("empty checkpoint upload")]
    Empty,
    /// The stream ended before a chunk marked `last`: cut short.
    #[error("checkpoint upload ended without `last`")]
    Incomplete,
}

/// A checkpoint put back together.
#[derive(Debug, Clone, PartialEq)]
pub struct Assembled {
    /// The job, from the first chunk.
    pub job: Option<v1::JobRef>,
    /// The training step, from the first chunk.
    pub step: u64,
    /// `(file name, bytes)` in stream order.
    pub files: Vec<(String, Vec<u8>)>,
}

/// Puts a chunk stream back together, refusing it as soon as it passes
/// `limit` bytes (before the bytes are kept). Pushing keeps each chunk's
/// bytes as they were received; only [`ChunkAssembler::finish`] copies
/// them, once, into files of their exact size, so that it can run off the
/// async threads that received them.
#[derive(Debug)]
pub struct ChunkAssembler {
    limit: usize,
    total: usize,
    chunks: usize,
    first: Option<(Option<v1::JobRef>, u64)>,
    files: Vec<(String, Vec<Bytes>)>,
    last: bool,
}

impl ChunkAssembler {
    /// An assembler that accepts at most `limit` data bytes.
    pub fn new(limit: usize) -> Self {
        Self { limit, total: 0, chunks: 0, first: None, files: Vec::new(), last: false }
    }

    /// Adds one chunk; returns whether it was the last.
    pub fn push(&mut self, chunk: v1::CheckpointChunk) -> Result<bool, ChunkError> {
        let last = self.check(&chunk)?;
        match self.files.last_mut() {
            Some((name, pieces)) if *name == chunk.file => pieces.push(chunk.data),
            _ => self.files.push((chunk.file, vec![chunk.data])),
        }
        Ok(last)
    }

    /// Checks one chunk against the stream so far, as [`Self::push`] does,
    /// but keeps none of its bytes: for a receiver that stores each chunk
    /// as it arrives. Returns whether it was the last.
    pub fn check(&mut self, chunk: &v1::CheckpointChunk) -> Result<bool, ChunkError> {
        if self.last {
            return Err(ChunkError::AfterLast);
        }
        if chunk.file.is_empty() {
            return Err(ChunkError::NoFileName);
        }
        // A stream of empty or tiny chunks would grow the kept pieces and
        // names without bound while its data stays under the limit.
        self.chunks += 1;
        let most = most_chunks(self.limit);
        if self.chunks > most {
            return Err(ChunkError::TooManyChunks { most });
        }
        self.total = self.total.saturating_add(chunk.data.len());
        if self.total > self.limit {
            return Err(ChunkError::TooLarge { limit: self.limit });
        }
        self.first.get_or_insert_with(|| (chunk.job.clone(), chunk.step));
        self.last = chunk.last;
        Ok(chunk.last)
    }

    /// Whether the chunks so far make a whole stream: at least one, the
    /// last marked so.
    pub fn whole(&self) -> Result<(), ChunkError> {
        self.first.as_ref().ok_or(ChunkError::Empty)?;
        if !self.last {
            return Err(ChunkError::Incomplete);
        }
        Ok(())
    }

    /// The checkpoint, once its `last` chunk has arrived.
    pub fn finish(self) -> Result<Assembled, ChunkError> {
        Ok(self.complete()?.assemble())
    }

    /// The stream, once its `last` chunk has arrived, its bytes not yet
    /// put together.
    pub fn complete(self) -> Result<Complete, ChunkError> {
        self.whole()?;
        let (job, step) = self.first.ok_or(ChunkError::Empty)?;
        Ok(Complete { job, step, files: self.files })
    }
}

/// A whole chunk stream ([`ChunkAssembler::complete`]).
#[derive(Debug)]
pub struct Complete {
    job: Option<v1::JobRef>,
    step: u64,
    files: Vec<(String, Vec<Bytes>)>,
}

impl Complete {
    /// The job, from the first chunk.
    pub fn job(&self) -> Option<&v1::JobRef> {
        self.job.as_ref()
    }

    /// Copies the bytes into files of their exact size.
    pub fn assemble(self) -> Assembled {
        let files = self
            .files
            .into_iter()
            .map(|(name, pieces)| {
                let mut bytes = Vec::with_capacity(pieces.iter().map(Bytes::len).sum());
                pieces.iter().for_each(|p| bytes.extend_from_slice(p));
                (name, bytes)
            })
            .collect();
        Assembled { job: self.job, step: self.step, files }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job() -> v1::JobRef {
        v1::JobRef { worker_id: "w".into(), job_id: "j".into(), attempt: 2 }
    }

    #[test]
    fn checkpoints_are_cut_into_pieces_with_the_job_first_and_last_marked() {
        let files = vec![("a".to_owned(), vec![7u8; CHUNK_BYTES + 3]), ("b".to_owned(), vec![])];
        let c = checkpoint_chunks(job(), 9, &files);
        let shape: Vec<(&str, usize, bool, bool)> =
            c.iter().map(|c| (c.file.as_str(), c.data.len(), c.job.is_some(), c.last)).collect();
        assert_eq!(shape, [("a", CHUNK_BYTES, true, false), ("a", 3, false, false), ("b", 0, false, true)]);
        assert!(c.iter().all(|c| c.step == 9) && c[0].job == Some(job()));
        let owned = files.into_iter().map(|(n, d)| (n, Bytes::from(d))).collect();
        assert_eq!(checkpoint_chunks_of(job(), 9, owned), c, "owned files cut alike");
    }

    #[test]
    fn chunks_reassemble_into_the_files_they_were_cut_from() {
        let files =
            vec![("a".to_owned(), (0..=255u8).cycle().take(2 * CHUNK_BYTES + 5).collect()), ("b".to_owned(), vec![])];
        let mut asm = ChunkAssembler::new(usize::MAX);
        let chunks = checkpoint_chunks(job(), 4, &files);
        let n = chunks.len();
        for (i, c) in chunks.into_iter().enumerate() {
            assert_eq!(asm.push(c).unwrap(), i + 1 == n);
        }
        assert_eq!(asm.finish().unwrap(), Assembled { job: Some(job()), step: 4, files });
    }

    #[test]
    fn streams_that_are_too_big_cut_short_empty_or_unnamed_are_refused() {
        let mut chunks = checkpoint_chunks(job(), 1, &[("a".to_owned(), vec![1; 10])]);
        assert_eq!(chunks[0].data, Bytes::from(vec![1; 10]));
        let mut small = ChunkAssembler::new(9);
        assert_eq!(small.push(chunks[0].clone()), Err(ChunkError::TooLarge { limit: 9 }));
        assert_eq!(ChunkAssembler::new(100).finish(), Err(ChunkError::Empty));
        let mut cut = ChunkAssembler::new(100);
        chunks[0].last = false;
        cut.push(chunks[0].clone()).unwrap();
        assert_eq!(cut.finish(), Err(ChunkError::Incomplete));
        let mut after = ChunkAssembler::new(100);
        chunks[0].last = true;
        after.push(chunks[0].clone()).unwrap();
        assert_eq!(after.push(chunks[0].clone()), Err(ChunkError::AfterLast));
        chunks[0].file.clear();
        assert_eq!(ChunkAssembler::new(100).push(chunks[0].clone()), Err(ChunkError::NoFileName));
    }

    #[test]
    fn a_stream_of_empty_chunks_is_cut_off_at_its_chunk_count() {
        assert_eq!(most_chunks(MAX_CHECKPOINT_BYTES), 263_168);
        let limit = 40 << 10;
        let most = most_chunks(limit);
        assert_eq!(most, 1034);
        let mut asm = ChunkAssembler::new(limit);
        let empty = |i: usize| v1::CheckpointChunk { file: format!("f{}", i % 2), ..Default::default() };
        for i in 0..most {
            assert_eq!(asm.push(empty(i)), Ok(false));
        }
        assert_eq!(asm.push(empty(most)), Err(ChunkError::TooManyChunks { most }));
        // A file cut the sender's way never comes near it.
        let files = vec![("a".to_owned(), vec![5u8; 3 * CHUNK_BYTES])];
        let mut big = ChunkAssembler::new(MAX_CHECKPOINT_BYTES);
        assert!(checkpoint_chunks(job(), 1, &files).into_iter().all(|c| big.push(c).is_ok()));
    }
}
