//! Worker identity: a worker id is public (status shows it), so the session
//! key that register returns is what lets a client act as the worker. A
//! client with the bearer token and a leased job's worker id, read from
//! status, can neither report for that worker nor renew or steal its
//! lease; the worker itself, with its key, goes on.

use proto::auth::BearerToken;
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use tonic::transport::Channel;
use tonic::Code;

use super::util::*;

type Client = proto::auth::Client<Channel>;

fn client(channel: &Channel, creds: BearerToken) -> Client {
    CoordinatorClient::with_interceptor(channel.clone(), creds)
}

/// Every call a worker makes, as `worker` holding `job`; the codes they got.
async fn act_as(c: &Client, worker: &str, job: &pb::JobRef) -> Vec<(&'static str, Code)> {
    let code = |r: Result<(), tonic::Status>| r.err().map_or(Code::Ok, |s| s.code());
    let worker = worker.to_owned();
    let (mut a, mut b, mut d, mut e, mut f, mut g, mut h) =
        (c.clone(), c.clone(), c.clone(), c.clone(), c.clone(), c.clone(), c.clone());
    let progress = pb::LeaseProgress { job: Some(job.clone()), step: 1, total: 2, ..Default::default() };
    let metrics = serde_json::to_string(&sim_core::RunMetrics::default()).unwrap();
    let complete = pb::CompleteRequest {
        job: Some(job.clone()),
        metrics_json: metrics,
        records_json: "[]".into(),
        traces_json: "[]".into(),
    };
    let chunk = pb::CheckpointChunk {
        job: Some(job.clone()),
        step: 1,
        file: "state-1.json".into(),
        data: Default::default(),
        last: true,
    };
    vec![
        (
            "heartbeat",
            code(
                a.heartbeat(pb::HeartbeatRequest { worker_id: worker.clone(), leases: vec![progress] })
                    .await
                    .map(|_| ()),
            ),
        ),
        ("lease", code(b.lease(pb::LeaseRequest { worker_id: worker }).await.map(|_| ()))),
        ("complete", code(d.complete(complete).await.map(|_| ()))),
        (
            "fail",
            code(
                e.fail(pb::FailRequest { job: Some(job.clone()), reason: "x".into(), ..Default::default() })
                    .await
                    .map(|_| ()),
            ),
        ),
        ("download", code(f.download_checkpoint(job.clone()).await.map(|_| ()))),
        ("upload", code(g.upload_checkpoint(tokio_stream::iter([chunk])).await.map(|_| ()))),
        ("release", code(h.release(job.clone()).await.map(|_| ()))),
    ]
}

#[test]
fn a_client_with_the_token_and_a_worker_id_from_status_cannot_act_as_that_worker() {
    let tmp_dir = tmp("sessions");
    let dir = tmp_dir.path();
    std::fs::write(dir.join("token"), "s3cret\n").unwrap();
    let token_args = ["--token-file", dir.join("token").to_str().unwrap()].map(str::to_owned);
    let c = Coordinator::start(&dir.join("data"), 0, &[&token_args[0], &token_args[1]]);
    let ci = root().join("examples/ci.toml");
    let o = c.cli(&["submit", ci.to_str().unwrap(), &token_args[0], &token_args[1]]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(c.url.clone()).unwrap().connect().await.unwrap();
        let token = BearerToken::new(Some("s3cret")).unwrap();
        let reg = client(&channel, token.clone())
            .register(pb::RegisterRequest { protocol_version: proto::PROTOCOL_VERSION, hostname: "h".into(), slots: 1 })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(reg.session_key.len(), 32, "128 bits in hex");
        let mut real = client(&channel, token.with_session(&reg.session_key).unwrap());
        let leased = real.lease(pb::LeaseRequest { worker_id: reg.worker_id.clone() }).await.unwrap().into_inner();
        let Some(pb::lease_response::Reply::Job(leased)) = leased.reply else { panic!("no job leased") };
        let job = leased.job.unwrap();

        // The attacker reads the holder's id off status, as anyone with
        // the token can.
        let status = c.cli(&["status", "--json", &token_args[0], &token_args[1]]);
        let status: serde_json::Value = serde_json::from_slice(&status.stdout).unwrap();
        let held =
            job_field(&status, "worker_id").into_iter().find(|w| w != "").expect("a leased job shows its worker");
        assert_eq!(held, reg.worker_id.as_str());

        for (creds, what) in [
            (token.clone(), "no session key"),
            (token.with_session("0123456789abcdef0123456789abcdef").unwrap(), "a guessed key"),
        ] {
            for (call, code) in act_as(&client(&channel, creds), &reg.worker_id, &job).await {
                assert_eq!(code, Code::Unauthenticated, "{call} with {what}");
            }
        }
        // Another registered worker's own key is no key for this worker.
        let other = client(&channel, token.clone())
            .register(pb::RegisterRequest { protocol_version: proto::PROTOCOL_VERSION, hostname: "o".into(), slots: 1 })
            .await
            .unwrap()
            .into_inner();
        let other = client(&channel, token.with_session(&other.session_key).unwrap());
        for (call, code) in act_as(&other, &reg.worker_id, &job).await {
            assert_eq!(code, Code::Unauthenticated, "{call} with another worker's key");
        }

        // Nothing of it landed: the job is still leased to the real worker,
        // at the same attempt, with no result; the worker goes on.
        let status = c.cli(&["status", "--json", &token_args[0], &token_args[1]]);
        let status: serde_json::Value = serde_json::from_slice(&status.stdout).unwrap();
        let row =
            status["jobs"].as_array().unwrap().iter().find(|j| j["job_id"] == job.job_id.as_str()).unwrap().clone();
        assert_eq!(
            (row["state"].as_str(), row["attempt"].as_u64()),
            (Some("leased"), Some(u64::from(job.attempt))),
            "{row}"
        );
        let beat = real.heartbeat(pb::HeartbeatRequest { worker_id: reg.worker_id.clone(), leases: vec![] }).await;
        assert!(beat.is_ok(), "{beat:?}");
        real.release(job.clone()).await.unwrap();
    });
    let status = c.cli(&["status", "--json", &token_args[0], &token_args[1]]);
    let status: serde_json::Value = serde_json::from_slice(&status.stdout).unwrap();
    assert_eq!(status["counts"]["succeeded"].as_u64().unwrap_or(0), 0, "{status}");
    assert_eq!(status["counts"]["queued"], 4, "released, not completed or failed: {status}");
}
