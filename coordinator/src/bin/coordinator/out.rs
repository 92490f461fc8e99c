//! Writing to stdout without `print!`'s panic on a closed pipe: a reader
//! that stops early (`coordinator sweep FILE | head -2`, `jobs | grep -m1`)
//! is not a failure, so a broken pipe ends the output quietly and the
//! command goes on (a local sweep still stores its results and draws its
//! figures) and exits as it would have. Any other write error (a full
//! disk under `export > file`) is one, and is returned.

use std::fmt;
use std::io::{self, Write};
use std::sync::atomic::{AtomicBool, Ordering};

/// Whether stdout's reader has gone: nothing more is written.
static CLOSED: AtomicBool = AtomicBool::new(false);

/// Writes `args` to stdout and flushes, unless its reader has gone.
pub fn write(args: fmt::Arguments<'_>) -> io::Result<()> {
    if CLOSED.load(Ordering::Relaxed) {
        return Ok(());
    }
    let mut out = io::stdout().lock();
    match out.write_fmt(args).and_then(|()| out.flush()) {
        Err(e) if e.kind() == io::ErrorKind::BrokenPipe => {
            CLOSED.store(true, Ordering::Relaxed);
            Ok(())
        }
        other => other,
    }
}

/// `print!` that returns its error (`?`), a closed pipe being none.
macro_rules! out {
    ($($t:tt)*) => { $crate::out::write(format_args!($($t)*))? };
}

/// `println!` that returns its error (`?`), a closed pipe being none.
macro_rules! outln {
    ($($t:tt)*) => { $crate::out::write(format_args!("{}\n", format_args!($($t)*)))? };
}
