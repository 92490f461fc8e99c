//! Changes on real sled directories: one a crash cut short is applied whole
//! at the next open (or before the next change), a damaged record keeps the
//! store closed, and changes and flushes of both databases at once all end.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{Change, Store, StoreError, Tree};
use crate::store::once_released;

/// A result's change as `put_result` makes it: three result trees, the
/// row, and a retirement's removals and kept nets.
fn result_change() -> Change {
    let mut c = Change::default();
    c.put(Tree::Results, b"j1", b"metrics".to_vec());
    c.put(Tree::Records, b"j1", b"records".to_vec());
    c.put(Tree::Traces, b"j1", b"traces".to_vec());
    c.put(Tree::Jobs, b"j1", b"succeeded".to_vec());
    c.remove(Tree::Checkpoints, b"j1/head");
    c.remove(Tree::Replay, b"j1/a000001/replay-0-9");
    c.put(Tree::Checkpoints, b"j1/final/nets", b"pointer".to_vec());
    c
}

/// The store as it stands before [`result_change`]: the run open, with a
/// head and a replay chunk.
fn open_run(s: &Store) {
    let mut c = Change::default();
    c.put(Tree::Jobs, b"j1", b"leased".to_vec());
    c.put(Tree::Checkpoints, b"j1/head", b"head".to_vec());
    c.put(Tree::Replay, b"j1/a000001/replay-0-9", b"chunk".to_vec());
    s.apply(&c).unwrap();
}

fn value(s: &Store, tree: Tree, key: &[u8]) -> Option<Vec<u8>> {
    s.tree(tree).get(key).unwrap().map(|v| v.to_vec())
}

/// Every write of [`result_change`] has landed, and no record is left.
fn assert_result_landed(s: &Store, when: &str) {
    for (tree, key, want) in [
        (Tree::Results, &b"j1"[..], Some(&b"metrics"[..])),
        (Tree::Records, b"j1", Some(b"records")),
        (Tree::Traces, b"j1", Some(b"traces")),
        (Tree::Jobs, b"j1", Some(b"succeeded")),
        (Tree::Checkpoints, b"j1/head", None),
        (Tree::Replay, b"j1/a000001/replay-0-9", None),
        (Tree::Checkpoints, b"j1/final/nets", Some(b"pointer")),
    ] {
        assert_eq!(value(s, tree, key).as_deref(), want, "{when}: {tree:?} {}", String::from_utf8_lossy(key));
    }
    assert_eq!(s.meta.get(super::RECORD).unwrap(), None, "{when}: the record outlived its change");
}

#[test]
fn a_change_a_crash_cut_short_after_any_write_is_applied_whole_at_the_next_open() {
    let ops = result_change().ops.len();
    for done in 0..=ops {
        let d = tempfile::tempdir().unwrap();
        let s = Store::open(d.path()).unwrap();
        open_run(&s);
        s.apply_cut_short(&result_change(), done).unwrap();
        s.flush().unwrap();
        if done <= 3 {
            // The row is the fourth write.
            assert_eq!(value(&s, Tree::Jobs, b"j1").as_deref(), Some(&b"leased"[..]), "cut after {done}");
        }
        drop(s);
        let s = once_released(|| Store::open(d.path())).unwrap();
        assert_result_landed(&s, &format!("reopened after a cut after {done} of {ops} writes"));
        assert!(!s.redo().unwrap(), "a second redo found work");
    }
}

#[test]
fn a_change_cut_short_by_a_failed_write_is_finished_before_the_next_change() {
    let d = tempfile::tempdir().unwrap();
    let s = Store::open(d.path()).unwrap();
    open_run(&s);
    s.apply_cut_short(&result_change(), 2).unwrap();
    let mut next = Change::default();
    next.put(Tree::Sweeps, b"s2", b"sweep".to_vec());
    next.put(Tree::Jobs, b"j2", b"queued".to_vec());
    s.apply(&next).unwrap();
    assert_result_landed(&s, "after the next change");
    assert_eq!(value(&s, Tree::Jobs, b"j2").as_deref(), Some(&b"queued"[..]));
    // A change of one write needs no record, and finishes a pending one too.
    s.apply_cut_short(&result_change(), 1).unwrap();
    let mut one = Change::default();
    one.put(Tree::Jobs, b"j3", b"queued".to_vec());
    s.apply(&one).unwrap();
    assert_result_landed(&s, "after a one-write change");
}

#[test]
fn a_damaged_change_record_keeps_the_store_closed_and_says_why() {
    let d = tempfile::tempdir().unwrap();
    let s = Store::open(d.path()).unwrap();
    open_run(&s);
    let mut record = result_change().encode();
    record.truncate(record.len() - 3);
    s.put_change_record(&record).unwrap();
    s.flush().unwrap();
    drop(s);
    let e = match once_released(|| Store::open(d.path())) {
        Err(e) => e,
        Ok(_) => panic!("a store with a damaged change record opened"),
    };
    assert!(matches!(e, StoreError::Corrupt { tree: "meta", .. }), "{e:?}");
    let text = e.to_string();
    assert!(text.contains("change a crash cut short is damaged: a field is longer than the 4 bytes left"), "{text}");
    // Refused before anything was written: the record is still there.
    let db = sled::open(d.path()).unwrap();
    assert_eq!(db.open_tree("meta").unwrap().get(super::RECORD).unwrap().as_deref(), Some(&record[..]));
}

/// Changes and flushes of the metadata store, and big writes and flushes
/// of the checkpoint database, from several threads at once (as
/// completions and checkpoint uploads do), all end. With sled transactions
/// instead of changes, this deadlocked unless every transaction waited for
/// every flush (module docs).
#[test]
fn changes_and_flushes_of_both_databases_at_once_all_end() {
    let d = tempfile::tempdir().unwrap();
    let s = Store::open(d.path()).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let rounds: Arc<Vec<AtomicU64>> = Arc::new((0..8).map(|_| AtomicU64::new(0)).collect());
    let mut threads = vec![];
    for k in 0..8u8 {
        let (s, stop, rounds) = (s.clone(), stop.clone(), rounds.clone());
        threads.push(std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                if k < 4 {
                    let mut c = Change::default();
                    c.put(Tree::Results, [k], vec![1u8; 64]);
                    c.put(Tree::Jobs, [k], vec![2u8; 64]);
                    s.apply(&c).unwrap();
                    s.flush().unwrap();
                } else {
                    let bulk = s.bulk().unwrap();
                    bulk.put(&[k], &vec![k; 1 << 20][..]).unwrap();
                    bulk.flush().unwrap();
                }
                rounds[usize::from(k)].fetch_add(1, Ordering::Relaxed);
            }
        }));
    }
    // Until every thread has done 20 rounds; then they all stop.
    let deadline = Instant::now() + Duration::from_secs(60);
    while rounds.iter().any(|r| r.load(Ordering::Relaxed) < 20) {
        assert!(Instant::now() < deadline, "changes and flushes deadlocked: {rounds:?}");
        std::thread::yield_now();
    }
    stop.store(true, Ordering::Relaxed);
    while !threads.iter().all(|t| t.is_finished()) {
        assert!(Instant::now() < deadline, "changes and flushes deadlocked at the end");
        std::thread::yield_now();
    }
    threads.into_iter().for_each(|t| t.join().unwrap());
    for k in 0..4u8 {
        assert_eq!(value(&s, Tree::Jobs, &[k]), Some(vec![2u8; 64]));
    }
}
