//! The `coordinator` binary: `serve`; `sweep`, the whole product on one
//! machine; and the client subcommands (`submit`, `status`, `jobs`,
//! `cancel`, `health`, and the result queries `pareto`, `export`, `compare`
//! and `plot`), which talk to a running coordinator (`--coordinator URL`, or
//! `COORDINATOR_URL`) or read a stopped one's store (`--data DIR`).

use std::io::IsTerminal;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand};
use coordinator::analysis::aggregate::METRICS;
use coordinator::analysis::stats::{self, Bootstrap};
use coordinator::local_sweep::{self as local, LocalOptions};
use coordinator::output::pareto::{self as report, Format};
use coordinator::output::plot;
use coordinator::output::status as view;
use coordinator::rpc::client::{self, channel, client, read_token, Conn};
use coordinator::rpc::server::{self, Options};
use coordinator::rpc::service::now_ms;
use coordinator::sched::ids::SweepId;
use coordinator::sched::runs::{Detail, SweepData};
use coordinator::sched::scheduler::Coordinator;
use coordinator::sched::store::Store;
use proto::v1 as pb;

#[derive(Parser)]
#[command(name = "coordinator", version, about = "Runs and queries (w_j, seed) sweeps")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the coordinator.
    Serve(ServeArgs),
    /// Validate and submit a sweep file.
    Submit {
        /// The sweep file (TOML).
        file: PathBuf,
        #[command(flatten)]
        conn: Conn,
    },
    /// Jobs by state, progress and workers alive.
    Status {
        /// Only this sweep.
        #[arg(long)]
        sweep: Option<String>,
        /// One JSON object.
        #[arg(long)]
        json: bool,
        /// Redraw every 2 s until every job is final.
        #[arg(long)]
        watch: bool,
        #[command(flatten)]
        conn: Conn,
    },
    /// Every job with its state, attempt, worker and last reason.
    Jobs {
        /// Only this sweep.
        #[arg(long)]
        sweep: Option<String>,
        /// One JSON object.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        conn: Conn,
    },
    /// Every run's metrics, one row per (w_j, seed); unfinished runs have
    /// empty metrics.
    Export {
        /// The sweep (default: the only one stored).
        #[arg(long)]
        sweep: Option<String>,
        /// csv or json.
        #[arg(long, value_enum, default_value = "json")]
        format: Format,
        #[command(flatten)]
        conn: Conn,
    },
    /// The multi-seed results: per-w_j IQMs with bootstrap CIs, the front,
    /// attainment surfaces and hypervolumes.
    Pareto {
        /// The sweep (default: the only one stored).
        #[arg(long)]
        sweep: Option<String>,
        #[arg(long, value_enum, default_value = "table")]
        format: Format,
        #[command(flatten)]
        boot: BootArgs,
        #[command(flatten)]
        conn: Conn,
    },
    /// Mann–Whitney probability that a metric is lower at w_j A than at B:
    /// P(X < Y) + P(X = Y) / 2 over seeds.
    Compare {
        /// The sweep (default: the only one stored).
        #[arg(long)]
        sweep: Option<String>,
        /// A metric name, e.g. avg_jerk or collision_rate.
        #[arg(long, default_value = "avg_jerk")]
        metric: String,
        /// w_j of X.
        a: f64,
        /// w_j of Y.
        b: f64,
        #[command(flatten)]
        conn: Conn,
    },
    /// Draw the sweep's figures as SVG and PNG.
    Plot {
        /// The sweep (default: the only one stored).
        #[arg(long)]
        sweep: Option<String>,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        boot: BootArgs,
        #[command(flatten)]
        conn: Conn,
    },
    /// Run a whole sweep on this machine: a coordinator and in-process
    /// workers. Ctrl-C stops cleanly; running it again resumes.
    Sweep {
        /// The sweep file (TOML).
        file: PathBuf,
        /// Jobs run at once (default: the number of cores).
        #[arg(long)]
        local_workers: Option<usize>,
        /// Data directory: store/, work/ and plots/.
        #[arg(long, default_value = "mergesweep-data")]
        data: PathBuf,
        /// Lease time to live, e.g. 15s.
        #[arg(long, default_value = "15s", value_parser = parse_duration)]
        lease_ttl: Duration,
        #[command(flatten)]
        boot: BootArgs,
    },
    /// The coordinator's event log, oldest first.
    Events {
        /// The data directory of a stopped coordinator.
        #[arg(long)]
        data: PathBuf,
    },
    /// Ask the standard gRPC health service (no token needed).
    Health {
        #[command(flatten)]
        conn: Conn,
    },
    /// Cancel a sweep's open jobs.
    Cancel {
        /// The sweep id.
        sweep: String,
        #[command(flatten)]
        conn: Conn,
    },
}

/// Bootstrap settings of the aggregation.
#[derive(Args)]
struct BootArgs {
    /// Bootstrap resamples.
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(1..=10_000_000))]
    reps: u64,
    /// Confidence level of the intervals, in (0, 1).
    #[arg(long, default_value_t = 0.95, value_parser = parse_level)]
    level: f64,
    /// Seed of the bootstrap resampling.
    #[arg(long, default_value_t = 0)]
    boot_seed: u64,
}

impl BootArgs {
    fn bootstrap(&self) -> Bootstrap {
        Bootstrap { reps: self.reps as usize, level: self.level, seed: self.boot_seed }
    }
}

fn parse_level(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v < 1.0 => Ok(v),
        _ => Err(format!("`{s}` is not a confidence level strictly between 0 and 1")),
    }
}

#[derive(Args)]
struct ServeArgs {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: SocketAddr,
    /// Data directory (sled).
    #[arg(long)]
    data: PathBuf,
    /// File holding the bearer token clients must send.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Lease time to live, e.g. 15s or 1500ms.
    #[arg(long, default_value = "15s", value_parser = parse_duration)]
    lease_ttl: Duration,
    /// Allow a non-loopback address without a token.
    #[arg(long)]
    insecure: bool,
    /// PEM certificate chain: serve TLS (with --tls-key).
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
}

fn parse_duration(s: &str) -> Result<Duration, String> {
    let (num, unit) = s.find(|c: char| !c.is_ascii_digit()).map_or((s, "s"), |i| s.split_at(i));
    let n: u64 = num.parse().map_err(|_| format!("`{s}` is not a duration like 15s or 500ms"))?;
    match unit {
        "ms" => Ok(Duration::from_millis(n)),
        "s" => Ok(Duration::from_secs(n)),
        "m" => Ok(Duration::from_secs(60 * n)),
        _ => Err(format!("`{s}`: unit must be ms, s or m")),
    }
}

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    // The local sweep draws progress bars: log only warnings unless asked.
    let default = if matches!(cli.command, Command::Sweep { .. }) { "warn" } else { "info" };
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_env_filter(log_filter(default))
        .init();
    match run(cli).await {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            let code = e.downcast_ref::<tonic::Status>().map_or(1, |s| match s.code() {
                tonic::Code::InvalidArgument | tonic::Code::NotFound | tonic::Code::Unauthenticated => 2,
                _ => 1,
            });
            ExitCode::from(code)
        }
    }
}

async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Serve(a) => serve(a).await.map(|()| ExitCode::SUCCESS),
        Command::Submit { file, conn } => {
            let text = std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
            let r = client(&conn).await?.submit_sweep(pb::SubmitRequest { sweep_toml: text }).await?.into_inner();
            let what = if r.created { "submitted" } else { "already stored (resubmission is idempotent)" };
            println!("sweep {} {what}: {} jobs", r.sweep_id, r.jobs);
            Ok(ExitCode::SUCCESS)
        }
        Command::Status { sweep, json, watch, conn } => loop {
            let s = status(&conn, sweep.as_deref()).await?;
            if json {
                println!("{}", view::to_json(&s));
            } else {
                print!("{}", view::status_text(&s));
            }
            let open = s.jobs.iter().any(|j| j.state == "queued" || j.state == "leased");
            if !watch || !open {
                return Ok(ExitCode::SUCCESS);
            }
            tokio::time::sleep(Duration::from_secs(2)).await;
        },
        Command::Jobs { sweep, json, conn } => {
            let s = status(&conn, sweep.as_deref()).await?;
            if json {
                println!("{}", view::to_json(&s)["jobs"]);
            } else {
                print!("{}", view::jobs_text(&s));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Export { sweep, format, conn } => {
            let data = client::sweep_data(&conn, sweep.map(SweepId).as_ref(), Detail::Metrics).await?;
            print!("{}", report::export(&data, format)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Pareto { sweep, format, boot, conn } => {
            let data = client::sweep_data(&conn, sweep.map(SweepId).as_ref(), Detail::Metrics).await?;
            print!("{}", report::pareto(&aggregate(&data, &boot), format)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Compare { sweep, metric, a, b, conn } => {
            let Some(read) = METRICS.iter().find(|(n, _)| *n == metric).map(|(_, f)| *f) else {
                let names: Vec<&str> = METRICS.iter().map(|(n, _)| *n).collect();
                bail!("unknown metric `{metric}`; one of: {}", names.join(", "));
            };
            let data = client::sweep_data(&conn, sweep.map(SweepId).as_ref(), Detail::Metrics).await?;
            let sample = |w: f64| -> anyhow::Result<Vec<f64>> {
                if !data.grid.contains(&w) {
                    bail!("w_j {w} is not in sweep {} (grid: {:?})", data.id, data.grid);
                }
                Ok(data
                    .runs
                    .iter()
                    .filter(|r| r.run.w_j == w)
                    .filter_map(|r| r.run.metrics.as_ref().map(read))
                    .collect())
            };
            let (x, y) = (sample(a)?, sample(b)?);
            let p = stats::prob_less(&x, &y).context("both weights need at least one finished run")?;
            println!("P({metric} at w_j {a} < at w_j {b}) = {p:.3} over {} x {} seeds", x.len(), y.len());
            Ok(ExitCode::SUCCESS)
        }
        Command::Plot { sweep, out, boot, conn } => {
            let data = client::sweep_data(&conn, sweep.map(SweepId).as_ref(), Detail::Full).await?;
            for f in plot::plot_all(&data, &aggregate(&data, &boot), &out)? {
                println!("{}", f.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Sweep { file, local_workers, data, lease_ttl, boot } => {
            local_sweep(&file, local_workers, &data, lease_ttl, &boot).await
        }
        Command::Events { data } => {
            let store = Store::open(&data).with_context(|| format!("opening data directory {}", data.display()))?;
            for e in store.events()? {
                println!("{e}");
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Health { conn } => {
            let mut client = tonic_health::pb::health_client::HealthClient::new(channel(&conn).await?);
            let service = "mergesweep.v1.Coordinator".to_owned();
            let r = client.check(tonic_health::pb::HealthCheckRequest { service }).await?.into_inner();
            let status = tonic_health::pb::health_check_response::ServingStatus::try_from(r.status)
                .map_or("UNKNOWN", |s| s.as_str_name());
            println!("{status}");
            Ok(ExitCode::SUCCESS)
        }
        Command::Cancel { sweep, conn } => {
            client(&conn).await?.cancel_sweep(pb::CancelRequest { sweep_id: sweep.clone() }).await?;
            println!("sweep {sweep} cancelled");
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn aggregate(data: &SweepData, boot: &BootArgs) -> coordinator::analysis::aggregate::Report {
    coordinator::analysis::aggregate::report(&data.id.0, &data.name, &data.grid, &data.plain_runs(), boot.bootstrap())
}

async fn local_sweep(
    file: &Path,
    workers: Option<usize>,
    data: &Path,
    lease_ttl: Duration,
    boot: &BootArgs,
) -> anyhow::Result<ExitCode> {
    let text = std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    let workers = match workers {
        Some(0) => bail!("--local-workers must be at least 1"),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let opts = LocalOptions {
        data: data.to_owned(),
        workers,
        lease_ttl_ms: (lease_ttl.as_millis() as u64).max(100),
        progress: true,
    };
    let stop = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let outcome = local::run_local(&text, &opts, stop).await?;
    let runs = outcome.results;
    let report = aggregate(&runs, boot);
    print!("{}", report::pareto_table(&report));
    let out = data.join("plots");
    let files = plot::plot_all(&runs, &report, &out)?;
    eprintln!("{} figures in {}", files.len() / 2, out.display());
    if outcome.complete {
        Ok(ExitCode::SUCCESS)
    } else {
        eprintln!("interrupted: run the same command again to resume");
        Ok(ExitCode::from(130))
    }
}

async fn serve(a: ServeArgs) -> anyhow::Result<()> {
    let token = read_token(&a.token_file)?;
    if !a.listen.ip().is_loopback() && token.is_none() && !a.insecure {
        bail!("refusing to serve on non-loopback {} without --token-file (pass --insecure to override)", a.listen);
    }
    let ttl = a.lease_ttl.as_millis() as u64;
    if ttl < 100 {
        bail!("--lease-ttl must be at least 100ms");
    }
    let store = Store::open(&a.data).with_context(|| format!("opening data directory {}", a.data.display()))?;
    let state = Arc::new(Coordinator::open(store, ttl, now_ms())?);
    let listener = tokio::net::TcpListener::bind(a.listen).await.with_context(|| format!("binding {}", a.listen))?;
    // Tests and scripts read the bound address (useful with port 0).
    tracing::info!(addr = %listener.local_addr()?, data = %a.data.display(), "coordinator listening");
    eprintln!("listening on {}", listener.local_addr()?);
    let shutdown = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(c), Some(k)) => Some((
            std::fs::read(c).with_context(|| format!("reading --tls-cert {}", c.display()))?,
            std::fs::read(k).with_context(|| format!("reading --tls-key {}", k.display()))?,
        )),
        _ => None,
    };
    let opts = Options { token, heartbeat_ms: (ttl / 3).max(50), tls };
    server::run(listener, state, opts, shutdown).await
}

async fn status(conn: &Conn, sweep: Option<&str>) -> anyhow::Result<pb::StatusResponse> {
    if let Some(dir) = &conn.data {
        let store = Store::open(dir).with_context(|| format!("opening data directory {}", dir.display()))?;
        return Ok(view::from_store(&store, sweep.map(SweepId::from).as_ref())?);
    }
    let req = pb::StatusRequest { sweep_id: sweep.unwrap_or_default().to_owned() };
    Ok(client(conn).await?.status(req).await?.into_inner())
}

/// `RUST_LOG` if set and non-empty, else `default`.
fn log_filter(default: &str) -> tracing_subscriber::EnvFilter {
    match std::env::var("RUST_LOG") {
        Ok(s) if !s.trim().is_empty() => tracing_subscriber::EnvFilter::new(s),
        _ => tracing_subscriber::EnvFilter::new(default),
    }
}
