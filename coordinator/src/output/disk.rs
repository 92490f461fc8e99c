//! `coordinator du`, `gc` and `migrate`, for people: a store's bytes by
//! kind, what a collection removed, and what an upgrade rewrote.

use std::path::Path;

use crate::store::{Collected, Upgraded, Usage, FORMAT};

fn mb(bytes: u64) -> String {
    format!("{:.1} MB", bytes as f64 / 1e6)
}

/// The `du` table: one line per kind, then the total and the files on disk.
pub fn du(u: &Usage) -> String {
    let mut out = format!("{:<28} {:>10} {:>12}\n", "kind", "values", "bytes");
    let mut total = 0;
    for (kind, a) in u.kinds() {
        total += a.bytes;
        out += &format!("{kind:<28} {:>10} {:>12}\n", a.values, mb(a.bytes));
    }
    out += &format!("{:<28} {:>10} {:>12}\n", "total stored", "", mb(total));
    out += &format!("{:<28} {:>10} {:>12}\n", "files on disk", "", mb(u.on_disk));
    out += &format!("{:<28} {:>10} {:>12}\n", "  of which checkpoint db", "", mb(u.checkpoints_on_disk));
    if u.finished.values + u.orphans.values > 0 {
        out += "`coordinator gc --data DIR` removes the finished runs' checkpoints and the orphans.\n";
    }
    out
}

/// What `gc` did, in one line.
pub fn collected(c: &Collected) -> String {
    let mut out = format!(
        "retired the checkpoints of {} finished runs; removed {} orphan files ({})",
        c.runs,
        c.orphans.values,
        mb(c.orphans.bytes)
    );
    if let Some(k) = c.compacted {
        out += &format!(
            "; compacted the checkpoint database from {} to {} on disk ({} live)",
            mb(k.before),
            mb(k.after),
            mb(k.copied)
        );
    }
    out
}

/// `coordinator migrate`'s line: what opening `dir` upgraded, if anything.
pub fn upgraded(dir: &Path, done: Option<Upgraded>) -> String {
    let Some(u) = done else {
        return format!("{} is a store of format {FORMAT} already: nothing to do", dir.display());
    };
    let moved = if u.generation { "; moved the checkpoint database into its first generation" } else { "" };
    format!(
        "upgraded {} to format {FORMAT}: split {} results, packed the records of {} runs, moved {} checkpoints of \
         the first layout under attempt 0 and {} checkpoint files into the checkpoint database{moved}",
        dir.display(),
        u.results,
        u.records,
        u.heads,
        u.files
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_upgrade_says_what_it_rewrote_and_a_current_store_says_so() {
        let dir = Path::new("d");
        let u = Upgraded { results: 1, records: 2, heads: 3, files: 4, generation: true };
        assert_eq!(
            upgraded(dir, Some(u)),
            format!(
                "upgraded d to format {FORMAT}: split 1 results, packed the records of 2 runs, moved 3 checkpoints of \
                 the first layout under attempt 0 and 4 checkpoint files into the checkpoint database; moved the \
                 checkpoint database into its first generation"
            )
        );
        assert_eq!(upgraded(dir, None), format!("d is a store of format {FORMAT} already: nothing to do"));
    }
    use crate::store::{Amount, Compacted};

    #[test]
    fn gc_says_what_it_removed_and_compacted() {
        let mut c = Collected { runs: 3, orphans: Amount { values: 2, bytes: 1_500_000 }, compacted: None };
        assert_eq!(collected(&c), "retired the checkpoints of 3 finished runs; removed 2 orphan files (1.5 MB)");
        c.compacted = Some(Compacted { before: 637_500_000, after: 17_000_000, copied: 16_000_000 });
        assert!(
            collected(&c)
                .ends_with("; compacted the checkpoint database from 637.5 MB to 17.0 MB on disk (16.0 MB live)"),
            "{}",
            collected(&c)
        );
    }

    #[test]
    fn du_lists_every_kind_and_totals_them() {
        let u = Usage {
            records: Amount { values: 2, bytes: 3_000_000 },
            orphans: Amount { values: 1, bytes: 500_000 },
            on_disk: 9_000_000,
            ..Default::default()
        };
        let text = du(&u);
        let row = |name: &str| -> Vec<String> {
            let line = text.lines().find(|l| l.starts_with(name)).unwrap_or_else(|| panic!("no {name}: {text}"));
            line[name.len()..].split_whitespace().map(str::to_owned).collect()
        };
        assert_eq!(row("records"), ["2", "3.0", "MB"]);
        assert_eq!(row("orphans"), ["1", "0.5", "MB"]);
        assert_eq!(row("total stored"), ["3.5", "MB"]);
        assert_eq!(row("files on disk"), ["9.0", "MB"]);
        assert_eq!(text.lines().count(), 1 + 8 + 3 + 1, "header, kinds, totals, hint");
        assert!(text.contains("gc"), "orphans point at gc: {text}");
        assert!(!du(&Usage::default()).contains("gc"));
    }
}
