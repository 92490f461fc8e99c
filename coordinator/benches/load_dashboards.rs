//! Open dashboards for the load benchmark (`--dashboards N`): N browsers'
//! worth of live refreshes, each fetching a 100-run study sweep's page
//! every 2 s (what `live.js` does while a sweep has open runs) over its own
//! keep-alive HTTP/1.1 connection, while the simulated workers heartbeat,
//! lease and complete. Like `live.js`, a dashboard names the figures it
//! shows (`X-Mergesweep-Figures`), so that a refresh that finds them
//! current carries the rest of the page alone.
//!
//! The watched sweep is written into the data directory before the server
//! opens it (`coordinator::fixture`: 10 weights x 10 seeds, finished, with
//! varied metrics), so each refresh aggregates 100 runs with 10,000
//! bootstrap resamples, as a real study's page does.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use coordinator::fixture::{self, Fixture};
use tokio::io::{AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;
use tokio::sync::Mutex;

/// Seconds between one dashboard's refreshes (`live.js`).
const REFRESH: Duration = Duration::from_secs(2);

/// What the dashboards saw.
#[derive(Default)]
pub struct Watched {
    /// Wall times of the page fetches, µs, to the last byte.
    pub fetches: Vec<u64>,
    /// Bytes of the largest page (one with the figures).
    pub bytes: usize,
    /// Bytes of every page fetched.
    pub fetched: u64,
    /// Fetches that failed or were not 200.
    pub errors: u64,
}

/// Writes the 100-run sweep the dashboards watch into `dir`; its id.
pub fn store(dir: &Path) -> anyhow::Result<String> {
    let grid = vec![0.0, 0.00025, 0.0005, 0.00075, 0.001, 0.0025, 0.005, 0.0075, 0.01, 0.015];
    let fx = Fixture {
        grid,
        seeds: 10,
        records: 100,
        trace_rows: 100,
        pending: 0,
        diverged: 0,
        history: Default::default(),
    };
    Ok(fixture::write(dir, &fx)?.0)
}

/// The `data-tag` of the figures in a sweep page.
pub fn figures_tag(page: &[u8]) -> Option<String> {
    let text = std::str::from_utf8(page).ok()?;
    let rest = text.split(r#"<div id="figures" data-tag=""#).nth(1)?;
    Some(rest.split('"').next()?.to_owned())
}

/// `GET path` on a kept-alive connection, naming the figures of `tag` as
/// shown: the status line's code and the body.
pub async fn fetch(conn: &mut BufReader<TcpStream>, path: &str, tag: Option<&str>) -> anyhow::Result<(u16, Vec<u8>)> {
    let shown = tag.map(|t| format!("X-Mergesweep-Figures: {t}\r\n")).unwrap_or_default();
    let req = format!("GET {path} HTTP/1.1\r\nHost: localhost\r\n{shown}\r\n");
    conn.get_mut().write_all(req.as_bytes()).await?;
    let mut head = Vec::new();
    while !head.ends_with(b"\r\n\r\n") {
        head.push(conn.read_u8().await?);
        anyhow::ensure!(head.len() < 16 << 10, "an over-long response head");
    }
    let head = String::from_utf8_lossy(&head);
    let code = head.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let length = head
        .lines()
        .find_map(|l| l.to_ascii_lowercase().strip_prefix("content-length:").map(|v| v.trim().to_owned()))
        .and_then(|v| v.parse::<usize>().ok())
        .ok_or_else(|| anyhow::anyhow!("no content-length"))?;
    let mut body = vec![0; length];
    conn.read_exact(&mut body).await?;
    Ok((code, body))
}

/// Starts `n` dashboards on `addr`'s page of sweep `id` until `deadline`.
pub fn spawn(
    n: usize,
    addr: &str,
    id: &str,
    deadline: Instant,
    watched: Arc<Mutex<Watched>>,
) -> Vec<tokio::task::JoinHandle<()>> {
    (0..n)
        .map(|k| {
            let (addr, path, watched) = (addr.to_owned(), format!("/sweeps/{id}"), watched.clone());
            tokio::spawn(async move {
                // Spread the dashboards over one refresh period.
                tokio::time::sleep(REFRESH * k as u32 / n as u32).await;
                let mut mine = Watched::default();
                let mut conn = match TcpStream::connect(&addr).await {
                    Ok(s) => BufReader::new(s),
                    Err(_) => {
                        watched.lock().await.errors += 1;
                        return;
                    }
                };
                let mut tick = tokio::time::interval(REFRESH);
                let mut tag: Option<String> = None;
                while Instant::now() < deadline {
                    tick.tick().await;
                    let t = Instant::now();
                    match fetch(&mut conn, &path, tag.as_deref()).await {
                        Ok((200, body)) => {
                            mine.fetches.push(t.elapsed().as_micros() as u64);
                            mine.bytes = mine.bytes.max(body.len());
                            mine.fetched += body.len() as u64;
                            if !body.windows(13).any(|w| w == b"data-keep=\"1\"") {
                                tag = figures_tag(&body);
                            }
                        }
                        _ => mine.errors += 1,
                    }
                }
                let mut w = watched.lock().await;
                w.fetches.extend(mine.fetches);
                w.bytes = w.bytes.max(mine.bytes);
                w.fetched += mine.fetched;
                w.errors += mine.errors;
            })
        })
        .collect()
}
