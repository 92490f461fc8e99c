//! The terminal a table is printed on: how wide it is, so that tables fit
//! it by default.

use std::io::IsTerminal;

/// The width of the terminal on stdout: `COLUMNS` when set to a number,
/// else what the terminal says; `None` when stdout is no terminal (a pipe
/// or a file gets the whole table).
pub fn stdout_columns() -> Option<usize> {
    if !std::io::stdout().is_terminal() {
        return None;
    }
    if let Some(c) = std::env::var("COLUMNS").ok().and_then(|v| v.trim().parse().ok()).filter(|&c: &usize| c > 0) {
        return Some(c);
    }
    let mut size = libc::winsize { ws_row: 0, ws_col: 0, ws_xpixel: 0, ws_ypixel: 0 };
    // SAFETY: TIOCGWINSZ writes one winsize into the struct it is given.
    let rc = unsafe { libc::ioctl(libc::STDOUT_FILENO, libc::TIOCGWINSZ, &mut size) };
    (rc == 0 && size.ws_col > 0).then_some(usize::from(size.ws_col))
}
