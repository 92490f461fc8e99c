//! The checkpoint file layout: names, installing received files, and the
//! files an upload takes.

use super::*;

#[test]
fn only_names_of_this_layout_are_recognised() {
    assert_eq!(
        FileKind::of("replay-000000000000-000000000128.safetensors"),
        Some(FileKind::Replay { start: 0, end: 128 })
    );
    assert_eq!(FileKind::of("ckpt-000000002000/nets.safetensors"), Some(FileKind::Nets { step: 2000 }));
    assert_eq!(FileKind::of("ckpt-000000002000/state.json"), Some(FileKind::State { step: 2000 }));
    for bad in [
        "replay-0-1/../../../../x.safetensors",
        "replay-0-1.safetensors",
        "replay-000000000005-000000000005.safetensors",
        "ckpt-2000/nets.safetensors",
        "ckpt-000000002000/../nets.safetensors",
        "/ckpt-000000002000/state.json",
        "ckpt-000000002000/other.json",
        "LATEST",
        "",
    ] {
        assert_eq!(FileKind::of(bad), None, "{bad}");
    }
    for kind in [FileKind::Replay { start: 3, end: 9 }, FileKind::Nets { step: 7 }, FileKind::State { step: 7 }] {
        assert_eq!(FileKind::of(&kind.name()), Some(kind));
    }
}

#[test]
fn install_writes_the_files_points_latest_and_refuses_foreign_names() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ckpt");
    let files = vec![
        (replay_file_name(0, 4), vec![1, 2]),
        (FileKind::Nets { step: 40 }.name(), vec![3]),
        (FileKind::State { step: 40 }.name(), b"{}".to_vec()),
    ];
    install(&dir, 40, &files).unwrap();
    assert_eq!(fs::read_to_string(dir.join(LATEST)).unwrap(), "ckpt-000000000040");
    assert_eq!(files_since(&dir, 40, 0, 4).unwrap(), files);
    assert_eq!(files_since(&dir, 40, 4, 8).unwrap(), files[1..].to_vec(), "chunks outside the range are left out");

    let escape = vec![("replay-0-1/../../../../x.safetensors".to_owned(), vec![0])];
    assert!(matches!(install(&dir, 40, &escape), Err(CheckpointError::Corrupt { .. })));
    let wrong_step = vec![(FileKind::Nets { step: 41 }.name(), vec![3]), (FileKind::State { step: 41 }.name(), vec![])];
    assert!(install(&dir, 40, &wrong_step).is_err());
    assert!(install(&dir, 40, &files[..2]).is_err(), "a checkpoint without its state");
    assert_eq!(fs::read_to_string(dir.join(LATEST)).unwrap(), "ckpt-000000000040", "refusals change nothing");
    assert!(!tmp.path().join("x.safetensors").exists());
}

/// A write that finds the disk full is an I/O error, the worker's fault,
/// not a corrupt checkpoint: `/dev/full` answers every write with ENOSPC.
#[test]
fn a_full_disk_is_an_io_error_not_a_corrupt_checkpoint() {
    let mut map = HashMap::new();
    map.insert("x".to_owned(), flat(&[1.0; 4096]).unwrap());
    let e = save_tensors(&map, Path::new("/dev/full")).unwrap_err();
    match &e {
        CheckpointError::Io { source, .. } => assert_eq!(source.kind(), std::io::ErrorKind::StorageFull, "{e}"),
        other => panic!("{other}"),
    }
}
