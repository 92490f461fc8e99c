//! A store through a study's history: 100 runs, each uploading the
//! checkpoints of a 1.5M-step run (15 incremental 5.8 MB replay chunks, nets
//! and state; synthetic bytes of the real sizes) and then succeeding, with
//! 10,000 training records and traces each. Reports the store's bytes
//! after (goal: under 500 MB), `du`, and the wall time of `pareto --data`
//! (goal: under 200 ms) and `status --data` (goal: under 100 ms).
//!
//! Then a store whose runs are all still open, holding every checkpoint,
//! against one with the same results and none: opening the store and
//! answering queries must not cost more with the checkpoints' bytes.
//!
//! Run: `cargo bench -p coordinator --bench lifecycle` (about 10 GB are
//! written and deleted on the way, and while sled keeps the blob files of
//! deleted values, about 25 GB of disk are taken until the bench removes
//! its directories; `LIFECYCLE_RUNS=N` for fewer runs).

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use coordinator::fixture::{self, Fixture, History};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn walk(p: &Path) -> u64 {
    std::fs::read_dir(p).map_or(0, |d| {
        d.flatten().map(|e| if e.path().is_dir() { walk(&e.path()) } else { e.metadata().map_or(0, |m| m.len()) }).sum()
    })
}

/// Median and max wall ms of `coordinator ARGS --data DIR` over 10 runs.
fn time_cli(dir: &Path, args: &[&str]) -> anyhow::Result<(f64, f64)> {
    let exe = env!("CARGO_BIN_EXE_coordinator");
    let mut wall = Vec::new();
    for _ in 0..10 {
        let t = Instant::now();
        let o = Command::new(exe).args(args).arg("--data").arg(dir).output()?;
        wall.push(t.elapsed().as_secs_f64() * 1e3);
        anyhow::ensure!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    }
    Ok((median(wall.clone()), wall.iter().copied().fold(0.0, f64::max)))
}

fn report(label: &str, dir: &Path) -> anyhow::Result<()> {
    println!("{label}: {:.1} MB on disk", walk(dir) as f64 / 1e6);
    for args in [&["pareto", "--format", "json"][..], &["status"][..]] {
        let (med, max) = time_cli(dir, args)?;
        println!("  `coordinator {} --data DIR`: median {med:.1} ms, max {max:.1} ms (10 runs)", args.join(" "));
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let runs: u64 = std::env::var("LIFECYCLE_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(100);
    let seeds = (runs / 10).max(1);
    let grid = vec![0.0, 0.00025, 0.0005, 0.00075, 0.001, 0.0025, 0.005, 0.0075, 0.01, 0.015];
    let grid: Vec<f64> = grid.into_iter().take(runs.min(10) as usize).collect();
    let n = grid.len() as u64 * seeds;
    let base = std::env::temp_dir().join(format!("lifecycle-bench-{}", std::process::id()));
    let fx = |pending: usize, history: History| Fixture {
        grid: grid.clone(),
        seeds,
        records: 10_000,
        trace_rows: 600,
        pending,
        diverged: 0,
        history,
    };

    let t = Instant::now();
    let done = base.join("finished");
    fixture::write(&done, &fx(0, History::STUDY))?;
    println!(
        "{n} runs through a 1.5M-step checkpoint history, then success: written in {:.0} s",
        t.elapsed().as_secs_f64()
    );
    report("finished runs", &done)?;
    let exe = env!("CARGO_BIN_EXE_coordinator");
    let du = Command::new(exe).args(["du", "--data"]).arg(&done).output()?;
    print!("{}", String::from_utf8_lossy(&du.stdout));
    std::fs::remove_dir_all(&done)?;

    // Open runs keep every checkpoint: how much do they cost the queries?
    let live = base.join("live");
    let t = Instant::now();
    let open = (n as usize / 5).max(1);
    fixture::write(&live, &fx(open, History::STUDY))?;
    println!("{open} of {n} runs open with their checkpoints: written in {:.0} s", t.elapsed().as_secs_f64());
    report("with open runs' checkpoints", &live)?;
    std::fs::remove_dir_all(&live)?;
    let bare = base.join("bare");
    fixture::write(
        &bare,
        &fx(open, History { checkpoints: 1, rows: 1, chunk_bytes: 100, nets_bytes: 10, state_bytes: 10 }),
    )?;
    report("the same runs, checkpoints of a few bytes", &bare)?;
    std::fs::remove_dir_all(&base)?;
    Ok(())
}
