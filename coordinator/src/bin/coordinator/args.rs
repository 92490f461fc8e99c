//! The command line of the `coordinator` binary: every subcommand, its
//! flags and their parsing. Only this binary names clap.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, Parser, Subcommand, ValueEnum};
use coordinator::analysis::bootstrap::Bootstrap;
use coordinator::output::report::{Format, UnknownMetric};
use coordinator::rpc::client::Endpoint;
use coordinator::rpc::intake;

/// A metric's name, checked against the metric table.
/// A loopback socket address: a local sweep serves no token, so it
/// listens for this machine alone.
fn loopback(s: &str) -> Result<std::net::SocketAddr, String> {
    let addr: std::net::SocketAddr =
        s.parse().map_err(|_| format!("`{s}` is not an address such as 127.0.0.1:8080 or [::1]:8080"))?;
    if !addr.ip().is_loopback() {
        return Err(format!(
            "`{s}` is not a loopback address: a local sweep has no token, so it listens on this machine alone \
             (use `coordinator serve --token-file` to serve others)"
        ));
    }
    Ok(addr)
}

/// `A,B`: two setting group indices.
fn group_pair(s: &str) -> Result<(usize, usize), String> {
    let bad = || format!("`{s}` is not two group numbers A,B (such as 1,0)");
    let (a, b) = s.split_once(',').ok_or_else(bad)?;
    let (a, b) = (a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?);
    if a == b {
        return Err(format!("`{s}` names one group twice"));
    }
    Ok((a, b))
}

fn metric_name(s: &str) -> Result<&'static str, UnknownMetric> {
    sim_core::metric(s).map(|m| m.name).ok_or_else(|| UnknownMetric(s.to_owned()))
}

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
    #[command(
        after_help = "Examples:\n  coordinator serve --data data\n  coordinator serve --listen 0.0.0.0:50051 --data data --token-file token \\\n    --tls-cert cert.pem --tls-key key.pem\n\nEnvironment: RUST_LOG (log filter, default info)."
    )]
    Serve(ServeArgs),
    /// Validate and submit a sweep file. A file whose `name` a stored
    /// sweep has revises that sweep: runs both hold keep their results,
    /// new runs are queued, and runs it lacks drop out of its views.
    #[command(
        after_help = "Examples:\n  coordinator submit examples/paper.toml --coordinator http://10.0.0.5:50051 --token-file token\n  COORDINATOR_URL=10.0.0.5:50051 coordinator submit my-sweep.toml"
    )]
    Submit {
        /// The sweep file (TOML).
        file: PathBuf,
        /// Allow a revision that changes what the sweep's runs are (its
        /// budgets, [ddpg] or [env]): its old runs drop out of its views.
        #[arg(long)]
        new_revision: bool,
        #[command(flatten)]
        conn: Conn,
    },
    /// Jobs by state, progress and workers alive.
    #[command(
        after_help = "Examples:\n  coordinator status --watch\n  coordinator status --sweep 8f123ea80d91 --json --coordinator 10.0.0.5:50051\n  coordinator status --data mergesweep-data"
    )]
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
    #[command(
        after_help = "Examples:\n  coordinator jobs --sweep 8f123ea80d91\n  coordinator jobs --json --data mergesweep-data > jobs.json"
    )]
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
    #[command(
        after_help = "Examples:\n  coordinator export --format csv --data mergesweep-data > runs.csv\n  coordinator export --sweep 8f123ea80d91 --coordinator 10.0.0.5:50051"
    )]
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
    #[command(
        after_help = "Examples:\n  coordinator pareto --data mergesweep-data\n  coordinator pareto --metrics collision_rate,avg_jerk,stop_rate --width 120 --data mergesweep-data\n  coordinator pareto --format json --reps 2000 --coordinator 10.0.0.5:50051\n\nEnvironment: COORDINATOR_URL (as --coordinator), COLUMNS (the table's width on a terminal, before asking the terminal)."
    )]
    Pareto {
        /// The sweep (default: the only one stored).
        #[arg(long)]
        sweep: Option<String>,
        #[arg(long, value_enum, default_value = "table")]
        format: FormatArg,
        /// The table's metric columns, comma-separated, in order (default:
        /// collision_rate,avg_jerk,success_rate,avg_accel,avg_velocity).
        /// CSV and JSON always carry every metric.
        #[arg(long, value_delimiter = ',', value_parser = metric_name)]
        metrics: Vec<&'static str>,
        /// The table's widest line; metric columns past it are left out, and
        /// named (default: the terminal's width, or no limit when stdout is
        /// not a terminal).
        #[arg(long, value_parser = clap::value_parser!(u16).range(20..))]
        width: Option<u16>,
        #[command(flatten)]
        boot: BootArgs,
        #[command(flatten)]
        conn: Conn,
    },
    /// Mann–Whitney probability that a metric is lower at w_j A than at B:
    /// P(X < Y) + P(X = Y) / 2 over seeds; or, with --groups, two setting
    /// groups' fronts compared (hypervolume difference with its CI).
    #[command(
        after_help = "Examples:\n  coordinator compare 0 0.00075 --data mergesweep-data\n  coordinator compare --metric collision_rate 0.00075 0.015 --data mergesweep-data\n  coordinator compare --groups 1,0 --data mergesweep-data"
    )]
    Compare {
        /// The sweep (default: the only one stored).
        #[arg(long)]
        sweep: Option<String>,
        /// A metric name, e.g. avg_jerk or collision_rate.
        #[arg(long, default_value = "avg_jerk", value_parser = metric_name)]
        metric: &'static str,
        /// The setting group whose weights are compared, in a sweep with a
        /// [grid] (`pareto` lists them).
        #[arg(long, default_value_t = 0, conflicts_with = "groups")]
        group: usize,
        /// Two setting groups `A,B` of a sweep with a [grid]: A's front
        /// against B's.
        #[arg(long, value_parser = group_pair, conflicts_with_all = ["a", "b"])]
        groups: Option<(usize, usize)>,
        /// w_j of X.
        #[arg(required_unless_present = "groups")]
        a: Option<f64>,
        /// w_j of Y.
        #[arg(required_unless_present = "groups")]
        b: Option<f64>,
        #[command(flatten)]
        boot: BootArgs,
        #[command(flatten)]
        conn: Conn,
    },
    /// Write a succeeded run's final networks (actor, critic and their
    /// targets, as PyTorch-named safetensors) and its metrics.json, from a
    /// running coordinator (`coordinator sweep` prints its URL) or a
    /// stopped one's `--data` directory.
    #[command(
        after_help = "Examples:\n  coordinator download dcefc7a51ac19535 --out nets\n  coordinator download 486c4590f3412e36 --out nets-2 --coordinator 10.0.0.5:50051\n  coordinator download dcefc7a51ac19535 --out nets --data mergesweep-data\n\nA run id is as `jobs` lists it (these two are runs of examples/ci.toml).\n\nIn Python:\n  actor = nn.Sequential(nn.Linear(11, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 1), nn.Tanh())\n  actor.load_state_dict(safetensors.torch.load_file(\"nets/actor.safetensors\"))"
    )]
    Download {
        /// The run: its job id, as `jobs` lists it.
        run: String,
        /// Output directory (made if missing; files in it are replaced).
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        conn: Conn,
    },
    /// Draw the sweep's figures as SVG and PNG.
    #[command(after_help = "Examples:\n  coordinator plot --out figures --data mergesweep-data")]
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
    #[command(
        after_help = "Examples:\n  coordinator sweep examples/quick.toml\n  coordinator sweep examples/paper.toml --local-workers 8 --data paper-data"
    )]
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
        /// Where the local coordinator and its dashboard listen: a loopback
        /// address (it has no token), e.g. 127.0.0.1:8080; port 0 picks one.
        #[arg(long, default_value = "127.0.0.1:0", value_parser = loopback)]
        listen: std::net::SocketAddr,
        /// Where stderr is no terminal (a log file, nohup, a batch job),
        /// a line of progress this often, e.g. 30s; 0s writes none. On a
        /// terminal, progress bars instead.
        #[arg(long, default_value = "30s", value_parser = proto::cli::parse_duration)]
        progress_every: Duration,
        #[command(flatten)]
        boot: BootArgs,
    },
    /// A store's bytes by kind: metadata, records, traces, checkpoints,
    /// replay, final nets, finished runs' checkpoints and orphans.
    #[command(after_help = "Examples:\n  coordinator du --data mergesweep-data")]
    Du {
        /// The data directory of a stopped coordinator.
        #[arg(long)]
        data: PathBuf,
    },
    /// Retire the checkpoints of finished runs (keeping their final nets)
    /// and remove orphan files, in a stopped coordinator's store.
    #[command(after_help = "Examples:\n  coordinator gc --data mergesweep-data")]
    Gc {
        /// The data directory of a stopped coordinator.
        #[arg(long)]
        data: PathBuf,
    },
    /// Upgrade a stopped coordinator's store of an earlier format in place
    /// (`serve` and `sweep` upgrade it on open too); a current one is left
    /// as it is.
    #[command(after_help = "Examples:\n  coordinator migrate --data mergesweep-data")]
    Migrate {
        /// The data directory of a stopped coordinator.
        #[arg(long)]
        data: PathBuf,
    },
    /// The coordinator's event log, oldest first, each with its time (UTC).
    #[command(
        after_help = "Examples:\n  coordinator events --coordinator https://10.0.0.5:50051 --token-file token | tail\n  coordinator events --data mergesweep-data | grep adaptive"
    )]
    Events {
        #[command(flatten)]
        conn: Conn,
    },
    /// Ask the standard gRPC health service (no token needed).
    #[command(after_help = "Examples:\n  coordinator health --coordinator 10.0.0.5:50051")]
    Health {
        #[command(flatten)]
        conn: Conn,
    },
    /// Delete a sweep: its jobs, results and checkpoints. Refused while
    /// its jobs run, unless --force.
    #[command(after_help = "Examples:\n  coordinator delete 8f123ea80d91\n  coordinator delete 8f123ea80d91 --force")]
    Delete {
        /// The sweep id.
        sweep: String,
        /// Delete even while jobs run (their workers stop).
        #[arg(long)]
        force: bool,
        #[command(flatten)]
        conn: Conn,
    },
    /// Queue a sweep's failed and cancelled runs again, with a fresh
    /// attempt budget; they resume from their newest checkpoint.
    #[command(after_help = "Examples:\n  coordinator retry quick\n  coordinator retry 8f123ea80d91 --diverged")]
    Retry {
        /// The sweep: its name, or its id.
        sweep: String,
        /// Retry diverged runs too (a divergence is the seed's result, and
        /// stays unless asked; they start afresh).
        #[arg(long)]
        diverged: bool,
        #[command(flatten)]
        conn: Conn,
    },
    /// Cancel a sweep's open jobs.
    #[command(after_help = "Examples:\n  coordinator cancel 8f123ea80d91")]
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
    /// Checkpoint bytes taken in a second, in MB, over all uploads; 0 is
    /// no limit. Uploads faster than this slowed completions and
    /// heartbeats on a 2-vCPU machine (README, "Load").
    #[arg(long, default_value_t = intake::DEFAULT_MB_PER_S, value_parser = clap::value_parser!(u64).range(0..=intake::MAX_MB_PER_S))]
    pub checkpoint_mb_per_s: u64,
    /// Workers train on this machine too: demote the threads that store
    /// checkpoint bytes by niceness (+10), not to Linux's idle class, which
    /// barely runs while training keeps every CPU busy (docs/design/protocol.md,
    /// "Thread priorities").
    #[arg(long)]
    pub shares_machine: bool,
    /// A host name the dashboard and HTTP API answer to, besides IP
    /// addresses, localhost and this machine's hostname: the name browsers
    /// and Prometheus use (`.example.org` is that domain and its
    /// subdomains, `*` any name). Repeat for more. Other names are refused
    /// (421), which stops DNS rebinding; gRPC is not checked.
    #[arg(long, value_name = "NAME")]
    pub allowed_host: Vec<String>,
    /// Refuse checkpoint bytes (resource_exhausted; the jobs go on) while
    /// the data directory's disk has less than this many MB free, so that
    /// results, which are small, keep landing; 0 is no limit.
    #[arg(long, default_value_t = coordinator::rpc::server::DEFAULT_MIN_FREE_MB)]
    pub min_free_mb: u64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn every_subcommand_has_examples_that_parse() {
        let cli = Cli::command();
        for sub in cli.get_subcommands() {
            let help = sub.get_after_help().map(|h| h.to_string()).unwrap_or_default();
            let examples: Vec<&str> = help
                .lines()
                .skip_while(|l| *l != "Examples:")
                .skip(1)
                .take_while(|l| !l.is_empty())
                .filter(|l| l.starts_with("  coordinator "))
                .collect();
            assert!(!examples.is_empty(), "`coordinator {}` has no examples", sub.get_name());
            for ex in examples {
                // Shell pipes and redirections, and continuation lines, are
                // not the command's own.
                let words: Vec<&str> = ex.split_whitespace().take_while(|w| !matches!(*w, "|" | ">" | "\\")).collect();
                if let Err(e) = Cli::try_parse_from(&words) {
                    panic!("example `{ex}` does not parse: {e}");
                }
            }
        }
    }

    /// `coordinator serve --data d` with `extra`, parsed.
    fn serve(extra: &[&str]) -> Result<ServeArgs, clap::Error> {
        let words = [&["coordinator", "serve", "--data", "d"][..], extra].concat();
        Cli::try_parse_from(words).map(|cli| match cli.command {
            Command::Serve(a) => a,
            _ => unreachable!("parsed as serve"),
        })
    }

    #[test]
    fn the_checkpoint_budget_defaults_and_is_bounded() {
        let budget = |extra: &[&str]| serve(extra).map(|a| a.checkpoint_mb_per_s);
        assert_eq!(budget(&[]).unwrap(), intake::DEFAULT_MB_PER_S);
        assert_eq!(budget(&["--checkpoint-mb-per-s", "0"]).unwrap(), 0);
        assert_eq!(budget(&["--checkpoint-mb-per-s", "250"]).unwrap(), 250);
        for bad in ["1000001", "-1", "fast"] {
            let e = budget(&[&format!("--checkpoint-mb-per-s={bad}")]).unwrap_err().to_string();
            assert!(e.contains("--checkpoint-mb-per-s"), "{bad}: {e}");
        }
    }

    #[test]
    fn a_coordinator_has_its_machine_unless_told_it_shares_it() {
        let shares = |extra: &[&str]| serve(extra).map(|a| a.shares_machine);
        assert!(!shares(&[]).unwrap());
        assert!(shares(&["--shares-machine"]).unwrap());
        assert!(shares(&["--shares-machine=yes"]).is_err(), "a switch takes no value");
    }
}
