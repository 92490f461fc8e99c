use super::*;
use crate::store::Compaction;

#[test]
fn a_database_too_small_to_pay_a_compaction_never_has_its_pointers_counted() {
    let d = tempfile::tempdir().unwrap();
    let b = Bulk::open(d.path()).unwrap();
    b.put(b"j/a000001/x", &vec![7u8; 3 * PIECE][..]).unwrap();
    b.flush().unwrap();
    let policy = Compaction::default();
    let counted = || -> Result<u64, StoreError> { panic!("every completion would count the pointers") };
    assert_eq!(b.compact_if(counted, |disk, live| policy.worth(disk, live)).unwrap(), None);
    // Where it may pay, they are counted.
    let gc = Compaction::GC;
    let small = Compaction { min_dead: 0, ..gc };
    let mut asked = false;
    let live = || {
        asked = true;
        Ok(u64::MAX)
    };
    assert_eq!(b.compact_if(live, |disk, live| small.worth(disk, live)).unwrap(), None);
    assert!(asked, "the pointers were not counted where a compaction may pay");
}

#[test]
fn files_go_in_pieces_and_come_back_whole() {
    let d = tempfile::tempdir().unwrap();
    let b = Bulk::open(d.path()).unwrap();
    let bytes: Vec<u8> = (0..(3 * PIECE + 17)).map(|i| (i % 251) as u8).collect();
    let p = Pointer::decode(&b.put(b"j/a000001/x", &bytes).unwrap()).unwrap();
    assert_eq!(p, Pointer { len: bytes.len() as u64, pieces: 4 });
    b.put(b"j/a000001/y", &b"small"[..]).unwrap();
    assert_eq!(b.get(b"j/a000001/x", p).unwrap(), bytes);
    assert_eq!(b.files().unwrap(), vec![(b"j/a000001/x".to_vec(), bytes.len() as u64), (b"j/a000001/y".to_vec(), 5)]);
    b.remove(b"j/a000001/x").unwrap();
    assert!(matches!(b.get(b"j/a000001/x", p), Err(StoreError::Corrupt { .. })));
    assert_eq!(b.files().unwrap().len(), 1);
    // Bytes that are not a pointer are none.
    assert_eq!(Pointer::decode(b"{\"step\": 1}"), None);
    assert_eq!(Pointer::decode(&[0x50, 1, 0, 0, 0, 0, 0, 0, b'{']), None);
}

#[test]
fn a_file_in_the_pieces_of_the_release_before_reads_the_same_and_survives_a_compaction() {
    let d = tempfile::tempdir().unwrap();
    let b = Bulk::open(d.path()).unwrap();
    // That release cut files into 128 KiB pieces.
    let before = 128 << 10;
    assert_ne!(before, PIECE);
    let bytes: Vec<u8> = (0..(2 * before + 99)).map(|i| (i % 239) as u8).collect();
    let key = b"j/a000001/replay";
    for (i, piece) in bytes.chunks(before).enumerate() {
        b.live().pieces.insert(piece_key(key, i as u32), piece).unwrap();
    }
    let p = Pointer { len: bytes.len() as u64, pieces: 3 };
    assert_eq!(b.get(key, p).unwrap(), bytes);
    b.flush().unwrap();
    b.compact_if(|| Ok(0), |_, _| true).unwrap().unwrap();
    assert_eq!(b.get(key, p).unwrap(), bytes);
}

#[test]
fn a_file_in_wire_chunks_is_stored_as_the_whole_file_is() {
    let d = tempfile::tempdir().unwrap();
    let b = Bulk::open(d.path()).unwrap();
    let bytes: Vec<u8> = (0..(5 * PIECE + 333)).map(|i| (i % 241) as u8).collect();
    // Chunks of 2.5 pieces, so that pieces straddle them.
    let chunks: Vec<bytes::Bytes> = bytes.chunks(5 * PIECE / 2).map(bytes::Bytes::copy_from_slice).collect();
    let whole = b.put(b"j/a000001/whole", &bytes).unwrap();
    let cut = b.put(b"j/a000001/cut", &chunks).unwrap();
    assert_eq!(cut, whole, "the same pointer");
    let p = Pointer::decode(&cut).unwrap();
    assert_eq!(p.pieces, 6);
    assert_eq!(b.get(b"j/a000001/cut", p).unwrap(), bytes);
    let sizes = |key: &[u8]| -> Vec<usize> {
        (0..p.pieces).map(|i| b.live().pieces.get(piece_key(key, i)).unwrap().unwrap().len()).collect()
    };
    assert_eq!(sizes(b"j/a000001/cut"), sizes(b"j/a000001/whole"));
}

#[test]
fn a_file_stored_in_parts_grows_the_log_by_less_than_twice_its_bytes() {
    let d = tempfile::tempdir().unwrap();
    let b = Bulk::open(d.path()).unwrap();
    let empty = b.size_on_disk().unwrap();
    // 48 MiB in 1 MiB parts, as uploads store them, each part's last
    // piece cut short and held for the next.
    let part: Vec<u8> = (0..(1 << 20) + 77).map(|i: u32| (i.wrapping_mul(2654435761) >> 11) as u8).collect();
    let key = b"j/a000001/replay";
    let (mut first, mut held) = (0u32, Vec::new());
    for _ in 0..48 {
        let (n, tail) = b.put_from(key, first, &held, &part[..], true).unwrap();
        (first, held) = (first + n, tail);
    }
    let (n, _) = b.put_from(key, first, &held, &[][..], false).unwrap();
    b.flush().unwrap();
    let p = Pointer { len: 48 * part.len() as u64, pieces: first + n };
    assert_eq!(b.get(key, p).unwrap(), part.repeat(48));
    let pieces: Vec<usize> = b.live().pieces.scan_prefix(&key[..]).values().map(|v| v.unwrap().len()).collect();
    assert_eq!(pieces.len(), p.pieces as usize, "no key beyond the file's pieces");
    let (last, whole) = pieces.split_last().unwrap();
    assert!(whole.iter().all(|&l| l == PIECE) && (1..=PIECE).contains(last), "no empty piece is left");
    // Appended piece by piece, pieces grew the log by 3.2 times their
    // bytes (163 MB here); with their keys first, 1.5 times (73 MB).
    let grew = b.size_on_disk().unwrap() - empty;
    assert!(grew < 2 * p.len, "the log grew {grew} bytes for {} stored", p.len);
}

#[test]
fn compaction_shrinks_the_file_and_keeps_every_live_byte() {
    let d = tempfile::tempdir().unwrap();
    let b = Bulk::open(d.path()).unwrap();
    let big: Vec<u8> = (0..(48 << 20)).map(|i: u32| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
    b.put(b"j/a000001/replay", &big).unwrap();
    let kept: Vec<u8> = (0..(PIECE * 2 + 5)).map(|i| (i % 13) as u8).collect();
    let p = Pointer::decode(&b.put(b"j/final/nets", &kept).unwrap()).unwrap();
    b.flush().unwrap();
    b.remove(b"j/a000001/replay").unwrap();
    b.flush().unwrap();
    assert_eq!(b.compact_if(|| Ok(0), |_, _| false).unwrap(), None);
    let mut seen = 0;
    let done = b
        .compact_if(
            || Ok(0),
            |disk, _| {
                seen = disk;
                true
            },
        )
        .unwrap()
        .unwrap();
    assert!(seen >= 48 << 20, "{seen}");
    assert_eq!(done.before, seen);
    assert_eq!(done.copied, kept.len() as u64);
    assert!(done.after < 4 << 20, "{done:?}");
    assert_eq!(b.get(b"j/final/nets", p).unwrap(), kept);
    let root = d.path().join(DIR);
    let mut names: Vec<_> = std::fs::read_dir(&root).unwrap().flatten().map(|e| e.file_name()).collect();
    names.sort();
    assert_eq!(names, ["CURRENT", "gen-000002"]);
    // Writes go to the new generation, and survive a reopen.
    let q = Pointer::decode(&b.put(b"k/a000001/nets", &b"after"[..]).unwrap()).unwrap();
    b.flush().unwrap();
    drop(b);
    let b = crate::store::once_released(|| Bulk::open(d.path())).unwrap();
    assert_eq!(b.get(b"j/final/nets", p).unwrap(), kept);
    assert_eq!(b.get(b"k/a000001/nets", q).unwrap(), b"after");
}
