//! The checkpoint budget (`serve --checkpoint-mb-per-s`): a real server
//! given 1 MB/s takes a 3.26 MB upload no faster than the budget allows,
//! and stores all of it; and a worker's heartbeats, on a connection apart
//! from its uploads, are answered while those wait their turns.

use std::time::{Duration, Instant};

use proto::auth::BearerToken;
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use tokio_stream::StreamExt;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use worker::checkpoint::{replay_file_name, FileKind};

use super::util::*;

#[test]
fn an_upload_is_taken_in_at_the_servers_budget_and_stored_whole() {
    let (_tmp_dir, c) = at_one_mb_per_s("intake");
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(c.url.clone()).unwrap().connect().await.unwrap();
        let (worker_id, session) = register(channel.clone(), 1).await;
        let mut w = CoordinatorClient::with_interceptor(channel, session);
        let job = lease(&mut w, &worker_id).await;

        let replay = replay(3_000_000);
        let chunks = checkpoint(&job, replay.clone());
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

#[test]
fn a_workers_heartbeats_are_answered_while_its_uploads_wait_for_the_budget() {
    // At 1 MB/s, a chunk of 4.2 MB books 4.2 s of the budget. A worker
    // with two slots uploads for both its jobs, one of them sending that
    // chunk first: whichever upload's turn comes first, the other's next
    // chunk then waits seconds, and both uploads' unread bytes fill their
    // stream windows (1 MiB each), twice their connection's (1 MiB).
    // The worker's heartbeats go on the other of its two connections
    // (`Channels`) and are answered meanwhile, in 2 ms at most here; on
    // the uploads' own, they waited 3.9 to 4.2 s (a throwaway that made
    // both one connection).
    let (_tmp_dir, c) = at_one_mb_per_s("intake-beats");
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let channels = proto::endpoint::Channels::lazy(&proto::endpoint::endpoint(&c.url, None).unwrap());
        let (worker_id, session) = register(channels.calls.clone(), 2).await;
        let mut calls = CoordinatorClient::with_interceptor(channels.calls, session.clone());
        let bytes = CoordinatorClient::with_interceptor(channels.bytes, session)
            .max_encoding_message_size(proto::MAX_MESSAGE_BYTES);
        let jobs = [lease(&mut calls, &worker_id).await, lease(&mut calls, &worker_id).await];

        let t = Instant::now();
        let mut uploads = Vec::new();
        for (k, job) in jobs.iter().enumerate() {
            let mut chunks = checkpoint(job, replay(3_000_000 * (2 - k)));
            if k == 0 {
                // Its first four chunks sent as one.
                let head: Vec<pb::CheckpointChunk> = chunks.drain(..4).collect();
                let data: Vec<u8> = head.iter().flat_map(|h| h.data.iter().copied()).collect();
                chunks.insert(0, pb::CheckpointChunk { data: data.into(), ..head[0].clone() });
            }
            let mut bytes = bytes.clone();
            uploads.push(tokio::spawn(async move { bytes.upload_checkpoint(tokio_stream::iter(chunks)).await }));
        }

        // A worker's heartbeat period, shortened, until the uploads are in.
        let (mut beats, mut slowest) = (0, Duration::ZERO);
        let mut every = tokio::time::interval(Duration::from_millis(200));
        while uploads.iter().any(|u| !u.is_finished()) {
            every.tick().await;
            let leases =
                jobs.iter().map(|j| pb::LeaseProgress { job: Some(j.clone()), ..Default::default() }).collect();
            let sent = Instant::now();
            let r = calls.heartbeat(pb::HeartbeatRequest { worker_id: worker_id.clone(), leases }).await;
            assert!(r.unwrap().into_inner().revoked.is_empty(), "a lease was revoked");
            slowest = slowest.max(sent.elapsed());
            beats += 1;
        }
        for u in uploads {
            u.await.unwrap().unwrap();
        }
        let took = t.elapsed();
        // All but the last chunk (a state file, 0.1 MB) of the 9.52 MB
        // have had their share, less the 0.1 s of credit an idle budget
        // keeps: 9.32 s at 1 MB/s.
        assert!(took >= Duration::from_millis(9_000), "9.52 MB at 1 MB/s took only {took:?}");
        assert!(beats >= 20, "{beats} heartbeats in {took:?}");
        // Generous: each takes a millisecond or so on loopback.
        assert!(slowest < Duration::from_secs(2), "a heartbeat waited {slowest:?} behind the uploads");
    });
}

/// A worker's client, calling as that worker.
type Worker = CoordinatorClient<InterceptedService<Channel, BearerToken>>;

/// A coordinator that takes checkpoint bytes at 1 MB/s, with
/// `examples/ci.toml` submitted; and the directory it lives in.
fn at_one_mb_per_s(name: &str) -> (tempfile::TempDir, Coordinator) {
    let tmp_dir = tmp(name);
    let c = Coordinator::start(&tmp_dir.path().join("data"), 0, &["--checkpoint-mb-per-s", "1"]);
    let ci = root().join("examples/ci.toml");
    let o = c.cli(&["submit", ci.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    (tmp_dir, c)
}

/// Registers a worker of `slots` over `channel`: its id, and the
/// credentials of its session.
async fn register(channel: Channel, slots: u32) -> (String, BearerToken) {
    let req = pb::RegisterRequest { protocol_version: proto::PROTOCOL_VERSION, hostname: "h".into(), slots };
    let reg = CoordinatorClient::new(channel).register(req).await.unwrap().into_inner();
    (reg.worker_id, BearerToken::default().with_session(&reg.session_key).unwrap())
}

/// Leases a job as `worker`.
async fn lease(w: &mut Worker, worker: &str) -> pb::JobRef {
    let leased = w.lease(pb::LeaseRequest { worker_id: worker.to_owned() }).await.unwrap().into_inner();
    let Some(pb::lease_response::Reply::Job(leased)) = leased.reply else { panic!("no job leased") };
    leased.job.unwrap()
}

/// `n` replay bytes.
fn replay(n: usize) -> Vec<u8> {
    (0..n).map(|i| (i % 251) as u8).collect()
}

/// The chunks of `job`'s checkpoint at step 1000 with `replay` as its
/// replay.
fn checkpoint(job: &pb::JobRef, replay: Vec<u8>) -> Vec<pb::CheckpointChunk> {
    let files = vec![
        (replay_file_name(0, 1000), replay.into()),
        (FileKind::Nets { step: 1000 }.name(), vec![1u8; 160_000].into()),
        (FileKind::State { step: 1000 }.name(), vec![2u8; 100_000].into()),
    ];
    proto::checkpoint_chunks_of(job.clone(), 1000, files)
}
