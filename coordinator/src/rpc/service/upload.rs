//! A checkpoint upload, stored as it arrives: the stream is checked chunk
//! by chunk ([`proto::ChunkAssembler::check`]), the sender's session and
//! lease on the first chunk, before any byte is kept; then every
//! [`PART_BYTES`] received, or at a file's end, the part goes to the bulk
//! threads, which write it into the checkpoint database
//! ([`Scheduler::stage_part`]). So an upload holds one part in memory, not
//! its whole checkpoint; the head that points at it is committed only
//! after the last chunk, at normal priority, as before.

use bytes::Bytes;
use proto::v1 as pb;
use tokio_stream::StreamExt;
use tonic::{Status, Streaming};

use super::convert::{self, status_of};
use super::{chunk_status, Service};
use crate::sched::scheduler::{Scheduler, Upload};

/// Bytes an upload gathers before they are stored (our choice): one
/// chunk as senders cut them, a hand-off to the bulk thread per 64 pieces,
/// so that 100 uploads at once hold about 100 MB. With 8 MiB parts,
/// uploads that share the intake's budget slowly filled parts they held
/// for half a minute each, and the coordinator's memory grew with the bytes
/// taken in (README, "Load").
pub const PART_BYTES: usize = proto::CHUNK_BYTES;

/// The part being gathered: consecutive chunks of one file.
#[derive(Default)]
struct Part {
    file: String,
    chunks: Vec<Bytes>,
    bytes: usize,
}

impl Service {
    /// Receives `stream`, sent by the holder of `key`, into the store;
    /// returns once its head is committed.
    pub(super) async fn receive(
        &self,
        key: Option<String>,
        stream: Streaming<pb::CheckpointChunk>,
    ) -> Result<(), Status> {
        let mut upload = None;
        let received = self.receive_into(key, stream, &mut upload).await;
        if let (Err(_), Some(up)) = (&received, upload) {
            // Nothing will point at what it stored.
            self.call_bulk(move |s| {
                s.stage_abort(up);
                Ok(())
            })
            .await?;
        }
        received
    }

    /// [`Service::receive`], leaving in `upload` what it staged.
    async fn receive_into(
        &self,
        key: Option<String>,
        mut stream: Streaming<pb::CheckpointChunk>,
        upload: &mut Option<Upload>,
    ) -> Result<(), Status> {
        let mut checks = proto::ChunkAssembler::new(proto::MAX_CHECKPOINT_BYTES);
        let mut part = Part::default();
        while let Some(chunk) = stream.next().await {
            let chunk = chunk?;
            let last = checks.check(&chunk).map_err(chunk_status)?;
            if upload.is_none() {
                let by = convert::lease_ref(chunk.job.clone())?;
                self.as_worker(&key, &by.worker)?;
                self.state.holds(&by).map_err(status_of)?;
                self.headroom()?;
                *upload = Some(self.state.stage_begin(&by, chunk.step));
            }
            // Until the budget has room, the stream is not read on. Taken
            // once the sender is known to hold the lease, so that no one
            // else's stream spends it.
            self.intake.take(chunk.data.len()).await;
            let Some(up) = upload.take() else { return Err(Status::internal("an upload lost its staging")) };
            let up = if part.file != chunk.file && !part.chunks.is_empty() {
                self.store_part(up, std::mem::take(&mut part)).await?
            } else {
                up
            };
            part.bytes += chunk.data.len();
            part.file = chunk.file;
            part.chunks.push(chunk.data);
            *upload = Some(if part.bytes >= PART_BYTES || last {
                self.store_part(up, std::mem::take(&mut part)).await?
            } else {
                up
            });
            if last {
                break;
            }
        }
        checks.whole().map_err(chunk_status)?;
        let Some(up) = upload.take() else { return Err(chunk_status(proto::ChunkError::Empty)) };
        let (by, step) = (up.by().clone(), up.step());
        // Past here the staged files are flushed and pointed at; a failure
        // leaves them for the attempt's discard or `gc`.
        self.call_bulk(move |s| s.stage_finish(up)).await?;
        self.call(move |s: &Scheduler| s.commit_checkpoint(&by, step)).await
    }

    /// Stores `part` of `up` on the bulk threads; if that fails, removes
    /// what `up` stored.
    async fn store_part(&self, mut up: Upload, part: Part) -> Result<Upload, Status> {
        self.call_bulk(move |s| match s.stage_part(&mut up, &part.file, &part.chunks) {
            Ok(()) => Ok(up),
            Err(e) => {
                s.stage_abort(up);
                Err(e)
            }
        })
        .await
    }
}
