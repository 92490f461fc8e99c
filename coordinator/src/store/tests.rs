//! The store on real sled directories: results apart from records, both
//! result layouts, and checkpoints staged, committed and discarded, in both
//! checkpoint layouts.

use super::*;
use crate::model::ids::Attempt;
use crate::model::jobs::JobState;
use worker::checkpoint::{self, FileKind};

fn job() -> Job {
    Job {
        id: JobId("abc-0000".into()),
        sweep: SweepId("abc".into()),
        state: JobState::Succeeded { attempt: Attempt(1) },
        attempt: Attempt(1),
        failures: 0,
        max_attempts: 3,
        reasons: vec![],
        progress: (10, 10),
        history: Vec::new(),
    }
}

#[test]
fn results_keep_metrics_apart_from_records_and_read_the_old_layout() {
    let d = tempfile::tempdir().unwrap();
    let s = Store::open(d.path()).unwrap();
    let record =
        worker::EpisodeRecord { end_step: 9, episode_return: -1.5, length: 9, outcome: sim_core::Outcome::Stop };
    let r = JobResult {
        metrics: sim_core::RunMetrics { episodes: 3, avg_jerk: 2.5, ..Default::default() },
        records: vec![record],
        traces_json: "[[\"collision\",[]]]".into(),
    };
    s.put_result(&job(), &Store::encode_result(&r), KeptNets::default()).unwrap();
    assert_eq!(s.result(&job().id).unwrap(), Some(r.clone()));
    assert_eq!(s.metrics(&job().id).unwrap(), Some(r.metrics));
    // The `results` value holds the metrics alone.
    let raw = s.results.get(job().id.0.as_bytes()).unwrap().unwrap();
    assert!(!String::from_utf8_lossy(&raw).contains("records"));
    assert_eq!(s.result(&JobId("abc-0001".into())).unwrap(), None);
    // Records are packed, not JSON (`store_records`).
    let packed = s.records.get(job().id.0.as_bytes()).unwrap().unwrap();
    assert!(packed.starts_with(b"\0rc1") && packed.len() == 4 + 4 + 9 + 2, "{packed:?}");
}

/// A checkpoint's files at `step`, each byte `tag` (the migration tests
/// write them too).
pub(super) fn files(step: u64, tag: u8) -> Vec<(String, Vec<u8>)> {
    vec![
        (checkpoint::replay_file_name(0, 5), vec![tag; 5]),
        (checkpoint::replay_file_name(5, 9), vec![tag; 4]),
        (FileKind::Nets { step }.name(), vec![tag, 1]),
        (FileKind::State { step }.name(), vec![tag, 2]),
    ]
}

#[test]
fn staged_checkpoints_are_read_only_once_committed_and_discarded_by_attempt() {
    let d = tempfile::tempdir().unwrap();
    let s = Store::open(d.path()).unwrap();
    let j = job();
    s.stage_checkpoint(&j.id, Attempt(1), &files(20, 1)).unwrap();
    assert_eq!(s.checkpoint(&j.id).unwrap(), None, "staged, not committed");
    let head = CheckpointHead { attempt: Attempt(1), step: 20 };
    s.commit_checkpoint(&j, head).unwrap();
    assert_eq!(s.checkpoint_head(&j.id).unwrap(), Some(head));
    assert_eq!(s.checkpoint(&j.id).unwrap(), Some(StoredCheckpoint { step: 20, files: files(20, 1) }));

    // A later attempt stages and commits; the old files go.
    s.stage_checkpoint(&j.id, Attempt(2), &files(30, 2)).unwrap();
    s.commit_checkpoint(&j, CheckpointHead { attempt: Attempt(2), step: 30 }).unwrap();
    s.discard_checkpoint(&j.id, Attempt(1)).unwrap();
    assert_eq!(s.checkpoint(&j.id).unwrap(), Some(StoredCheckpoint { step: 30, files: files(30, 2) }));
    assert_eq!(s.replay.len() + s.checkpoints.len(), 2 + 3, "attempt 2's files and its head");
}

#[test]
fn a_store_held_by_another_handle_says_so_and_names_the_remedy() {
    let d = tempfile::tempdir().unwrap();
    let _held = Store::open(d.path()).unwrap();
    let e = Store::open(d.path()).err().expect("sled locks the directory");
    assert!(matches!(e, StoreError::Locked { .. }), "{e}");
    assert!(e.to_string().contains("--coordinator URL"), "{e}");
}

#[test]
fn read_only_opens_find_a_sweep_data_directory_and_never_create_a_store() {
    let d = tempfile::tempdir().unwrap();
    let missing = d.path().join("no-such-dir");
    assert!(matches!(Store::open_existing(&missing), Err(StoreError::Missing { reason: "it does not exist", .. })));
    assert!(!missing.exists(), "nothing was created");
    let empty = d.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    assert!(matches!(Store::open_existing(&empty), Err(StoreError::Missing { reason: "it is empty", .. })));
    assert_eq!(std::fs::read_dir(&empty).unwrap().count(), 0);
    // `coordinator sweep --data D` keeps its store in D/store.
    let data = d.path().join("data");
    drop(Store::open(&data.join("store")).unwrap());
    std::fs::create_dir_all(data.join("plots")).unwrap();
    once_released(|| Store::open_existing(&data)).unwrap();
}

#[test]
fn du_sorts_bytes_by_kind_and_gc_retires_finished_runs_and_removes_orphans() {
    use worker::checkpoint::replay_file_name;
    let d = tempfile::tempdir().unwrap();
    let s = Store::open(d.path()).unwrap();
    let files = |step: u64, n: usize| {
        vec![
            (replay_file_name(0, step), vec![1; n]),
            (FileKind::Nets { step }.name(), vec![2; 10]),
            (FileKind::State { step }.name(), vec![3; 5]),
        ]
    };
    let head = |a: u32, step: u64| CheckpointHead { attempt: Attempt(a), step };
    // A run that finished in a release that kept its checkpoints.
    let mut old = job();
    s.stage_checkpoint(&old.id, Attempt(1), &files(100, 1000)).unwrap();
    s.commit_checkpoint(&old, head(1, 100)).unwrap();
    // A running job with its head at attempt 2, and attempt 1's leftovers.
    let mut open = job();
    open.id = JobId("abc-0001".into());
    open.state = JobState::Queued;
    s.stage_checkpoint(&open.id, Attempt(1), &files(50, 300)).unwrap();
    s.stage_checkpoint(&open.id, Attempt(2), &files(60, 400)).unwrap();
    s.commit_checkpoint(&open, head(2, 60)).unwrap();
    // Files of a job that no longer exists.
    s.stage_checkpoint(&JobId("gone-0000".into()), Attempt(1), &files(10, 50)).unwrap();
    old.state = JobState::Succeeded { attempt: Attempt(1) };
    s.put_jobs([&old]).unwrap();

    let u = s.usage(d.path()).unwrap();
    assert_eq!((u.replay.values, u.checkpoints.values), (1, 3), "attempt 2's chunk; its nets, state and head");
    assert_eq!(u.finished.values, 4, "the finished run's chunk, nets, state and head");
    assert_eq!(u.orphans.values, 6, "attempt 1 of the open job, and the gone job");
    assert!(u.replay.bytes > 400 && u.finished.bytes > 1000 && u.on_disk > 0, "{u:?}");
    let live = (u.checkpoints, u.replay);

    let done = s.collect_garbage().unwrap();
    assert_eq!((done.runs, done.orphans.values), (1, 6));
    let u = s.usage(d.path()).unwrap();
    assert_eq!((u.finished, u.orphans), (Amount::default(), Amount::default()), "{u:?}");
    assert_eq!((u.checkpoints, u.replay), live, "what open runs resume from is untouched");
    assert_eq!(u.final_nets.values, 1);
    assert_eq!(s.final_nets(&old.id).unwrap(), Some((100, vec![2; 10])));
    assert_eq!(s.checkpoint(&open.id).unwrap().unwrap().files, files(60, 400));
    assert_eq!(s.collect_garbage().unwrap(), Collected::default(), "a second collection finds nothing");
}

#[test]
fn checkpoint_bytes_live_in_their_own_database_and_leave_it_after_their_pointers() {
    use worker::checkpoint::replay_file_name;
    let d = tempfile::tempdir().unwrap();
    let big = vec![7u8; 300_000];
    let files = vec![
        (replay_file_name(0, 10), big.clone()),
        (FileKind::Nets { step: 10 }.name(), vec![2; 10]),
        (FileKind::State { step: 10 }.name(), vec![3; 5]),
    ];
    let mut j = job();
    j.state = JobState::Queued;
    {
        let s = Store::open(d.path()).unwrap();
        s.stage_checkpoint(&j.id, Attempt(1), &files).unwrap();
        s.commit_checkpoint(&j, CheckpointHead { attempt: Attempt(1), step: 10 }).unwrap();
        s.flush().unwrap();
        assert_eq!(s.checkpoint(&j.id).unwrap().unwrap().files, files);
        // The metadata store holds pointers only.
        for kv in s.replay.iter().chain(s.checkpoints.iter()) {
            let (_, v) = kv.unwrap();
            assert!(v.len() < 64, "a pointer, not {} bytes", v.len());
        }
        assert_eq!(s.bulk().unwrap().files().unwrap().len(), 3);
        // Attempt 2's head replaces attempt 1's, and a crash comes after
        // the old pointers' removal, before their bytes'.
        s.stage_checkpoint(&j.id, Attempt(2), &files).unwrap();
        s.commit_checkpoint(&j, CheckpointHead { attempt: Attempt(2), step: 10 }).unwrap();
        s.discard_checkpoint(&j.id, Attempt(1)).unwrap();
        std::mem::forget(s.pending.lock().unwrap().drain(..).collect::<Vec<_>>());
        s.flush().unwrap();
        assert_eq!(s.bulk().unwrap().files().unwrap().len(), 6, "attempt 1's bytes outlive the crash");
    }
    let s = once_released(|| Store::open(d.path())).unwrap();
    let u = s.usage(d.path()).unwrap();
    assert_eq!(u.orphans.values, 3, "{u:?}");
    assert!(u.orphans.bytes >= 300_000 && u.checkpoints_on_disk > 0, "{u:?}");
    assert_eq!(s.collect_garbage().unwrap().orphans.values, 3);
    assert_eq!(s.bulk().unwrap().files().unwrap().len(), 3, "attempt 2's stay");
    assert_eq!(s.checkpoint(&j.id).unwrap().unwrap().files, files);

    // Without a crash, bytes go at the flush after their pointers go.
    s.discard_all_checkpoints(&j.id).unwrap();
    assert_eq!(s.bulk().unwrap().files().unwrap().len(), 3, "kept until the removal is durable");
    s.flush().unwrap();
    assert!(s.bulk().unwrap().files().unwrap().is_empty());
}

/// Stores `text`'s sweep as a release before revisions did: its record
/// without keys, members, refinements or revisions, and its jobs queued.
fn legacy_sweep(s: &Store, text: &str) -> SweepId {
    let sweep = crate::model::sweep_file::SweepFile::parse(text).and_then(|f| f.into_sweep()).unwrap();
    let mut value = serde_json::to_value(&sweep).unwrap();
    let fields = value.as_object_mut().unwrap();
    fields.remove("keys");
    fields.remove("content_ids");
    assert_eq!(fields.keys().collect::<Vec<_>>(), ["file", "id", "jobs"], "the old record's fields");
    s.sweeps.insert(sweep.id.0.as_bytes(), serde_json::to_vec(&value).unwrap()).unwrap();
    for (i, spec) in sweep.jobs.iter().enumerate() {
        let row = Job {
            id: JobId::of(&sweep.id, i),
            sweep: sweep.id.clone(),
            state: JobState::Queued,
            progress: (0, spec.train_steps + spec.test_steps),
            ..job()
        };
        s.put_jobs([&row]).unwrap();
    }
    sweep.id
}

#[test]
fn sweeps_stored_before_revisions_open_and_revise_and_two_of_one_name_are_named() {
    use crate::sched::scheduler::Scheduler;
    const T: &str = "name = \"t\"\nw_j = [0.0]\nseeds = 2\ntrain_steps = 100\ntest_steps = 10\ncheckpoint_every = 50\n";
    let d = tempfile::tempdir().unwrap();
    let (one, two, other) = {
        let s = Store::open(d.path()).unwrap();
        let one = legacy_sweep(&s, T);
        let two = legacy_sweep(&s, &T.replace("seeds = 2", "seeds = [5]"));
        let other = legacy_sweep(&s, &T.replace("\"t\"", "\"u\""));
        s.flush().unwrap();
        (one, two, other)
    };
    let c = Scheduler::open(once_released(|| Store::open(d.path())).unwrap(), 1_000, 0).unwrap();
    // Each is its first revision; resubmitting one is idempotent.
    let again = c.submit(&T.replace("seeds = 2", "seeds = [5]")).unwrap();
    assert_eq!((again.sweep, again.created), (two.clone(), false));
    // Other content under their name would revise one of two: refused.
    let e = c.submit(&T.replace("seeds = 2", "seeds = 3")).unwrap_err().to_string();
    assert!(e.contains("`name`") && e.contains(&one.0) && e.contains(&two.0), "{e}");
    assert_eq!(c.store().jobs().unwrap().len(), 5, "nothing stored");
    // The runs of an old record have the keys of today's result version.
    let r = c.submit(&T.replace("\"t\"", "\"u\"").replace("seeds = 2", "seeds = 3")).unwrap();
    assert_eq!((r.sweep, r.revised.map(|v| (v.added, v.kept, v.dropped))), (other, Some((1, 2, 0))));
}

#[test]
fn a_flush_makes_the_blob_of_a_big_result_durable_too() {
    let d = tempfile::tempdir().unwrap();
    let s = Store::open(d.path()).unwrap();
    // A 1.5M-step run's records: some 15,000, over sled's blob threshold
    // even packed.
    let records = (0..15_000u64)
        .map(|i| worker::EpisodeRecord {
            end_step: 100 * (i + 1),
            episode_return: -(i as f64) / 7.0,
            length: 100,
            outcome: sim_core::Outcome::Success,
        })
        .collect();
    let r = JobResult { metrics: Default::default(), records, traces_json: "[]".into() };
    s.put_result(&job(), &Store::encode_result(&r), KeptNets::default()).unwrap();
    s.flush().unwrap();
    let on_disk = std::fs::read_dir(d.path().join("blobs")).unwrap().count();
    assert!(on_disk > 0, "the records made no blob file: the test tests nothing");
    assert_eq!(s.sync.files.unsynced(), Vec::<std::ffi::OsString>::new(), "a flushed store left files unsynced");
    assert_eq!(s.result(&job().id).unwrap(), Some(r));
}

#[test]
fn bytes_of_uploads_under_way_are_live_and_what_a_compaction_keeps_is_never_copied_again() {
    let d = tempfile::tempdir().unwrap();
    let s = Store::open(d.path()).unwrap();
    let policy = Compaction { min_dead: 4 << 20, dead_per_live: 3, max_live: u64::MAX };
    let big: Vec<u8> = (0..(12 << 20)).map(|i: u32| (i.wrapping_mul(2654435761) >> 11) as u8).collect();
    let flush = || s.bulk().unwrap().flush().unwrap();
    // An upload under way: its 12 MiB are written, and no pointer names
    // them yet. Counted dead, they made every check copy the database.
    let mut st = s.stage_begin(&job().id, Attempt(1));
    s.stage_part(&mut st, &checkpoint::replay_file_name(0, 100), &big[..]).unwrap();
    flush();
    assert_eq!(s.compact_checkpoints_if(policy).unwrap(), None, "an upload's bytes are live");
    // Cut short, they are dead: one compaction drops them.
    s.stage_abort(st);
    flush();
    let dropped = s.compact_checkpoints_if(policy).unwrap().expect("the aborted upload's bytes are dead");
    assert_eq!(dropped.copied, 0, "{dropped:?}");
    // Pieces no pointer names (a crash's, until `gc`) are copied once;
    // then what the copy kept is not dead again.
    s.bulk().unwrap().put(b"orphan/a000001/x", &big[..]).unwrap();
    flush();
    let kept = s.compact_checkpoints_if(policy).unwrap().expect("the first copy");
    assert_eq!(kept.copied, big.len() as u64);
    for _ in 0..3 {
        assert_eq!(s.compact_checkpoints_if(policy).unwrap(), None, "copied again for the same orphans");
    }
}
