//! `coordinator pareto` on a stored sweep of 100 runs (10 weights x 10
//! seeds), each with full training records (10,000 episodes, about what
//! 1.5M training steps give) and traces: the query must answer in under
//! 200 ms. Times the whole CLI process (open the store, read, aggregate
//! with 10,000 bootstrap resamples, print) and the in-process parts.
//!
//! Run: `cargo bench -p coordinator --bench pareto`.

use std::process::Command;
use std::time::Instant;

use coordinator::analysis::aggregate;
use coordinator::analysis::bootstrap::Bootstrap;
use coordinator::fixture::{self, Fixture};
use coordinator::output::report::{self as report, Format};
use coordinator::query::runs::{self as results, Detail};
use coordinator::store::Store;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let dir = std::env::temp_dir().join(format!("pareto-bench-{}", std::process::id()));
    let grid = vec![0.0, 0.00025, 0.0005, 0.00075, 0.001, 0.0025, 0.005, 0.0075, 0.01, 0.015];
    let t = Instant::now();
    let fx = Fixture {
        grid,
        seeds: 10,
        records: 10_000,
        trace_rows: 600,
        pending: 0,
        diverged: 0,
        history: Default::default(),
    };
    let id = fixture::write(&dir, &fx)?;
    let size: u64 = walk(&dir);
    println!(
        "stored 100 runs x 10,000 records in {:.1} s ({:.0} MB on disk)",
        t.elapsed().as_secs_f64(),
        size as f64 / 1e6
    );

    let (mut open, mut read, mut agg) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..10 {
        let t = Instant::now();
        let store = Store::open(&dir)?;
        open.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let data = results::from_store(&store, Some(&id), Detail::Metrics)?;
        read.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let r = aggregate::report(&data.id.0, &data.name, &data.grid, &data.plain_runs(), Bootstrap::default());
        let text = report::pareto(&r, None, Format::Json, &Default::default())?;
        agg.push(t.elapsed().as_secs_f64() * 1e3);
        assert!(text.contains("mergesweep.pareto/1"));
    }
    println!(
        "in process: open store {:.1} ms, read {:.1} ms, aggregate + JSON {:.1} ms (medians of 10)",
        median(open),
        median(read),
        median(agg)
    );

    let exe = env!("CARGO_BIN_EXE_coordinator");
    for format in ["table", "json"] {
        let mut wall = Vec::new();
        for _ in 0..10 {
            let t = Instant::now();
            let o = Command::new(exe).args(["pareto", "--format", format, "--data"]).arg(&dir).output()?;
            wall.push(t.elapsed().as_secs_f64() * 1e3);
            anyhow::ensure!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        }
        println!("`coordinator pareto --format {format} --data DIR`: median {:.1} ms, max {:.1} ms over 10 runs (target 200 ms)", median(wall.clone()), wall.iter().cloned().fold(0.0, f64::max));
    }
    dashboard(exe, &dir, &id.0)?;
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

/// The same store served: the sweep page and the pareto API, each
/// request timed over loopback HTTP/1.1 to its last byte (target 100 ms);
/// the first one aggregates, the rest find the aggregate cached.
fn dashboard(exe: &str, dir: &std::path::Path, id: &str) -> anyhow::Result<()> {
    use std::io::{BufRead, BufReader, Read, Write};
    let mut child = Command::new(exe)
        .args(["serve", "--listen", "127.0.0.1:0", "--data"])
        .arg(dir)
        .env("RUST_LOG", "warn")
        .stderr(std::process::Stdio::piped())
        .spawn()?;
    let mut lines = BufReader::new(child.stderr.take().expect("piped")).lines();
    let addr = lines
        .by_ref()
        .map_while(Result::ok)
        .find_map(|l| l.strip_prefix("listening on ").map(str::to_owned))
        .ok_or_else(|| anyhow::anyhow!("the coordinator announced no address"))?;
    // Keep reading its stderr, so that its writes never meet a closed pipe.
    std::thread::spawn(move || lines.for_each(drop));
    for path in [format!("/sweeps/{id}"), format!("/api/v1/sweeps/{id}/pareto")] {
        let mut wall = Vec::new();
        let mut bytes = 0;
        for _ in 0..10 {
            let t = Instant::now();
            let mut s = std::net::TcpStream::connect(&addr)?;
            write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")?;
            let mut body = Vec::new();
            s.read_to_end(&mut body)?;
            wall.push(t.elapsed().as_secs_f64() * 1e3);
            anyhow::ensure!(
                body.starts_with(b"HTTP/1.1 200"),
                "{path}: {}",
                String::from_utf8_lossy(&body[..80.min(body.len())])
            );
            bytes = body.len();
        }
        // The first request aggregates; the others find it cached.
        let first = wall[0];
        let max = wall[1..].iter().cloned().fold(0.0, f64::max);
        println!(
            "GET {path}: first {first:.1} ms, then median {:.1} ms, max {max:.1} ms over 9 ({} kB; target 100 ms)",
            median(wall[1..].to_vec()),
            bytes / 1000
        );
    }
    child.kill()?;
    child.wait()?;
    Ok(())
}

fn walk(p: &std::path::Path) -> u64 {
    std::fs::read_dir(p).map_or(0, |d| {
        d.flatten().map(|e| if e.path().is_dir() { walk(&e.path()) } else { e.metadata().map_or(0, |m| m.len()) }).sum()
    })
}
