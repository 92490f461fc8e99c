//! Reaching a coordinator, the same way from the `coordinator` client
//! subcommands and from `worker join`: the URL checked, TLS set up for
//! `https://` (a given CA, else the system's roots), and the failures that
//! retrying cannot mend told apart from those it can.

use std::time::Duration;

use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

/// Why an endpoint could not be made.
#[derive(Debug, thiserror::Error)]
pub enum EndpointError {
    /// The URL does not parse.
    #[error("bad coordinator URL `{url}`")]
    Url {
        /// The URL.
        url: String,
        /// Why.
        #[source]
        source: tonic::transport::Error,
    },
    /// A CA was given for a plaintext URL, where it would silently go unused.
    #[error("--tls-ca was given, but `{0}` is not an https:// URL")]
    CaWithoutTls(String),
    /// The TLS settings were refused.
    #[error("TLS configuration")]
    Tls(#[source] tonic::transport::Error),
}

/// How often a client pings an HTTP/2 connection, idle or not, and how
/// long it waits for the answer (our choice). A connection whose packets
/// are dropped (a firewall, a dead switch port) sends no reset: without
/// pings, a call on it waits for TCP to give up, some 15 minutes, while
/// its leases expire. With them, it is found dead within ten seconds, its
/// calls fail and are retried on a new connection. A ping is a few bytes:
/// a thousand workers' two connections make 400 a second.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(5);
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(5);

/// The longest a worker's lease calls (register, heartbeat, lease,
/// complete, fail, release) may take before they fail and are retried
/// (our choice): far above a completion's, well below a lease's default.
pub const CALL_TIMEOUT: Duration = Duration::from_secs(30);

/// The endpoint of the coordinator at `url`. An `https://` URL is reached
/// over TLS, trusting `ca_pem` (a PEM CA certificate) when given and the
/// system's roots otherwise. Its connections are pinged
/// ([`KEEPALIVE_INTERVAL`]).
pub fn endpoint(url: &str, ca_pem: Option<&[u8]>) -> Result<Endpoint, EndpointError> {
    // A bare `host:port` is what people type: it means plaintext gRPC.
    let url = &with_scheme(url);
    let endpoint =
        Endpoint::from_shared(url.to_owned()).map_err(|source| EndpointError::Url { url: url.to_owned(), source })?;
    let endpoint = endpoint
        .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
        .keep_alive_timeout(KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true);
    if !url.starts_with("https://") {
        return match ca_pem {
            Some(_) => Err(EndpointError::CaWithoutTls(url.to_owned())),
            None => Ok(endpoint),
        };
    }
    let tls = match ca_pem {
        Some(pem) => ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem)),
        None => ClientTlsConfig::new().with_native_roots(),
    };
    endpoint.tls_config(tls).map_err(EndpointError::Tls)
}

/// A worker's two connections to a coordinator, made lazily (each
/// reconnects by itself after the coordinator restarts).
///
/// Why two: HTTP/2 counts every stream's bytes against one flow-control
/// window per connection, and the coordinator takes checkpoint bytes at
/// its budget (`--checkpoint-mb-per-s`). An upload waiting its turn there
/// leaves a stream window of unread bytes (1 MiB) in its connection's
/// window, which is no larger, and bytes queued in one TCP socket leave in
/// order. On one connection, a worker's heartbeats waited for its
/// upload's next turn: in the load bench with 70 uploads sharing the
/// budget, p99 200 ms and up to 4.5 s (README, "Load"); with more
/// uploads, the wait would outlast the lease.
#[derive(Debug, Clone)]
pub struct Channels {
    /// For the calls that keep and end leases: register, heartbeat,
    /// lease, complete, fail, release.
    pub calls: Channel,
    /// For checkpoint uploads and downloads.
    pub bytes: Channel,
}

impl Channels {
    /// Two connections to `endpoint`; calls on the first time out after
    /// [`CALL_TIMEOUT`] (uploads, on the second, take as long as they take).
    pub fn lazy(endpoint: &Endpoint) -> Self {
        Self { calls: endpoint.clone().timeout(CALL_TIMEOUT).connect_lazy(), bytes: endpoint.connect_lazy() }
    }
}

/// `url`, with `http://` in front if it names no scheme.
pub fn with_scheme(url: &str) -> String {
    if url.contains("://") {
        url.to_owned()
    } else {
        format!("http://{url}")
    }
}

/// Whether a failed connection failed in TLS (an unknown issuer, a name
/// that does not match, a CA used as a server certificate, plaintext
/// spoken to a TLS port): no retry mends it, so it is reported at once.
pub fn is_tls_failure(err: &(dyn std::error::Error + 'static)) -> bool {
    let mut cur = Some(err);
    while let Some(e) = cur {
        if let Some(io) = e.downcast_ref::<std::io::Error>() {
            // tokio-rustls reports handshake and certificate errors so.
            if io.kind() == std::io::ErrorKind::InvalidData {
                return true;
            }
        }
        let text = e.to_string();
        if text.contains("certificate") || text.contains("InvalidCertificate") || text.contains("HandshakeFailure") {
            return true;
        }
        cur = e.source();
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bare_host_and_port_is_plaintext_grpc() {
        assert_eq!(with_scheme("127.0.0.1:50051"), "http://127.0.0.1:50051");
        assert_eq!(with_scheme("https://c.example:443"), "https://c.example:443");
        assert_eq!(endpoint("127.0.0.1:50051", None).unwrap().uri().to_string(), "http://127.0.0.1:50051/");
        let e = endpoint("127.0.0.1:50051", Some(b"pem")).unwrap_err();
        assert!(matches!(&e, EndpointError::CaWithoutTls(u) if u == "http://127.0.0.1:50051"), "{e}");
    }
}
