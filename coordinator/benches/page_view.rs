//! A sweep page at the 100,000-run limit (issue 45): how long one view
//! takes and how many bytes it is, as a watcher's browser gets it.
//!
//! The sweep is 100 weights x 1,000 seeds, written into a real sled
//! directory (`coordinator::fixture`) with its first 1,000 runs finished
//! (varied metrics, 100 training records each) and the other 99,000
//! queued: a large study being watched early on. The server is the real
//! one, in process, on loopback. Views, each timed to the last byte:
//! - `cold`: the first, which aggregates the finished runs (10,000
//!   bootstrap resamples per metric) and draws the figures;
//! - `full`: later views of the whole page (figures from the cache);
//! - `refresh`: what `live.js` asks every 2 s, naming the figures it shows;
//! - `page 500` and `sorted`: a later page, and the finished runs sorted
//!   by collision rate.
//!
//! `cargo bench -p coordinator --bench page_view -- --bench` (the goal:
//! every view but the cold one under 300 ms and 1 MB).

// The fetch of the load benchmark's dashboards; the rest of it is theirs.
#[allow(dead_code)]
mod load_dashboards;

use std::sync::Arc;
use std::time::Instant;

use coordinator::fixture::{self, Fixture};
use coordinator::model::jobs::now_ms;
use coordinator::rpc::incoming::Limits;
use coordinator::rpc::server::{self, Options};
use coordinator::store::Store;
use coordinator::Scheduler;
use tokio::io::BufReader;
use tokio::net::TcpStream;

/// Views of each kind after the first (`--rounds=N` sets it).
const ROUNDS: usize = 10;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let rounds: usize = std::env::args()
        .find_map(|a| a.strip_prefix("--rounds=").and_then(|n| n.parse().ok()))
        .unwrap_or(ROUNDS)
        .max(1);
    let dir = tempfile::Builder::new().prefix("page-view-").tempdir_in(std::env::temp_dir())?;
    let grid: Vec<f64> = (0..100).map(|i| i as f64 * 0.0002).collect();
    let fx = Fixture {
        grid,
        seeds: 1000,
        records: 100,
        trace_rows: 10,
        pending: 99_000,
        diverged: 0,
        history: Default::default(),
    };
    let t = Instant::now();
    let id = fixture::write(dir.path(), &fx)?.0;
    eprintln!("wrote 100,000 runs (1,000 finished) in {:.1} s", t.elapsed().as_secs_f64());

    let state = Arc::new(Scheduler::open(Store::open(dir.path())?, 15_000, now_ms())?);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?.to_string();
    let opts = Options {
        token: None,
        heartbeat_ms: 1000,
        tls: None,
        limits: Limits::for_this_process(),
        checkpoint_mb_per_s: coordinator::rpc::intake::DEFAULT_MB_PER_S,
        background: coordinator::runtime::priority::Demotion::DEDICATED,
        hosts: coordinator::web::AllowedHosts::defaults(),
        min_free_mb: 0,
    };
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(server::run(listener, state, opts, async {
        let _ = stop_rx.await;
    }));
    let mut conn = BufReader::new(TcpStream::connect(&addr).await?);
    let page = format!("/sweeps/{id}");

    println!("| view | ms (median) | ms (max) | bytes |");
    println!("|---|---|---|---|");
    let (ms, body) = timed(&mut conn, &page, None).await?;
    println!("| cold | {ms:.0} | {ms:.0} | {} |", body.len());
    let tag = load_dashboards::figures_tag(&body).ok_or_else(|| anyhow::anyhow!("no figures tag in the page"))?;
    let views = [
        ("full", page.clone(), None),
        ("refresh", page.clone(), Some(tag.as_str())),
        ("page 500", format!("{page}?page=500"), Some(tag.as_str())),
        ("sorted", format!("{page}?state=succeeded&sort=collision_rate&desc=1"), Some(tag.as_str())),
    ];
    for (name, path, shown) in views {
        let mut times = Vec::with_capacity(rounds);
        let mut bytes = 0;
        for _ in 0..rounds {
            let (ms, body) = timed(&mut conn, &path, shown).await?;
            times.push(ms);
            bytes = bytes.max(body.len());
        }
        times.sort_by(f64::total_cmp);
        println!("| {name} | {:.1} | {:.1} | {bytes} |", times[rounds / 2], times[rounds - 1]);
    }
    let _ = stop_tx.send(());
    let _ = server.await;
    Ok(())
}

/// `GET path` on `conn`, its wall time in ms and its body.
async fn timed(conn: &mut BufReader<TcpStream>, path: &str, tag: Option<&str>) -> anyhow::Result<(f64, Vec<u8>)> {
    let t = Instant::now();
    let (code, body) = load_dashboards::fetch(conn, path, tag).await?;
    anyhow::ensure!(code == 200, "{path}: {code}: {}", String::from_utf8_lossy(&body));
    Ok((t.elapsed().as_secs_f64() * 1000.0, body))
}
