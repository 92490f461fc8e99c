//! The checkpoint budget (`serve --checkpoint-mb-per-s`): a real server
//! given 1 MB/s takes a 3.26 MB upload no faster than the budget allows,
//! and stores all of it.

use std::time::{Duration, Instant};

use proto::auth::BearerToken;
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use tokio_stream::StreamExt;
use worker::checkpoint::{replay_file_name, FileKind};

use super::util::*;

#[test]
fn an_upload_is_taken_in_at_the_servers_budget_and_stored_whole() {
    let tmp_dir = tmp("intake");
    let c = Coordinator::start(&tmp_dir.path().join("data"), 0, &["--checkpoint-mb-per-s", "1"]);
    let ci = root().join("examples/ci.toml");
    let o = c.cli(&["submit", ci.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(c.url.clone()).unwrap().connect().await.unwrap();
        let reg = CoordinatorClient::new(channel.clone())
            .register(pb::RegisterRequest { protocol_version: proto::PROTOCOL_VERSION, hostname: "h".into(), slots: 1 })
            .await
            .unwrap()
            .into_inner();
        let session = BearerToken::default().with_session(&reg.session_key).unwrap();
        let mut w = CoordinatorClient::with_interceptor(channel, session);
        let leased = w.lease(pb::LeaseRequest { worker_id: reg.worker_id.clone() }).await.unwrap().into_inner();
        let Some(pb::lease_response::Reply::Job(leased)) = leased.reply else { panic!("no job leased") };
        let job = leased.job.unwrap();

        let replay: Vec<u8> = (0..3_000_000u32).map(|i| (i % 251) as u8).collect();
        let files = vec![
            (replay_file_name(0, 1000), replay.clone().into()),
            (FileKind::Nets { step: 1000 }.name(), vec![1u8; 160_000].into()),
            (FileKind::State { step: 1000 }.name(), vec![2u8; 100_000].into()),
        ];
        let chunks = proto::checkpoint_chunks_of(job.clone(), 1000, files);
        let t = Instant::now();
        w.upload_checkpoint(tokio_stream::iter(chunks)).await.unwrap();
        let took = t.elapsed();
        // The last chunk (the state file, 0.1 MB) may start once the
        // 3.16 MB before it have had their share, less the 0.1 s of
        // credit an idle budget keeps: 3.06 s at 1 MB/s.
        assert!(took >= Duration::from_millis(3_000), "3.26 MB at 1 MB/s took only {took:?}");

        let mut down = w.download_checkpoint(job).await.unwrap().into_inner();
        let mut got = Vec::new();
        while let Some(chunk) = down.next().await {
            let chunk = chunk.unwrap();
            if chunk.file.starts_with("replay-") {
                got.extend_from_slice(&chunk.data);
            }
        }
        assert!(got == replay, "the replay came back as {} bytes, not the 3,000,000 sent", got.len());
    });
}
