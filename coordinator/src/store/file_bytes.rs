//! A checkpoint file's bytes as the store takes them: one buffer, or the
//! pieces they arrived in over the wire. An upload's chunks go into the
//! checkpoint database as they are, cut into its pieces, and are never
//! first copied into one buffer of the file's size: for a 150 MB replay
//! that copy was 150 MB of freshly faulted, zeroed pages per upload.

use std::borrow::Cow;

use bytes::Bytes;

/// A file's bytes, in order, in one or more slices.
pub trait FileBytes {
    /// The slices, in order; their concatenation is the file.
    fn slices(&self) -> impl Iterator<Item = &[u8]>;

    /// The file's length.
    fn total(&self) -> usize {
        self.slices().map(<[u8]>::len).sum()
    }
}

impl FileBytes for [u8] {
    fn slices(&self) -> impl Iterator<Item = &[u8]> {
        std::iter::once(self)
    }
}

impl FileBytes for Vec<u8> {
    fn slices(&self) -> impl Iterator<Item = &[u8]> {
        std::iter::once(self.as_slice())
    }
}

impl FileBytes for Vec<Bytes> {
    fn slices(&self) -> impl Iterator<Item = &[u8]> {
        self.iter().map(Bytes::as_ref)
    }
}

/// Cuts `file` into pieces of `size` bytes, the last one shorter, and
/// hands each to `put` in order: the same pieces whatever slices the file
/// came in. A piece inside one slice is borrowed; only a piece that
/// straddles slices is copied, once, into a buffer of `size`.
pub fn for_each_piece<E>(
    file: &(impl FileBytes + ?Sized),
    size: usize,
    mut put: impl FnMut(Cow<'_, [u8]>) -> Result<(), E>,
) -> Result<(), E> {
    assert!(size > 0, "pieces of no bytes");
    let mut partial: Vec<u8> = Vec::new();
    for mut slice in file.slices() {
        if !partial.is_empty() {
            let take = (size - partial.len()).min(slice.len());
            partial.extend_from_slice(&slice[..take]);
            slice = &slice[take..];
            if partial.len() < size {
                continue;
            }
            put(Cow::Owned(std::mem::take(&mut partial)))?;
        }
        let mut whole = slice.chunks_exact(size);
        for piece in whole.by_ref() {
            put(Cow::Borrowed(piece))?;
        }
        let rest = whole.remainder();
        if !rest.is_empty() {
            partial.reserve_exact(size);
            partial.extend_from_slice(rest);
        }
    }
    if !partial.is_empty() {
        put(Cow::Owned(partial))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The pieces of `file`, and whether each was borrowed.
    fn pieces(file: &(impl FileBytes + ?Sized), size: usize) -> Vec<(Vec<u8>, bool)> {
        let mut out = Vec::new();
        for_each_piece::<()>(file, size, |p| {
            let borrowed = matches!(p, Cow::Borrowed(_));
            out.push((p.into_owned(), borrowed));
            Ok(())
        })
        .unwrap();
        out
    }

    #[test]
    fn any_slicing_gives_the_pieces_of_the_whole_file() {
        let data: Vec<u8> = (0..=255u8).cycle().take(1000).collect();
        let whole = pieces(&data, 64);
        assert_eq!(whole.len(), 16, "1000 bytes = 15 pieces of 64 and one of 40");
        assert!(whole[..15].iter().all(|(p, b)| p.len() == 64 && *b));
        assert_eq!(whole[15].0.len(), 40);
        // Slicings: aligned, ragged, one byte at a time, with empty slices.
        for cuts in
            [vec![128, 512, 1000], vec![3, 70, 71, 500, 999, 1000], (1..=1000).collect(), vec![0, 0, 64, 64, 1000]]
        {
            let mut slices = Vec::new();
            let mut at = 0;
            for c in cuts {
                slices.push(Bytes::copy_from_slice(&data[at..c]));
                at = c;
            }
            assert_eq!(slices.total(), 1000);
            let got: Vec<Vec<u8>> = pieces(&slices, 64).into_iter().map(|(p, _)| p).collect();
            let want: Vec<Vec<u8>> = whole.iter().map(|(p, _)| p.clone()).collect();
            assert_eq!(got, want);
        }
    }

    #[test]
    fn pieces_inside_one_slice_are_not_copied() {
        // Wire chunks of 4 pieces each, the last one short.
        let data = vec![7u8; 4 * 64 * 2 + 10];
        let slices: Vec<Bytes> = data.chunks(4 * 64).map(Bytes::copy_from_slice).collect();
        let got = pieces(&slices, 64);
        assert_eq!(got.len(), 9);
        assert!(got[..8].iter().all(|(_, borrowed)| *borrowed));
        assert_eq!(got[8], (vec![7u8; 10], false));
    }

    #[test]
    fn an_empty_file_has_no_piece_and_errors_stop_the_cut() {
        assert!(pieces(&Vec::<u8>::new(), 8).is_empty());
        assert!(pieces(&vec![Bytes::new(), Bytes::new()], 8).is_empty());
        let mut seen = 0;
        let r = for_each_piece(&vec![1u8; 40], 8, |_| {
            seen += 1;
            if seen == 2 {
                Err("full")
            } else {
                Ok(())
            }
        });
        assert_eq!((r, seen), (Err("full"), 2));
    }
}
