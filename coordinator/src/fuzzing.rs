//! The fuzz harnesses, one function per target of `fuzz/` (cargo-fuzz):
//! each takes arbitrary bytes, feeds them to the code that reads untrusted
//! input, and panics only where an invariant of that code is broken (a
//! refusal is fine; a crash, a hang or an accepted impossible value is
//! not). The corpus in `fuzz/corpus/<target>/` is replayed through them by
//! `cargo test`, so every input a fuzzer once found stays a regression
//! test. Built for tests and under the `fuzzing` feature only.

use prost::Message;
use proto::v1 as pb;
use worker::JobSpec;

use crate::model::sweep_file::{SweepFile, MAX_RUNS};
use crate::rpc::convert;
use crate::sched::plausible;

/// A harness: arbitrary bytes in, a panic only on a broken invariant.
pub type Harness = fn(&[u8]);

/// The targets, by the name of their corpus directory.
pub const TARGETS: [(&str, Harness); 3] =
    [("sweep_file", sweep_file), ("convert", convert), ("checkpoint", checkpoint)];

/// A sweep file, as `submit` reads it.
pub fn sweep_file(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(sweep) = SweepFile::parse(text).and_then(SweepFile::into_sweep) else { return };
    assert!(!sweep.jobs.is_empty() && sweep.jobs.len() <= MAX_RUNS, "{} runs accepted", sweep.jobs.len());
    for spec in &sweep.jobs {
        // Every accepted job is one a worker can run.
        spec.validate().unwrap_or_else(|e| panic!("accepted a job that workers refuse: {e}"));
    }
    // The id is a function of the content: the same file, the same sweep.
    let again = SweepFile::parse(text).and_then(SweepFile::into_sweep).expect("parses twice alike");
    assert_eq!(again.id, sweep.id);
}

/// Up to `max` length-delimited messages.
fn messages<M: Message + Default>(mut bytes: &[u8], max: usize) -> Vec<M> {
    let mut out = Vec::new();
    while !bytes.is_empty() && out.len() < max {
        match M::decode_length_delimited(&mut bytes) {
            Ok(m) => out.push(m),
            Err(_) => break,
        }
    }
    out
}

/// A checkpoint from a stream of length-delimited chunks, as the service
/// and the worker put one together, within `limit` bytes.
fn assemble(bytes: &[u8], limit: usize) -> Option<proto::Assembled> {
    let mut chunks = proto::ChunkAssembler::new(limit);
    for c in messages::<pb::CheckpointChunk>(bytes, 10_000) {
        if chunks.push(c).ok()? {
            break;
        }
    }
    chunks.finish().ok()
}

/// Every conversion of a message from the wire: the first byte picks the
/// message, the rest is its encoding.
pub fn convert(data: &[u8]) {
    let Some((&tag, bytes)) = data.split_first() else { return };
    match tag % 6 {
        0 => {
            let Ok(m) = pb::CompleteRequest::decode(bytes) else { return };
            if let Ok((by, result)) = convert::job_result(m) {
                assert!(by.attempt.0 >= 1 && !by.worker.0.is_empty() && !by.job.0.is_empty());
                let _ = plausible::check_metrics(&result.metrics, &JobSpec::study(0.0, 1));
            }
        }
        1 => {
            let Ok(m) = pb::HeartbeatRequest::decode(bytes) else { return };
            for l in m.leases {
                let _ = convert::lease_ref(l.job);
            }
        }
        2 => {
            let Ok(m) = pb::StatusResponse::decode(bytes) else { return };
            if let Ok(snap) = convert::status_from_pb(m) {
                // What the client read, it would send the same way.
                let back = convert::status_from_pb(convert::status_to_pb(&snap)).expect("a snapshot round-trips");
                assert_eq!(format!("{back:?}"), format!("{snap:?}"));
            }
        }
        3 => {
            if let Ok(data) = convert::runs_from_pb(messages::<pb::RunResult>(bytes, 1_000)) {
                let back = convert::runs_from_pb(convert::runs_to_pb(&data)).expect("runs round-trip");
                assert_eq!(format!("{back:?}"), format!("{data:?}"));
            }
        }
        4 => {
            if let Some(ckpt) = assemble(bytes, 1 << 20) {
                let total: usize = ckpt.files.iter().map(|(_, b)| b.len()).sum();
                assert!(total <= 1 << 20, "assembled {total} bytes past the limit");
                let _ = worker::checkpoint::check_files(ckpt.step, ckpt.files.iter().map(|(n, _)| n.as_str()));
            }
        }
        _ => {
            let Ok(m) = pb::LeasedJob::decode(bytes) else { return };
            if let Ok(spec) = serde_json::from_str::<JobSpec>(&m.spec_json) {
                let _ = spec.validate();
            }
        }
    }
}

/// A checkpoint as a worker resumes from it: a chunk stream from the
/// coordinator, assembled, installed in a directory and loaded.
pub fn checkpoint(data: &[u8]) {
    let Some(ckpt) = assemble(data, 4 << 20) else { return };
    // A valid spec can still ask for gigabytes (4,096-wide layers, a 10M
    // replay): a real worker grants them, a fuzzer's memory cap does not.
    let state = worker::checkpoint::STATE_FILE;
    let big = ckpt.files.iter().filter(|(n, _)| n.ends_with(state)).any(|(_, b)| {
        serde_json::from_slice::<serde_json::Value>(b).is_ok_and(|v| {
            let d = &v["spec"]["ddpg"];
            let wide = d["hidden"].as_array().is_some_and(|h| h.iter().any(|x| x.as_u64().is_none_or(|x| x > 512)));
            wide || d["replay_capacity"].as_u64().is_some_and(|c| c > 200_000)
        })
    });
    if big {
        return;
    }
    let dir = tempfile::tempdir().expect("a scratch directory");
    if worker::checkpoint::install(dir.path(), ckpt.step, &ckpt.files).is_ok() {
        let _ = worker::checkpoint::load(dir.path());
    }
}

/// Seed inputs for each target, made from real values: the example sweep
/// files, messages as the service sends them, and a real checkpoint of a
/// short run. `(target, name, bytes)`.
pub fn seeds() -> Vec<(&'static str, String, Vec<u8>)> {
    let mut out = Vec::new();
    let examples = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples");
    for name in ["ci", "quick", "paper"] {
        let text = std::fs::read(examples.join(format!("{name}.toml"))).expect("the example sweeps");
        out.push(("sweep_file", format!("{name}.toml"), text));
    }
    out.push(("sweep_file", "ddpg.toml".into(), b"name = \"d\"\nw_j = [0.0]\nseeds = [1, 2]\ntrain_steps = 10\ntest_steps = 5\ncheckpoint_every = 5\n[ddpg]\nhidden = [8, 8]\n".to_vec()));

    let job = pb::JobRef { worker_id: "w-1".into(), job_id: "abc-0000".into(), attempt: 1 };
    let metrics = sim_core::RunMetrics { episodes: 4, collision_rate: 0.25, success_rate: 0.75, ..Default::default() };
    let metrics_json = serde_json::to_string(&metrics).expect("metrics serialise");
    let tagged = |tag: u8, m: &dyn Fn(&mut Vec<u8>)| {
        let mut v = vec![tag];
        m(&mut v);
        v
    };
    let complete = pb::CompleteRequest {
        job: Some(job.clone()),
        metrics_json: metrics_json.clone(),
        records_json: "[]".into(),
        traces_json: "[]".into(),
    };
    out.push(("convert", "complete".into(), tagged(0, &|v| complete.encode(v).expect("encodes"))));
    let beat = pb::HeartbeatRequest {
        worker_id: "w-1".into(),
        leases: vec![pb::LeaseProgress { job: Some(job.clone()), step: 5, total: 9, ..Default::default() }],
    };
    out.push(("convert", "heartbeat".into(), tagged(1, &|v| beat.encode(v).expect("encodes"))));
    let status = pb::StatusResponse {
        sweeps: vec![pb::SweepStatus {
            sweep_id: "abc".into(),
            name: "ci".into(),
            cancelled: false,
            note: String::new(),
            ..Default::default()
        }],
        jobs: vec![pb::JobStatus {
            also_in: vec![],
            job_id: "abc-0000".into(),
            sweep_id: "abc".into(),
            w_j: 0.015,
            seed: 1,
            state: "leased".into(),
            attempt: 1,
            worker_id: "w-1".into(),
            step: 5,
            total: 9,
            detail: String::new(),
            wall_seconds: Some(3.5),
            group: String::new(),
        }],
        workers_alive: 1,
        eta_seconds: 12.5,
        next_page_token: String::new(),
        quarantined: vec![pb::QuarantinedWorker {
            worker_id: "w-2".into(),
            hostname: "node2".into(),
            for_ms: 60_000,
            reason: "3 faults of its own".into(),
        }],
        eta_low_seconds: 6.0,
        eta_high_seconds: 40.0,
    };
    out.push(("convert", "status".into(), tagged(2, &|v| status.encode(v).expect("encodes"))));
    let run = |seed: u64| {
        pb::RunResult {
        sweep_id: "abc".into(),
        sweep_name: "ci".into(),
        grid: vec![0.0, 0.015],
        job_id: format!("abc-{seed:04}"),
        w_j: 0.015,
        seed,
        state: "succeeded".into(),
        metrics_json: metrics_json.clone(),
        records_json: String::new(),
        traces_json: String::new(),
        info_json: r#"{"train_steps":3000,"test_steps":1000,"attempts":1,"worker":"w-1","host":"h","wall_seconds":2.5,"settings":{}}"#.into(),
        adaptive_json: String::new(),
        note: String::new(),
        grid_json: String::new(),
    }
    };
    let runs = [run(1), run(2)];
    out.push((
        "convert",
        "runs".into(),
        tagged(3, &|v| runs.iter().for_each(|r| r.encode_length_delimited(v).expect("encodes"))),
    ));
    let files = vec![
        ("ckpt-000000000010/state.json".to_owned(), b"{}".to_vec()),
        ("ckpt-000000000010/nets.safetensors".to_owned(), vec![0; 64]),
    ];
    let chunks = proto::checkpoint_chunks(job.clone(), 10, &files);
    out.push((
        "convert",
        "chunks".into(),
        tagged(4, &|v| chunks.iter().for_each(|c| c.encode_length_delimited(v).expect("encodes"))),
    ));
    let leased = pb::LeasedJob {
        job: Some(job.clone()),
        spec_json: serde_json::to_string(&JobSpec::study(0.015, 1)).expect("spec serialises"),
        has_checkpoint: false,
    };
    out.push(("convert", "leased".into(), tagged(5, &|v| leased.encode(v).expect("encodes"))));

    out.push(("checkpoint", "short-run".into(), real_checkpoint(&job)));
    let mut nets_only = Vec::new();
    proto::checkpoint_chunks(job.clone(), 10, &files[1..])
        .iter()
        .for_each(|c| c.encode_length_delimited(&mut nets_only).expect("encodes"));
    out.push(("checkpoint", "incomplete".into(), nets_only));
    let mut tiny = Vec::new();
    chunks.iter().for_each(|c| c.encode_length_delimited(&mut tiny).expect("encodes"));
    out.push(("checkpoint", "empty-state".into(), tiny));
    out
}

/// The chunk stream of a real checkpoint: a short run with small nets.
fn real_checkpoint(job: &pb::JobRef) -> Vec<u8> {
    let mut spec = JobSpec::study(0.015, 7);
    (spec.train_steps, spec.test_steps, spec.checkpoint_every) = (120, 10, 100);
    spec.ddpg.hidden = [8, 8];
    spec.ddpg.batch_size = 16;
    spec.ddpg.replay_capacity = 1_000;
    let dir = tempfile::tempdir().expect("a scratch directory");
    let stop = std::sync::atomic::AtomicBool::new(false);
    worker::run_job_until(&spec, Some(dir.path()), false, &mut |_| {}, &stop).expect("the short run trains");
    let (_, state) = worker::checkpoint::load(dir.path()).expect("its checkpoint loads");
    let files = worker::checkpoint::files_since(dir.path(), state.step, 0, state.replay_pushed).expect("its files");
    let mut out = Vec::new();
    for c in proto::checkpoint_chunks(job.clone(), state.step, &files) {
        c.encode_length_delimited(&mut out).expect("encodes");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The seeds pass their targets, and the checkpoint seed is one a
    /// worker resumes from. With `WRITE_FUZZ_SEEDS=1`, also (re)writes them
    /// into `fuzz/corpus/`.
    #[test]
    fn the_seed_inputs_pass_their_targets_and_the_checkpoint_seed_loads() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus");
        for (name, file, bytes) in seeds() {
            let (_, target) = TARGETS.iter().find(|(n, _)| *n == name).expect("a known target");
            target(&bytes);
            if std::env::var_os("WRITE_FUZZ_SEEDS").is_some() {
                std::fs::create_dir_all(root.join(name)).unwrap();
                std::fs::write(root.join(name).join(format!("seed-{file}")), &bytes).unwrap();
            }
        }
        let (_, _, bytes) = seeds().into_iter().find(|(_, f, _)| f == "short-run").unwrap();
        let ckpt = assemble(&bytes, 4 << 20).expect("the seed assembles");
        let dir = tempfile::tempdir().unwrap();
        worker::checkpoint::install(dir.path(), ckpt.step, &ckpt.files).unwrap();
        let (_, state) = worker::checkpoint::load(dir.path()).unwrap();
        assert_eq!((state.step, state.replay_pushed), (120, 120), "the checkpoint at the end of training");
    }

    /// Every committed corpus input, through its target.
    #[test]
    fn the_committed_fuzz_corpus_replays_cleanly() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus");
        for (name, target) in TARGETS {
            let dir = root.join(name);
            let inputs: Vec<_> = std::fs::read_dir(&dir)
                .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
                .flatten()
                .map(|e| e.path())
                .collect();
            assert!(inputs.len() >= 3, "{} holds {} inputs", dir.display(), inputs.len());
            for input in inputs {
                let bytes = std::fs::read(&input).unwrap();
                let run = std::panic::catch_unwind(|| target(&bytes));
                assert!(run.is_ok(), "{name} panicked on {}", input.display());
            }
        }
    }
}
