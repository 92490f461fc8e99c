//! The client side of the user subcommands: connecting to a coordinator
//! (bearer token and TLS), and fetching a status snapshot or a sweep's runs
//! over gRPC, converted to the same domain types a store read gives.

use std::path::PathBuf;

use proto::auth::{BearerToken, InvalidToken, TokenFileError};
use proto::v1 as pb;
use proto::v1::coordinator_client::CoordinatorClient;
use tonic::transport::Channel;

use super::convert;
use crate::error::CoordError;
use crate::model::ids::{JobId, SweepId};
use crate::output::explain::Fault;
use crate::query::runs::{Detail, SweepData};
use crate::query::snapshot::Snapshot;
use crate::sched::requests::Submitted;
use crate::sched::scheduler::Retried;
use crate::store::Event;

/// Where a coordinator is and how to reach it.
#[derive(Debug, Clone)]
pub struct Endpoint {
    /// Its URL, `http://` or `https://`.
    pub url: String,
    /// File holding the bearer token, if it wants one.
    pub token_file: Option<PathBuf>,
    /// PEM CA certificate to trust for an `https://` coordinator.
    pub tls_ca: Option<PathBuf>,
}

/// Why a client request failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The token file was refused.
    #[error(transparent)]
    TokenFile(#[from] TokenFileError),
    /// The token cannot be sent.
    #[error("reading --token-file")]
    Token(#[source] InvalidToken),
    /// The URL or the TLS settings were refused.
    #[error(transparent)]
    Endpoint(#[from] proto::endpoint::EndpointError),
    /// The CA file could not be read.
    #[error("reading --tls-ca {}", path.display())]
    Ca {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// No connection.
    #[error("connecting to {url}")]
    Connect {
        /// The URL.
        url: String,
        /// Why.
        #[source]
        source: tonic::transport::Error,
    },
    /// The coordinator refused the request: its message as it wrote it
    /// (tonic's own display escapes newlines and quotes it), after its code
    /// where the code says more than the message (the coordinator is
    /// unavailable, the token was refused); a refusal of what was asked
    /// (a bad sweep file, an unknown run) is its message alone.
    #[error("{}", rpc_text(.0))]
    Rpc(tonic::Status),
    /// The answer does not convert.
    #[error(transparent)]
    Answer(#[from] CoordError),
    /// A file stream was cut short or passed its limit.
    #[error("the run's files arrived damaged")]
    Chunks(#[from] proto::ChunkError),
}

fn rpc_text(s: &tonic::Status) -> String {
    use tonic::Code::*;
    match s.code() {
        InvalidArgument | NotFound | AlreadyExists | FailedPrecondition | OutOfRange if !s.message().is_empty() => {
            s.message().to_owned()
        }
        code => format!("{}: {}", code.description(), s.message()),
    }
}

impl From<tonic::Status> for ClientError {
    fn from(s: tonic::Status) -> Self {
        Self::Rpc(s)
    }
}

/// A gRPC client that sends the bearer token.
pub type Client = proto::auth::Client<Channel>;

/// A channel to the coordinator at `ep`, TLS included.
pub async fn channel(ep: &Endpoint) -> Result<Channel, ClientError> {
    let ca = match &ep.tls_ca {
        Some(path) => Some(std::fs::read(path).map_err(|source| ClientError::Ca { path: path.clone(), source })?),
        None => None,
    };
    let endpoint = proto::endpoint::endpoint(&ep.url, ca.as_deref())?;
    endpoint.connect().await.map_err(|source| ClientError::Connect { url: ep.url.clone(), source })
}

/// Connects to the coordinator at `ep`, with its token.
pub async fn connect(ep: &Endpoint) -> Result<Client, ClientError> {
    let token = ep.token_file.as_deref().map(proto::auth::read_token_file).transpose()?;
    let token = BearerToken::new(token.as_deref()).map_err(ClientError::Token)?;
    Ok(CoordinatorClient::with_interceptor(channel(ep).await?, token)
        .max_decoding_message_size(proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(proto::MAX_MESSAGE_BYTES))
}

/// A status snapshot, optionally of one sweep, gathered page by page. The
/// server pages in its listing order (a sweep's grid order), so a page
/// token is an opaque place in it: pages advance while each token is new
/// and each page holds jobs.
pub async fn status(client: &mut Client, sweep: Option<&SweepId>) -> Result<Snapshot, ClientError> {
    let sweep_id = sweep.map(|s| s.0.clone()).unwrap_or_default();
    let mut all = status_page(client, &sweep_id, String::new()).await?;
    let mut seen = std::collections::HashSet::new();
    while let Some(after) = all.next_page.take() {
        if !seen.insert(after.clone()) {
            return Err(ClientError::Rpc(tonic::Status::internal("status pages do not advance")));
        }
        let page = status_page(client, &sweep_id, after.0.clone()).await?;
        if page.jobs.is_empty() && page.next_page.is_some() {
            return Err(ClientError::Rpc(tonic::Status::internal("status pages do not advance")));
        }
        all.jobs.extend(page.jobs);
        (all.workers_alive, all.eta_seconds, all.next_page) = (page.workers_alive, page.eta_seconds, page.next_page);
    }
    Ok(all)
}

async fn status_page(client: &mut Client, sweep_id: &str, page_token: String) -> Result<Snapshot, ClientError> {
    let req = pb::StatusRequest { sweep_id: sweep_id.to_owned(), page_token, page_size: 0 };
    Ok(convert::status_from_pb(client.status(req).await?.into_inner())?)
}

/// Deletes a sweep; returns the jobs removed.
pub async fn delete(client: &mut Client, sweep: &SweepId, force: bool) -> Result<usize, ClientError> {
    let r = client.delete_sweep(pb::DeleteRequest { sweep_id: sweep.0.clone(), force }).await?.into_inner();
    Ok(r.jobs as usize)
}

/// A sweep's runs over the `Results` RPC.
pub async fn sweep_data(
    client: &mut Client,
    sweep: Option<&SweepId>,
    detail: Detail,
) -> Result<SweepData, ClientError> {
    let req =
        pb::ResultsRequest { sweep_id: sweep.map(|s| s.0.clone()).unwrap_or_default(), full: detail == Detail::Full };
    let mut stream = client.results(req).await?.into_inner();
    let mut msgs = Vec::new();
    while let Some(m) = stream.message().await? {
        msgs.push(m);
    }
    Ok(convert::runs_from_pb(msgs)?)
}

/// A succeeded run's files (final networks and metrics.json) over the
/// `DownloadRun` RPC, at most [`proto::MAX_CHECKPOINT_BYTES`] in all.
pub async fn run_files(client: &mut Client, job: &JobId) -> Result<Vec<(String, Vec<u8>)>, ClientError> {
    let mut stream = client.download_run(pb::DownloadRunRequest { job_id: job.0.clone() }).await?.into_inner();
    let mut chunks = proto::ChunkAssembler::new(proto::MAX_CHECKPOINT_BYTES);
    while let Some(chunk) = stream.message().await? {
        chunks.push(chunk)?;
    }
    Ok(chunks.finish()?.files)
}

/// Submits a sweep file's text; `new_revision` allows a revision of the
/// stored sweep of its name that changes what its runs are.
pub async fn submit(client: &mut Client, toml_text: String, new_revision: bool) -> Result<Submitted, ClientError> {
    let r = client.submit_sweep(pb::SubmitRequest { sweep_toml: toml_text, new_revision }).await?.into_inner();
    Ok(convert::submitted_from_pb(r))
}

/// Queues the failed and cancelled runs (and diverged ones, if
/// `diverged`) of the sweep `sweep` names (id or name) again.
pub async fn retry(client: &mut Client, sweep: &str, diverged: bool) -> Result<(SweepId, Retried), ClientError> {
    let r = client.retry_sweep(pb::RetryRequest { sweep: sweep.to_owned(), diverged }).await?.into_inner();
    Ok((SweepId(r.sweep_id.clone()), convert::retried_from_pb(&r)))
}

/// Cancels a sweep's open jobs.
pub async fn cancel(client: &mut Client, sweep: &SweepId) -> Result<(), ClientError> {
    client.cancel_sweep(pb::CancelRequest { sweep_id: sweep.0.clone() }).await?;
    Ok(())
}

/// The whole event log over the `Events` RPC, a page at a time, oldest
/// first.
pub async fn events(client: &mut Client) -> Result<Vec<Event>, ClientError> {
    let mut all: Vec<Event> = Vec::new();
    loop {
        let since = all.last().map(|e| e.id);
        let r = client.events(pb::EventsRequest { since, limit: 0 }).await?.into_inner();
        let (page, more) = convert::events_from_pb(r);
        let empty = page.is_empty();
        all.extend(page);
        if !more || empty {
            return Ok(all);
        }
    }
}

/// The standard health service's answer for the coordinator service, by
/// name (`SERVING`, ...). Needs no token.
pub async fn health(ep: &Endpoint) -> Result<&'static str, ClientError> {
    use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};
    let mut client = HealthClient::new(channel(ep).await?);
    let service = "mergesweep.v1.Coordinator".to_owned();
    let r = client.check(HealthCheckRequest { service }).await?.into_inner();
    Ok(ServingStatus::try_from(r.status).map_or("UNKNOWN", |s| s.as_str_name()))
}

/// What kind of failure `err` is, for [`crate::output::explain`]: a
/// connection refused anywhere in its chain, or a failure in TLS.
pub fn fault(err: &(dyn std::error::Error + 'static)) -> Fault {
    let mut chain = std::iter::successors(Some(err), |e| e.source());
    let refused = chain.any(|e| {
        e.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::ConnectionRefused)
    });
    if refused {
        Fault::Refused
    } else if proto::endpoint::is_tls_failure(err) {
        Fault::Tls
    } else {
        Fault::Other
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("{0}")]
    struct Link(String, #[source] Option<Box<dyn std::error::Error + Send + Sync>>);

    #[test]
    fn a_refusal_says_its_code_and_the_message_as_the_coordinator_wrote_it() {
        let msg = "sweep file: `w_j[1]`\n  |\n6 | w_j = [0.0, -0.015]";
        let e = ClientError::from(tonic::Status::invalid_argument(msg));
        assert_eq!(e.to_string(), msg, "a refusal is its message alone");
        assert!(std::error::Error::source(&e).is_none(), "the status is not said twice");
        let e = ClientError::from(tonic::Status::unauthenticated("bad token"));
        assert_eq!(e.to_string(), "The request does not have valid authentication credentials: bad token");
        let e = ClientError::from(tonic::Status::not_found("unknown sweep `x`"));
        assert_eq!(e.to_string(), "unknown sweep `x`");
    }

    #[test]
    fn a_refused_connection_deep_in_the_chain_and_a_tls_failure_are_told_apart() {
        let io = std::io::Error::new(std::io::ErrorKind::ConnectionRefused, "Connection refused (os error 111)");
        let refused = Link("connecting".into(), Some(Box::new(Link("tcp connect error".into(), Some(Box::new(io))))));
        assert_eq!(fault(&refused), Fault::Refused);
        let tls =
            Link("connecting".into(), Some(Box::new(Link("invalid peer certificate: UnknownIssuer".into(), None))));
        assert_eq!(fault(&tls), Fault::Tls);
        assert_eq!(fault(&Link("sweep file: w_j[1]".into(), None)), Fault::Other);
    }
}
