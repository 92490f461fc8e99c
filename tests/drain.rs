//! A coordinator's own downtime expires no lease. SIGTERM with an upload
//! in flight: the server drains (it waits for the upload) for longer than
//! the lease time, during which no worker can renew, and the job must
//! still be leased, at the same attempt, with no "lease expired", when it
//! stops; after a restart its worker renews it and goes on.

use std::time::{Duration, Instant};

use proto::auth::BearerToken;
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use serde_json::Value;

use crate::util::{root, signal, tmp, wait_until, Coordinator, COORDINATOR};

const TTL: Duration = Duration::from_secs(1);

fn jobs(data: &std::path::Path) -> Value {
    let o = std::process::Command::new(COORDINATOR).args(["jobs", "--json", "--data"]).arg(data).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

fn events(data: &std::path::Path) -> String {
    let o = std::process::Command::new(COORDINATOR).args(["events", "--data"]).arg(data).output().unwrap();
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn a_shutdown_that_outlasts_the_lease_time_expires_no_lease() {
    let tmp_dir = tmp("drain");
    let dir = tmp_dir.path();
    let data = dir.join("data");
    let mut c = Coordinator::start(&data, 0, &["--lease-ttl", "1s"]);
    let o = c.cli(&["submit", root().join("examples/ci.toml").to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let rt = tokio::runtime::Runtime::new().unwrap();
    let (reg, job) = rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(c.url.clone()).unwrap().connect().await.unwrap();
        let token = BearerToken::new(None).unwrap();
        let reg = CoordinatorClient::with_interceptor(channel.clone(), token.clone())
            .register(pb::RegisterRequest { protocol_version: proto::PROTOCOL_VERSION, hostname: "h".into(), slots: 1 })
            .await
            .unwrap()
            .into_inner();
        let mut me = CoordinatorClient::with_interceptor(channel, token.with_session(&reg.session_key).unwrap());
        let leased = me.lease(pb::LeaseRequest { worker_id: reg.worker_id.clone() }).await.unwrap().into_inner();
        let Some(pb::lease_response::Reply::Job(leased)) = leased.reply else { panic!("no job leased") };
        let job = leased.job.unwrap();

        // An upload that sends a first piece and then holds its stream open.
        let (tx, rx) = tokio::sync::mpsc::channel::<pb::CheckpointChunk>(1);
        let mut uploader = me.clone();
        let upload =
            tokio::spawn(
                async move { uploader.upload_checkpoint(tokio_stream::wrappers::ReceiverStream::new(rx)).await },
            );
        let first = pb::CheckpointChunk {
            job: Some(job.clone()),
            step: 1000,
            file: "ckpt-000000001000/state.json".into(),
            data: vec![b'{'; 16].into(),
            last: false,
        };
        tx.send(first).await.unwrap();
        // Once the client has taken the piece, the stream's headers are on
        // the connection; a heartbeat after them on the same connection
        // answers only once the server has the upload in hand.
        let start = Instant::now();
        while tx.capacity() < tx.max_capacity() {
            assert!(start.elapsed() < Duration::from_secs(30), "the upload never started");
            tokio::task::yield_now().await;
        }
        let progress = pb::LeaseProgress { job: Some(job.clone()), step: 1000, total: 4000, ..Default::default() };
        me.heartbeat(pb::HeartbeatRequest { worker_id: reg.worker_id.clone(), leases: vec![progress] }).await.unwrap();

        // SIGTERM: the server drains, waiting for the upload. This wait is
        // the subject of the test: more than two lease times pass inside
        // the shutdown, with no renewal possible.
        signal(c.child.id() as libc::pid_t, libc::SIGTERM);
        tokio::time::sleep(TTL * 5 / 2).await;
        assert!(c.child.try_wait().unwrap().is_none(), "the drain waits for the upload in flight");
        drop(tx);
        let _ = upload.await;
        (reg, job)
    });
    wait_until("serve to stop", Duration::from_secs(30), || c.child.try_wait().unwrap().is_some());

    // Stopped: the job is still leased at attempt 1, and nothing expired.
    let row = jobs(&data).as_array().unwrap().iter().find(|j| j["job_id"] == job.job_id.as_str()).unwrap().clone();
    assert_eq!((row["state"].as_str(), row["attempt"].as_u64()), (Some("leased"), Some(1)), "{row}");
    let log = events(&data);
    assert!(!log.contains("lease expired"), "{log}");

    // Started again: the worker renews the same lease and goes on.
    let c = Coordinator::start(&data, 0, &["--lease-ttl", "1s"]);
    rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(c.url.clone()).unwrap().connect().await.unwrap();
        let token = BearerToken::new(None).unwrap().with_session(&reg.session_key).unwrap();
        let mut me = CoordinatorClient::with_interceptor(channel, token);
        let progress = pb::LeaseProgress { job: Some(job.clone()), step: 1000, total: 4000, ..Default::default() };
        let beat =
            me.heartbeat(pb::HeartbeatRequest { worker_id: reg.worker_id.clone(), leases: vec![progress] }).await;
        assert!(beat.unwrap().into_inner().revoked.is_empty(), "the lease survived the restart");
        me.release(job.clone()).await.unwrap();
    });
    let status = c.status();
    assert_eq!(status["counts"]["queued"], 4, "{status}");
}
