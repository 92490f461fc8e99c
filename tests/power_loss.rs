//! Power cuts under load: the store on [`LazyFs`], which drops at a crash
//! every byte that was never fsynced, as a machine that loses power does
//! (the SIGKILL tests cannot show this: the page cache outlives a killed
//! process). Each round serves the store, lets a client lease and complete
//! jobs as fast as it can from several tasks, cuts the power at a seeded
//! random moment (SIGKILL, then the file system's cache dropped), and
//! checks on a fresh mount that the store opens and that every completion
//! the coordinator acknowledged is there. Needs root (a FUSE mount):
//! elsewhere it says so and passes, except under CI=true.

use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use proto::auth::BearerToken;
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use rand::{Rng, SeedableRng};

use crate::lazyfs::LazyFs;
use crate::util::{tmp, under_ci, Coordinator, COORDINATOR};

/// Power cuts (the issue asks for at least 20).
const ROUNDS: usize = 24;
/// Clients leasing and completing at once.
const CLIENTS: usize = 6;
/// 20,000 one-step runs: more than the rounds complete.
const SWEEP: &str = "name = \"power\"\nw_j = [0.0, 0.001, 0.002, 0.003, 0.004, 0.005, 0.006, 0.007, 0.008, 0.009]\n\
                     seeds = 2000\ntrain_steps = 1\ntest_steps = 1\ncheckpoint_every = 1\n";

/// Leases and completes jobs until the coordinator goes away; every job
/// whose completion was acknowledged goes into `acked`.
async fn complete_until_gone(url: String, acked: Arc<Mutex<BTreeSet<String>>>) {
    let Ok(channel) = tonic::transport::Endpoint::from_shared(url).unwrap().connect().await else { return };
    let token = BearerToken::new(None).unwrap();
    let register =
        pb::RegisterRequest { protocol_version: proto::PROTOCOL_VERSION, hostname: "power".into(), slots: 1 };
    let Ok(reg) = CoordinatorClient::with_interceptor(channel.clone(), token.clone()).register(register).await else {
        return;
    };
    let reg = reg.into_inner();
    let mut me = CoordinatorClient::with_interceptor(channel, token.with_session(&reg.session_key).unwrap());
    let metrics = sim_core::RunMetrics { episodes: 1, success_rate: 1.0, ..Default::default() };
    let metrics_json = serde_json::to_string(&metrics).unwrap();
    loop {
        let Ok(r) = me.lease(pb::LeaseRequest { worker_id: reg.worker_id.clone() }).await else { return };
        let Some(pb::lease_response::Reply::Job(job)) = r.into_inner().reply else { return };
        let job = job.job.unwrap();
        let done = pb::CompleteRequest {
            job: Some(job.clone()),
            metrics_json: metrics_json.clone(),
            records_json: "[]".into(),
            traces_json: "[]".into(),
        };
        match me.complete(done).await {
            Ok(_) => {
                acked.lock().unwrap().insert(job.job_id);
            }
            Err(_) => return,
        }
    }
}

/// The runs a stopped store holds as succeeded.
fn succeeded(data: &std::path::Path) -> BTreeSet<String> {
    let o = std::process::Command::new(COORDINATOR).args(["jobs", "--json", "--data"]).arg(data).output().unwrap();
    assert!(o.status.success(), "the store does not open after a power cut: {}", String::from_utf8_lossy(&o.stderr));
    let jobs: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    jobs.as_array()
        .unwrap()
        .iter()
        .filter(|j| j["state"] == "succeeded")
        .map(|j| j["job_id"].as_str().unwrap().to_owned())
        .collect()
}

#[test]
fn every_acknowledged_completion_survives_power_cuts_under_load() {
    let tmp_dir = tmp("power");
    let dir = tmp_dir.path();
    let (backing, mount) = (dir.join("disk"), dir.join("mnt"));
    let data = mount.join("data");
    let acked = Arc::new(Mutex::new(BTreeSet::new()));
    let mut rng = rand::rngs::StdRng::seed_from_u64(42);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut lost_unsynced = 0u64;
    for round in 0..ROUNDS {
        let fs = match LazyFs::mount(&backing, &mount) {
            Ok(fs) => fs,
            Err(e) => {
                assert!(!under_ci(), "CI=true must be able to mount FUSE: {e}");
                eprintln!("skipping the power-loss test: cannot mount FUSE here ({e})");
                return;
            }
        };
        let mut c = Coordinator::start(&data, 0, &["--lease-ttl", "1s"]);
        if round == 0 {
            let file = dir.join("power.toml");
            std::fs::write(&file, SWEEP).unwrap();
            let o = c.cli(&["submit", file.to_str().unwrap()]);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        }
        // Completions from several clients, cut at a random moment.
        let cut = Duration::from_millis(rng.random_range(50..400));
        rt.block_on(async {
            let clients: Vec<_> =
                (0..CLIENTS).map(|_| tokio::spawn(complete_until_gone(c.url.clone(), acked.clone()))).collect();
            tokio::time::sleep(cut).await;
            c.child.kill().unwrap();
            c.child.wait().unwrap();
            for t in clients {
                let _ = t.await;
            }
        });
        lost_unsynced += fs.unsynced_bytes();
        fs.crash();

        // Power back: a fresh mount of what reached the disk.
        let fs = LazyFs::mount(&backing, &mount).unwrap();
        let stored = succeeded(&data);
        let acked = acked.lock().unwrap();
        let missing: Vec<&String> = acked.difference(&stored).collect();
        assert!(
            missing.is_empty(),
            "round {round}: {} of {} acknowledged completions lost to the power cut: {missing:?}",
            missing.len(),
            acked.len()
        );
        drop(fs);
    }
    let acked = acked.lock().unwrap().len();
    assert!(acked > ROUNDS * 10, "too few completions to test anything: {acked}");
    assert!(lost_unsynced > 0, "no cut ever fell on unsynced bytes: the test tests nothing");
    eprintln!("{ROUNDS} power cuts, {acked} acknowledged completions kept, {lost_unsynced} unsynced bytes dropped");
}
