//! Checkpoints through the scheduler on a real sled directory: uploads
//! staged as they arrive (`Scheduler::stage_part`: parts of any size store
//! what the whole files would, names are checked before their bytes, and a
//! cut-short upload leaves nothing behind but what a committed head still
//! names), superseded attempts and zombies, bytes moving while the table
//! lock is held, final nets, and the checkpoint database's compaction.

use super::super::tests::{by, ckpt, dir, open, result, three_leased, SWEEP};
use super::super::*;
use crate::model::jobs::TableError;
use worker::checkpoint::{replay_file_name, FileKind};

/// Leases the first job of a fresh scheduler in `d`.
fn leased(d: &std::path::Path) -> (Scheduler, LeaseRef) {
    let c = open(d, 0);
    c.submit(SWEEP).unwrap();
    let (w, _) = c.register("h", 1, 0).unwrap();
    let LeaseReply::Job { job, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    let r = by(&w, &job);
    (c, r)
}

/// `bytes` cut at `cuts`, as wire chunks.
fn cut(bytes: &[u8], cuts: &[usize]) -> Vec<Vec<bytes::Bytes>> {
    let mut at = 0;
    let mut parts = Vec::new();
    for &c in cuts.iter().chain(std::iter::once(&bytes.len())) {
        parts.push(vec![bytes::Bytes::copy_from_slice(&bytes[at..c])]);
        at = c;
    }
    parts
}

#[test]
fn an_upload_in_parts_is_stored_as_the_whole_one_is() {
    let d = dir();
    let (c, r) = leased(d.path());
    let replay: Vec<u8> = (0..300_000u32).map(|i| (i % 253) as u8).collect();
    let files = vec![
        (replay_file_name(0, 50), replay.clone()),
        (FileKind::Nets { step: 50 }.name(), vec![4; 3]),
        (FileKind::State { step: 50 }.name(), Vec::new()),
    ];
    let mut up = c.stage_begin(&r, 50);
    // Parts that cut pieces (16 KiB) anywhere, one of them empty.
    for part in cut(&replay, &[1, 131_072, 131_072, 200_001]) {
        c.stage_part(&mut up, &files[0].0, &part).unwrap();
    }
    c.stage_part(&mut up, &files[1].0, &files[1].1).unwrap();
    c.stage_part(&mut up, &files[2].0, &files[2].1).unwrap();
    c.stage_finish(up).unwrap();
    c.commit_checkpoint(&r, 50).unwrap();
    assert_eq!(c.checkpoint(&r).unwrap().unwrap().files, files);
    assert_eq!(c.store().usage(d.path()).unwrap().orphans.values, 0);
}

#[test]
fn names_are_checked_before_their_bytes_and_a_refused_upload_leaves_nothing() {
    let d = dir();
    let (c, r) = leased(d.path());
    c.put_checkpoint(&r, 50, &ckpt(50, 1)).unwrap();
    let before = c.checkpoint(&r).unwrap();
    let (old, new) = (replay_file_name(0, 50), replay_file_name(50, 100));
    // The committed replay chunk sent again, a new one, then a file named
    // twice: refused, and only the committed bytes stay.
    let mut up = c.stage_begin(&r, 100);
    c.stage_part(&mut up, &old, &vec![1u8; 8]).unwrap();
    c.stage_part(&mut up, &new, &vec![2u8; 200_000]).unwrap();
    let twice = c.stage_part(&mut up, &old, &vec![1u8; 8]);
    assert!(matches!(&twice, Err(CoordError::Invalid { reason, .. }) if reason.contains("twice")), "{twice:?}");
    c.stage_abort(up);
    assert_eq!(c.checkpoint(&r).unwrap(), before, "the committed head reads as before");
    assert_eq!(c.store().usage(d.path()).unwrap().orphans.values, 0, "the new chunk's pieces are gone");
    // A name outside the layout, and an upload without its nets.
    let mut up = c.stage_begin(&r, 100);
    assert!(matches!(c.stage_part(&mut up, "../escape", &vec![0u8; 4]), Err(CoordError::Invalid { .. })));
    c.stage_part(&mut up, &new, &vec![2u8; 10]).unwrap();
    c.stage_part(&mut up, &FileKind::State { step: 100 }.name(), &vec![3u8; 2]).unwrap();
    assert!(matches!(c.stage_finish(up), Err(CoordError::Invalid { .. })));
    assert_eq!(c.checkpoint(&r).unwrap(), before);
    assert_eq!(c.store().usage(d.path()).unwrap().orphans.values, 0);
}

#[test]
fn checkpoints_of_a_superseded_attempt_are_refused_and_a_new_attempt_replaces_the_old_files() {
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    let (w, _) = c.register("h", 1, 0).unwrap();
    let LeaseReply::Job { job: first, has_checkpoint, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    assert!(!has_checkpoint);
    c.put_checkpoint(&by(&w, &first), 50, &ckpt(50, 1)).unwrap();
    assert_eq!(c.checkpoint(&by(&w, &first)).unwrap().unwrap().files, ckpt(50, 1));

    // The lease expires; the job is leased again, with its checkpoint.
    assert_eq!(c.tick(1 + 10_000).unwrap(), 1);
    let LeaseReply::Job { job: second, has_checkpoint, .. } = c.lease(&w, 10_001).unwrap() else { panic!("no job") };
    assert_eq!((second.id.clone(), has_checkpoint), (first.id.clone(), true));
    let late = c.put_checkpoint(&by(&w, &first), 100, &ckpt(100, 9));
    assert!(matches!(late, Err(CoordError::Table(TableError::Stale { .. }))), "{late:?}");
    assert_eq!(c.checkpoint(&by(&w, &second)).unwrap().unwrap().files, ckpt(50, 1), "the zombie changed nothing");

    c.put_checkpoint(&by(&w, &second), 100, &ckpt(100, 2)).unwrap();
    assert_eq!(c.checkpoint(&by(&w, &second)).unwrap().unwrap().files, ckpt(100, 2));
    drop(c);
    let c = open(d.path(), 20_000);
    assert_eq!(c.store().checkpoint(&second.id).unwrap().unwrap().files, ckpt(100, 2), "the head survives a restart");
}

#[test]
fn checkpoint_files_outside_the_layout_are_refused_before_anything_is_stored() {
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    let (w, _) = c.register("h", 1, 0).unwrap();
    let LeaseReply::Job { job, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    let mut escape = ckpt(50, 1);
    escape[0].0 = "replay-0-1/../../../../x.safetensors".into();
    let mut wrong_step = ckpt(50, 1);
    wrong_step[1].0 = worker::checkpoint::FileKind::Nets { step: 49 }.name();
    for files in [escape, wrong_step, ckpt(50, 1)[..2].to_vec()] {
        let e = c.put_checkpoint(&by(&w, &job), 50, &files).unwrap_err();
        assert!(matches!(&e, CoordError::Invalid { field, .. } if field == "file"), "{e}");
    }
    assert_eq!(c.store().checkpoint(&job.id).unwrap(), None);
}

#[test]
fn a_zombie_whose_own_checkpoint_is_the_head_leaves_it_whole_and_old_steps_go() {
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    let (w, _) = c.register("h", 1, 0).unwrap();
    let LeaseReply::Job { job: first, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    c.put_checkpoint(&by(&w, &first), 50, &ckpt(50, 1)).unwrap();
    c.put_checkpoint(&by(&w, &first), 60, &ckpt(60, 1)).unwrap();
    // The attempt's step-50 nets and state went when step 60 was committed.
    let keys = c.store().checkpoint_keys(&first.id).unwrap();
    assert!(keys.iter().all(|k| !k.contains("ckpt-000000000050")), "{keys:?}");
    assert_eq!(c.checkpoint(&by(&w, &first)).unwrap().unwrap().step, 60);

    // The lease expires; the zombie uploads again, after the next lease.
    assert_eq!(c.tick(1 + 10_000).unwrap(), 1);
    let LeaseReply::Job { job: second, has_checkpoint: true, .. } = c.lease(&w, 10_001).unwrap() else {
        panic!("no job with a checkpoint")
    };
    assert!(c.put_checkpoint(&by(&w, &first), 70, &ckpt(70, 9)).is_err());
    let resumed = c.checkpoint(&by(&w, &second)).unwrap().unwrap();
    let n = resumed.files.len();
    assert_eq!(resumed.step, 60);
    assert_eq!(&resumed.files[n - 2..], &ckpt(60, 1)[1..], "the head the new attempt resumes is whole");
}

#[test]
fn a_checkpoints_bytes_move_in_and_out_while_another_thread_holds_the_table_lock() {
    // The bulk threads run at a low OS priority, so they must never hold
    // the table lock (`scheduler_checkpoints`): here it is held by this
    // thread throughout, and the bytes still move.
    let d = dir();
    let c = open(d.path(), 0);
    c.submit(SWEEP).unwrap();
    let (w, _) = c.register("h", 1, 0).unwrap();
    let LeaseReply::Job { job, .. } = c.lease(&w, 1).unwrap() else { panic!("no job") };
    let by = by(&w, &job);
    c.put_checkpoint(&by, 50, &ckpt(50, 1)).unwrap();
    let head = c.checkpoint_head(&by).unwrap().expect("a head at step 50");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::scope(|s| {
        let held = c.lock();
        s.spawn(|| {
            let read = c.store().checkpoint_files(&by.job, head).map(|f| f.files);
            let staged = c.stage_checkpoint(&by, 100, &ckpt(100, 2));
            let _ = tx.send((read, staged));
        });
        let moved = rx.recv_timeout(std::time::Duration::from_secs(60));
        // Released before any assertion, so that a failure cannot leave
        // the thread waiting on it.
        drop(held);
        let (read, staged) = moved.expect("the bytes waited for the table lock");
        assert_eq!(read.unwrap(), ckpt(50, 1));
        staged.unwrap();
    });
    // Staged bytes are no checkpoint until their head is committed.
    assert_eq!(c.checkpoint(&by).unwrap().unwrap().step, 50);
    c.commit_checkpoint(&by, 100).unwrap();
    let now = c.checkpoint(&by).unwrap().unwrap();
    assert_eq!((now.step, &now.files[now.files.len() - 2..]), (100, &ckpt(100, 2)[1..]));
}

#[test]
fn a_finished_run_keeps_only_its_final_nets_and_a_failed_one_keeps_its_checkpoint() {
    let d = dir();
    let c = open(d.path(), 0);
    let (w, jobs) = three_leased(&c);
    for (n, job) in jobs.iter().enumerate() {
        c.put_checkpoint(&by(&w, job), 50, &ckpt(50, n as u8)).unwrap();
        c.put_checkpoint(&by(&w, job), 100, &ckpt(100, n as u8 + 10)).unwrap();
    }
    let (done, diverged, failed) = (&jobs[0], &jobs[1], &jobs[2]);
    c.complete(&by(&w, done), &result(0.25), 9).unwrap();
    c.fail(&by(&w, diverged), &Failure::diverged("nan"), 5).unwrap();
    c.fail(&by(&w, failed), &Failure::job("oom"), 5).unwrap();
    drop(c);

    // After a restart: the finished runs' replay and checkpoints are gone,
    // in the change that recorded their end; their nets stay.
    let c = open(d.path(), 2);
    let s = c.store();
    for job in [done, diverged] {
        assert_eq!(s.checkpoint(&job.id).unwrap(), None, "{}", job.id);
        assert_eq!(
            s.checkpoint_keys(&job.id).unwrap(),
            vec![format!("{}/final/ckpt-000000000100/nets.safetensors", job.id)]
        );
        assert_eq!(s.final_nets(&job.id).unwrap().unwrap().0, 100);
    }
    assert_eq!(s.final_nets(&done.id).unwrap().unwrap().1, ckpt(100, 10)[1].1);
    assert_eq!(s.result(&done.id).unwrap().unwrap().metrics.collision_rate, 0.25);
    // A failed attempt that will be retried keeps its newest checkpoint.
    let kept = s.checkpoint(&failed.id).unwrap().unwrap();
    assert!(kept.step == 100 && kept.files.ends_with(&ckpt(100, 12)), "{kept:?}");
    let LeaseReply::Job { job: retry, has_checkpoint, .. } = c.lease(&w, 3).unwrap_or(LeaseReply::Wait) else {
        // The worker's registration is from before the restart: still valid.
        panic!("the failed job is queued again")
    };
    assert_eq!((retry.id.clone(), has_checkpoint), (failed.id.clone(), true));
}

#[test]
fn the_checkpoint_database_shrinks_by_itself_once_runs_retire_and_keeps_their_nets() {
    use worker::checkpoint::{replay_file_name, FileKind};
    let d = dir();
    // sled's file holds about 2.5 times the bytes written to it here.
    let policy = Compaction { min_dead: 16 << 20, dead_per_live: 4, max_live: 64 << 20 };
    let c = open(d.path(), 0).with_compaction(policy);
    let (w, jobs) = three_leased(&c);
    let replay: Vec<u8> = (0..(3 << 20)).map(|i: u32| (i.wrapping_mul(2654435761) >> 11) as u8).collect();
    for (n, job) in jobs.iter().enumerate() {
        let files = vec![
            (replay_file_name(0, 100), replay.clone()),
            (FileKind::Nets { step: 100 }.name(), vec![n as u8; 1000]),
            (FileKind::State { step: 100 }.name(), vec![7; 10]),
        ];
        c.put_checkpoint(&by(&w, job), 100, &files).unwrap();
    }
    let root = d.path().join("checkpoints");
    let current = || std::fs::read_to_string(root.join("CURRENT")).unwrap();
    assert_eq!(current(), "gen-000001\n");
    let grown = crate::store::bulk::layout::disk_bytes(&root);
    assert!(grown > 9 << 20, "{grown}");
    // One run retires: too few bytes are dead to copy the other two runs'
    // for.
    c.complete(&by(&w, &jobs[0]), &result(0.25), 9).unwrap();
    assert_eq!(current(), "gen-000001\n");
    // Then the others: only the nets are live, and the file shrinks to them.
    c.complete(&by(&w, &jobs[1]), &result(0.5), 9).unwrap();
    c.fail(&by(&w, &jobs[2]), &Failure::diverged("nan"), 5).unwrap();
    assert_eq!(current(), "gen-000002\n");
    let names: Vec<_> = std::fs::read_dir(&root).unwrap().flatten().map(|e| e.file_name()).collect();
    assert_eq!(names.len(), 2, "CURRENT and the one generation: {names:?}");
    let shrunk = crate::store::bulk::layout::disk_bytes(&root);
    assert!(shrunk < grown / 3, "{shrunk} of {grown}");
    drop(c);
    let c = open(d.path(), 2);
    for (n, job) in jobs.iter().enumerate() {
        assert_eq!(c.store().final_nets(&job.id).unwrap(), Some((100, vec![n as u8; 1000])), "{}", job.id);
    }
}
