//! Client side of the user subcommands: connecting to a coordinator (with
//! its bearer token and TLS), or reading a stopped one's data directory,
//! and fetching a sweep's runs either way.

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::Args;
use proto::auth::BearerToken;
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use tonic::transport::Channel;

use crate::rpc::server::MAX_MESSAGE_BYTES;
use crate::sched::ids::SweepId;
use crate::sched::runs::{self, Detail, SweepData};
use crate::sched::store::Store;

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

/// Reads a bearer token file (trimmed; an empty file is an error).
pub fn read_token(path: &Option<PathBuf>) -> anyhow::Result<Option<String>> {
    let Some(p) = path else { return Ok(None) };
    let t = std::fs::read_to_string(p).with_context(|| format!("reading token file {}", p.display()))?;
    let t = t.trim().to_owned();
    if t.is_empty() {
        bail!("token file {} is empty", p.display());
    }
    Ok(Some(t))
}

/// A gRPC client that sends the bearer token.
pub type Client = proto::auth::Client<Channel>;

/// Connects to the coordinator named by `conn`.
pub async fn client(conn: &Conn) -> anyhow::Result<Client> {
    let token = BearerToken::new(read_token(&conn.token_file)?.as_deref()).context("reading --token-file")?;
    Ok(CoordinatorClient::with_interceptor(channel(conn).await?, token)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// A channel to the coordinator named by `conn`, TLS included.
pub async fn channel(conn: &Conn) -> anyhow::Result<Channel> {
    if conn.data.is_some() {
        bail!("this command needs a running coordinator; --data serves status, jobs, pareto, export, compare and plot");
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

/// Opens the data directory of a stopped coordinator.
pub fn open_store(dir: &std::path::Path) -> anyhow::Result<Store> {
    Store::open(dir).with_context(|| format!("opening data directory {}", dir.display()))
}

/// A sweep's runs, from `--data` or over the `Results` RPC.
pub async fn sweep_data(conn: &Conn, sweep: Option<&SweepId>, detail: Detail) -> anyhow::Result<SweepData> {
    if let Some(dir) = &conn.data {
        return Ok(runs::from_store(&open_store(dir)?, sweep, detail)?);
    }
    let req =
        pb::ResultsRequest { sweep_id: sweep.map(|s| s.0.clone()).unwrap_or_default(), full: detail == Detail::Full };
    let mut stream = client(&Conn { data: None, ..conn.clone() }).await?.results(req).await?.into_inner();
    let mut msgs = Vec::new();
    while let Some(m) = stream.message().await? {
        msgs.push(m);
    }
    Ok(runs::from_pb(msgs)?)
}
