//! Uploads staged as they arrive (`Scheduler::stage_part`): parts of any
//! size store what the whole files would, names are checked before their
//! bytes, and a cut-short upload leaves nothing behind but what a
//! committed head still names.

use super::tests::{by, ckpt, dir, open, SWEEP};
use super::*;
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
