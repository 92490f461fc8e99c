//! Upgrades of format 1 stores on real sled directories: each earlier
//! layout written as its release wrote it, then opened by this build.

use worker::checkpoint::FileKind;

use super::*;
use crate::model::jobs::{Job, JobState};
use crate::store::checkpoints::StoredCheckpoint;
use crate::store::tests::files;
use crate::store::{once_released, JobResult};

fn job(id: &str) -> Job {
    Job {
        id: JobId(id.into()),
        sweep: crate::model::ids::SweepId("abc".into()),
        state: JobState::Queued,
        attempt: Attempt(1),
        failures: 0,
        max_attempts: 3,
        reasons: vec![],
        progress: (0, 100),
        history: Vec::new(),
    }
}

fn result() -> JobResult {
    let record = EpisodeRecord { end_step: 87, episode_return: -12.5, length: 87, outcome: sim_core::Outcome::Success };
    JobResult {
        metrics: sim_core::RunMetrics { episodes: 3, avg_jerk: 2.5, ..Default::default() },
        records: vec![record],
        traces_json: "[[\"collision\",[]]]".into(),
    }
}

/// Writes in `d` a store of format 1 holding every earlier layout: `json`'s
/// records as JSON, `whole`'s result in `results` alone, `first`'s
/// checkpoint of the first layout, `inline`'s attempt 1 checkpoint with its
/// bytes in the metadata store, and the checkpoint database in
/// `checkpoints/` itself.
fn write_format_1(d: &Path) {
    let s = Store::open(d).unwrap();
    let r = result();
    let stored = enc(&StoredResult { metrics: r.metrics, spark: vec![] });
    s.results.insert("json-0000", stored.clone()).unwrap();
    s.records.insert("json-0000", serde_json::to_vec(&r.records).unwrap()).unwrap();
    s.traces.insert("json-0000", r.traces_json.as_bytes()).unwrap();
    #[derive(serde::Serialize)]
    struct Whole<'a> {
        metrics: sim_core::RunMetrics,
        records: &'a [EpisodeRecord],
        traces_json: &'a str,
    }
    let whole = Whole { metrics: r.metrics, records: &r.records, traces_json: &r.traces_json };
    s.results.insert("whole-0000", serde_json::to_vec(&whole).unwrap()).unwrap();
    for (name, bytes) in &files(20, 7) {
        match FileKind::of(name) {
            Some(FileKind::Replay { .. }) => s.replay.insert(format!("first/{name}"), bytes.as_slice()),
            _ => s.checkpoints.insert(format!("first/{}", name.rsplit('/').next().unwrap()), bytes.as_slice()),
        }
        .unwrap();
    }
    s.checkpoints.insert("first/step", 20u64.to_be_bytes().to_vec()).unwrap();
    for (name, bytes) in &files(30, 8) {
        let tree = if name.starts_with("replay") { &s.replay } else { &s.checkpoints };
        tree.insert(format!("inline/a000001/{name}"), bytes.as_slice()).unwrap();
    }
    s.commit_checkpoint(&job("inline"), CheckpointHead { attempt: Attempt(1), step: 30 }).unwrap();
    s.meta.insert("format", FORMAT_1).unwrap();
    s.flush().unwrap();
    drop(s);
    // The checkpoint database as the release before generations kept it.
    let root = d.join(bulk::DIR);
    // sled's I/O threads may hold the database a moment after the drop.
    let db = std::fs::File::open(root.join("gen-000001/db")).unwrap();
    let start = std::time::Instant::now();
    while db.try_lock().is_err() {
        assert!(start.elapsed() < std::time::Duration::from_secs(10), "the checkpoint database stayed open");
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    drop(db);
    for entry in std::fs::read_dir(root.join("gen-000001")).unwrap().flatten() {
        std::fs::rename(entry.path(), root.join(entry.file_name())).unwrap();
    }
    std::fs::remove_dir(root.join("gen-000001")).unwrap();
    std::fs::remove_file(root.join("CURRENT")).unwrap();
}

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> =
        std::fs::read_dir(dir).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    v.sort();
    v
}

/// What the upgraded store must read: every value as it was written.
fn reads_as_written(s: &Store) {
    for id in ["json-0000", "whole-0000"] {
        assert_eq!(s.result(&JobId(id.into())).unwrap(), Some(result()), "{id}");
    }
    let first = JobId("first".into());
    assert_eq!(s.checkpoint_head(&first).unwrap(), Some(CheckpointHead { attempt: Attempt(0), step: 20 }));
    assert_eq!(s.checkpoint(&first).unwrap(), Some(StoredCheckpoint { step: 20, files: files(20, 7) }));
    let inline = JobId("inline".into());
    assert_eq!(s.checkpoint(&inline).unwrap(), Some(StoredCheckpoint { step: 30, files: files(30, 8) }));
}

#[test]
fn a_format_1_store_is_refused_read_only_and_upgraded_when_opened_for_writing() {
    let d = tempfile::tempdir().unwrap();
    write_format_1(d.path());
    let e = once_released(|| Store::open_existing(d.path())).err().expect("a read-only open refuses format 1");
    assert!(matches!(e, StoreError::Outdated { found: FORMAT_1, .. }), "{e}");
    assert!(e.to_string().contains("coordinator migrate --data"), "{e}");

    let s = once_released(|| Store::open(d.path())).unwrap();
    reads_as_written(&s);
    assert_eq!(s.meta.get("format").unwrap().unwrap().as_ref(), FORMAT.as_bytes());
    assert_eq!(names(&d.path().join(bulk::DIR)), ["CURRENT", "gen-000001"]);
    // Nothing of the old layouts is left: no step, and every file a pointer.
    assert!(s.checkpoints.get("first/step").unwrap().is_none());
    for db in [&s.replay, &s.checkpoints] {
        for kv in db.iter() {
            let (k, v) = kv.unwrap();
            assert!(k.ends_with(b"/head") || Pointer::decode(&v).is_some(), "{}", String::from_utf8_lossy(&k));
        }
    }
    for kv in s.records.iter() {
        assert!(records::is_packed(&kv.unwrap().1));
    }
    // Attempt 0's files are discarded as any attempt's.
    s.discard_checkpoint(&JobId("first".into()), Attempt(0)).unwrap();
    assert_eq!(s.checkpoint_keys(&JobId("first".into())).unwrap(), ["first/head"]);
    drop(s);
    let again = once_released(|| Store::open_existing(d.path())).unwrap();
    assert_eq!(again.result(&JobId("whole-0000".into())).unwrap(), Some(result()));
}

#[test]
fn an_upgrade_cut_short_is_finished_by_the_next_open() {
    let d = tempfile::tempdir().unwrap();
    write_format_1(d.path());
    // A crash between the two renames of the checkpoint database.
    let root = d.path().join(bulk::DIR);
    std::fs::rename(&root, d.path().join("checkpoints.gen0")).unwrap();
    let s = once_released(|| Store::open(d.path())).unwrap();
    reads_as_written(&s);
    assert!(!d.path().join("checkpoints.gen0").exists());
    // Every step again on an upgraded store changes nothing.
    assert_eq!(upgrade(&s, false).unwrap(), Upgraded::default());
    reads_as_written(&s);
}
