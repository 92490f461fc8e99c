//! The `coordinator` binary: `serve`, and the client subcommands `submit`,
//! `status`, `jobs` and `cancel`, which talk to a running coordinator
//! (`--coordinator URL`, or `COORDINATOR_URL`) or read a stopped one's
//! store (`--data DIR`).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand};
use coordinator::ids::SweepId;
use coordinator::server::{self, Options, MAX_MESSAGE_BYTES};
use coordinator::service::now_ms;
use coordinator::state::Coordinator;
use coordinator::store::Store;
use coordinator::view;
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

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
    /// Every finished run's metrics, one row per (w_j, seed).
    Export {
        /// Only this sweep.
        #[arg(long)]
        sweep: Option<String>,
        /// csv or json.
        #[arg(long, default_value = "json")]
        format: String,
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
    /// Cancel a sweep's open jobs.
    Cancel {
        /// The sweep id.
        sweep: String,
        #[command(flatten)]
        conn: Conn,
    },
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

#[derive(Args)]
struct Conn {
    /// Coordinator URL.
    #[arg(long, env = "COORDINATOR_URL", default_value = "http://127.0.0.1:50051")]
    coordinator: String,
    /// File holding the bearer token.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Read a stopped coordinator's data directory instead of connecting.
    #[arg(long)]
    data: Option<PathBuf>,
    /// PEM CA certificate to trust for an https:// coordinator.
    #[arg(long)]
    tls_ca: Option<PathBuf>,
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

fn read_token(path: &Option<PathBuf>) -> anyhow::Result<Option<String>> {
    let Some(p) = path else { return Ok(None) };
    let t = std::fs::read_to_string(p).with_context(|| format!("reading token file {}", p.display()))?;
    let t = t.trim().to_owned();
    if t.is_empty() {
        bail!("token file {} is empty", p.display());
    }
    Ok(Some(t))
}

#[tokio::main]
async fn main() -> ExitCode {
    tracing_subscriber::fmt().with_writer(std::io::stderr).with_env_filter(log_filter()).init();
    match run(Cli::parse()).await {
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
        Command::Export { sweep, format, data } => {
            let store = Store::open(&data).with_context(|| format!("opening data directory {}", data.display()))?;
            print!("{}", view::export(&store, sweep.map(SweepId).as_ref(), &format)?);
            Ok(ExitCode::SUCCESS)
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

type Client = CoordinatorClient<InterceptedService<Channel, BearerToken>>;

/// Adds the bearer token to every request.
#[derive(Clone)]
struct BearerToken(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for BearerToken {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(t) = &self.0 {
            req.metadata_mut().insert("authorization", t.clone());
        }
        Ok(req)
    }
}

async fn client(conn: &Conn) -> anyhow::Result<Client> {
    let token = read_token(&conn.token_file)?
        .map(|t| format!("Bearer {t}").parse())
        .transpose()
        .context("token is not a valid header value")?;
    Ok(CoordinatorClient::with_interceptor(channel(conn).await?, BearerToken(token))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

async fn channel(conn: &Conn) -> anyhow::Result<Channel> {
    if conn.data.is_some() {
        bail!("this command needs a running coordinator; --data only reads status and jobs");
    }
    let mut endpoint = Channel::from_shared(conn.coordinator.clone())
        .with_context(|| format!("bad coordinator URL `{}`", conn.coordinator))?;
    if let Some(ca) = &conn.tls_ca {
        let pem = std::fs::read(ca).with_context(|| format!("reading --tls-ca {}", ca.display()))?;
        let tls = tonic::transport::ClientTlsConfig::new().ca_certificate(tonic::transport::Certificate::from_pem(pem));
        endpoint = endpoint.tls_config(tls).context("TLS configuration")?;
    }
    endpoint.connect().await.with_context(|| format!("connecting to {}", conn.coordinator))
}

async fn status(conn: &Conn, sweep: Option<&str>) -> anyhow::Result<pb::StatusResponse> {
    if let Some(dir) = &conn.data {
        let store = Store::open(dir).with_context(|| format!("opening data directory {}", dir.display()))?;
        return Ok(view::from_store(&store, sweep.map(SweepId::from).as_ref())?);
    }
    let req = pb::StatusRequest { sweep_id: sweep.unwrap_or_default().to_owned() };
    Ok(client(conn).await?.status(req).await?.into_inner())
}

/// `RUST_LOG` if set and non-empty, else `info`.
fn log_filter() -> tracing_subscriber::EnvFilter {
    match std::env::var("RUST_LOG") {
        Ok(s) if !s.trim().is_empty() => tracing_subscriber::EnvFilter::new(s),
        _ => tracing_subscriber::EnvFilter::new("info"),
    }
}
