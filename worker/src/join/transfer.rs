//! A job's checkpoints to and from the coordinator, on the worker's bytes
//! connection: each new checkpoint uploaded as it appears (the newest only,
//! when several wait), and the coordinator's checkpoint downloaded and
//! installed before a job resumes.

use super::*;

/// The newest of `first` and what `rx` holds already. Only the newest
/// checkpoint queued is worth sending: its upload holds every replay row
/// since the last one stored ([`checkpoint::files_since`]), and an older
/// one's nets may be gone from disk. So a coordinator that takes bytes
/// slowly (its checkpoint budget) gets one upload, not a backlog.
fn newest<T>(first: T, rx: &mut mpsc::UnboundedReceiver<T>) -> T {
    let mut newest = first;
    while let Ok(newer) = rx.try_recv() {
        newest = newer;
    }
    newest
}

/// Uploads each checkpoint as it appears: the replay chunks not sent yet,
/// then the nets and state. A refused upload (superseded attempt) stops
/// the job; one the coordinator has no room for is skipped.
pub(super) async fn upload_loop(
    client: Client,
    patience: Patience,
    job: pb::JobRef,
    dir: PathBuf,
    mut rx: mpsc::UnboundedReceiver<(u64, u64)>,
    stop: Arc<AtomicBool>,
) -> Result<(), Status> {
    let mut sent_until = 0u64;
    let mut result = Ok(());
    while let Some(next) = rx.recv().await {
        let (step, pushed) = newest(next, &mut rx);
        let files = match checkpoint::files_since(&dir, step, sent_until, pushed) {
            Ok(f) => f,
            Err(e) => {
                tracing::error!(job = %job.job_id, "reading checkpoint {step}: {e:#}");
                continue;
            }
        };
        let sent =
            retry("upload checkpoint", patience.clone(), || upload(client.clone(), job.clone(), step, files.clone()))
                .await;
        match sent {
            Ok(()) => sent_until = pushed,
            // The coordinator cannot take checkpoint bytes now (its disk is
            // low, say): the job goes on, and the next upload carries every
            // replay row since the last one stored.
            Err(s) if s.code() == Code::ResourceExhausted => {
                tracing::warn!(job = %job.job_id, step, "checkpoint not taken: {}", s.message());
            }
            Err(s) => {
                tracing::warn!(job = %job.job_id, "checkpoint upload refused: {}", s.message());
                stop.store(true, Ordering::Relaxed);
                result = Err(s);
            }
        }
    }
    result
}

async fn upload(mut client: Client, job: pb::JobRef, step: u64, files: Vec<(String, Vec<u8>)>) -> Result<(), Status> {
    let files = files.into_iter().map(|(name, bytes)| (name, bytes.into())).collect();
    let chunks = proto::checkpoint_chunks_of(job, step, files);
    client.upload_checkpoint(tokio_stream::iter(chunks)).await.map(|_| ())
}

pub(super) async fn download(
    client: &Client,
    shutdown: &watch::Receiver<bool>,
    job: &pb::JobRef,
    dir: &Path,
) -> anyhow::Result<()> {
    let mut stream = retry("download checkpoint", Patience::new(shutdown, false), || {
        let (mut c, j) = (client.clone(), job.clone());
        async move { c.download_checkpoint(j).await.map(|r| r.into_inner()) }
    })
    .await
    .context("downloading the checkpoint")?;
    let mut chunks = proto::ChunkAssembler::new(proto::MAX_CHECKPOINT_BYTES);
    while let Some(chunk) = stream.message().await? {
        chunks.push(chunk)?;
    }
    let ckpt = chunks.finish()?;
    let (dir, step) = (dir.to_owned(), ckpt.step);
    tokio::task::spawn_blocking(move || checkpoint::install(&dir, step, &ckpt.files))
        .await
        .context("checkpoint install panicked")?
        .context("installing the coordinator's checkpoint")?;
    tracing::info!(job = %job.job_id, step, "resuming from the coordinator's checkpoint");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_newest_queued_checkpoint_is_sent() {
        let (tx, mut rx) = mpsc::unbounded_channel();
        for k in 2..=4u64 {
            tx.send((k * 1000, k * 900)).unwrap();
        }
        assert_eq!(newest((1000, 900), &mut rx), (4000, 3600));
        // Nothing else queued: the one received is the newest.
        assert_eq!(newest((5000, 4500), &mut rx), (5000, 4500));
        tx.send((6000, 5400)).unwrap();
        assert_eq!(newest((5000, 4500), &mut rx), (6000, 5400));
    }
}
