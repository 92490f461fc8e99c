//! The command line of the `coordinator` binary: every subcommand, its
//! flags and their parsing. Only this binary names clap.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, Parser, Subcommand, ValueEnum};
use coordinator::analysis::stats::Bootstrap;
use coordinator::output::pareto::Format;
use coordinator::rpc::client::Endpoint;

/// Where a client subcommand gets its answers.
#[derive(Args, Debug, Clone)]
pub struct Conn {
    /// Coordinator URL.
    #[arg(long, env = "COORDINATOR_URL", default_value = "http://127.0.0.1:50051")]
    pub coordinator: String,
    /// File holding the bearer token.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Read a stopped coordinator's data directory instead of connecting.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// PEM CA certificate to trust for an https:// coordinator.
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
}

impl Conn {
    /// The coordinator to connect to.
    pub fn endpoint(&self) -> Endpoint {
        Endpoint { url: self.coordinator.clone(), token_file: self.token_file.clone(), tls_ca: self.tls_ca.clone() }
    }
}

/// Output formats of the queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// Aligned text for people.
    Table,
    /// Comma-separated values with a header row.
    Csv,
    /// One JSON document.
    Json,
}

/// Output formats of `export`: rows for a program, never a table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExportFormat {
    /// Comma-separated values with a header row.
    Csv,
    /// One JSON array, an object per run.
    Json,
}

impl From<ExportFormat> for Format {
    fn from(f: ExportFormat) -> Self {
        match f {
            ExportFormat::Csv => Format::Csv,
            ExportFormat::Json => Format::Json,
        }
    }
}

impl From<FormatArg> for Format {
    fn from(f: FormatArg) -> Self {
        match f {
            FormatArg::Table => Format::Table,
            FormatArg::Csv => Format::Csv,
            FormatArg::Json => Format::Json,
        }
    }
}

#[derive(Parser)]
#[command(name = "coordinator", version, about = "Runs and queries (w_j, seed) sweeps")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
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
        /// One JSON array, an object per job.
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
        #[arg(long, value_enum, default_value = "json")]
        format: ExportFormat,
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
        format: FormatArg,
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
        #[arg(long, default_value = "15s", value_parser = proto::cli::parse_duration)]
        lease_ttl: Duration,
        #[command(flatten)]
        boot: BootArgs,
    },
    /// A store's bytes by kind: metadata, records, traces, checkpoints,
    /// replay, final nets, finished runs' checkpoints and orphans.
    Du {
        /// The data directory of a stopped coordinator.
        #[arg(long)]
        data: PathBuf,
    },
    /// Retire the checkpoints of finished runs (keeping their final nets)
    /// and remove orphan files, in a stopped coordinator's store.
    Gc {
        /// The data directory of a stopped coordinator.
        #[arg(long)]
        data: PathBuf,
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
    /// Delete a sweep: its jobs, results and checkpoints. Refused while
    /// its jobs run, unless --force.
    Delete {
        /// The sweep id.
        sweep: String,
        /// Delete even while jobs run (their workers stop).
        #[arg(long)]
        force: bool,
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
pub struct BootArgs {
    /// Bootstrap resamples.
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(1..=10_000_000))]
    pub reps: u64,
    /// Confidence level of the intervals, in (0, 1).
    #[arg(long, default_value_t = 0.95, value_parser = parse_level)]
    pub level: f64,
    /// Seed of the bootstrap resampling.
    #[arg(long, default_value_t = 0)]
    pub boot_seed: u64,
}

impl BootArgs {
    pub fn bootstrap(&self) -> Bootstrap {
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
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// Data directory (sled).
    #[arg(long)]
    pub data: PathBuf,
    /// File holding the bearer token clients must send.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Lease time to live, e.g. 15s or 1500ms.
    #[arg(long, default_value = "15s", value_parser = proto::cli::parse_duration)]
    pub lease_ttl: Duration,
    /// Allow a non-loopback address without a token.
    #[arg(long)]
    pub insecure: bool,
    /// PEM certificate chain: serve TLS (with --tls-key).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
}
