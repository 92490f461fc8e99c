//! TLS on the coordinator's one listener, with rustls. Its ALPN offers
//! `h2` and `http/1.1`: gRPC clients get HTTP/2, and HTTP/1.1 clients get
//! the JSON API and the pages (Python's `urllib`, under `pandas.read_csv`,
//! offers `http/1.1` alone). tonic's own TLS offers `h2` alone, and rustls
//! ends a handshake whose client shares no protocol with it, so the
//! handshake is done here, before tonic sees the connection.

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::rustls::{self, ServerConfig};
use tokio_rustls::server::TlsStream;
use tokio_rustls::TlsAcceptor;
use tonic::transport::server::Connected;

use super::conn::{Conn, ConnInfo};

/// Why a certificate and key make no TLS server.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// The certificate file holds no PEM certificate.
    #[error("the TLS certificate file holds no PEM certificate{0}")]
    NoCertificate(String),
    /// The key file holds no PEM private key.
    #[error("the TLS key file holds no PEM private key: {0}")]
    Key(String),
    /// rustls refused the pair (e.g. the key is not the certificate's).
    #[error("the TLS certificate and key make no server identity: {0}")]
    Identity(#[from] rustls::Error),
}

/// A TLS acceptor for a PEM certificate chain and private key.
pub fn acceptor(cert_pem: &[u8], key_pem: &[u8]) -> Result<TlsAcceptor, TlsError> {
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(cert_pem)
        .collect::<Result<_, _>>()
        .map_err(|e| TlsError::NoCertificate(format!(": {e}")))?;
    if certs.is_empty() {
        return Err(TlsError::NoCertificate(String::new()));
    }
    let key = PrivateKeyDer::from_pem_slice(key_pem).map_err(|e| TlsError::Key(e.to_string()))?;
    // The build's one crypto provider (ring), as tonic's clients use.
    let mut config = ServerConfig::builder().with_no_client_auth().with_single_cert(certs, key)?;
    config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(TlsAcceptor::from(Arc::new(config)))
}

/// Completes the handshake on `conn` within `limit` (a client that
/// trickles its hello would otherwise hold a connection slot).
pub async fn handshake(acceptor: &TlsAcceptor, conn: Conn, limit: Duration) -> io::Result<Stream> {
    match tokio::time::timeout(limit, acceptor.accept(conn)).await {
        Ok(Ok(tls)) => Ok(Stream::Tls(Box::new(tls))),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(io::Error::new(io::ErrorKind::TimedOut, "TLS handshake timed out")),
    }
}

/// A connection as tonic serves it: plain, or after a TLS handshake.
pub enum Stream {
    /// Plain TCP.
    Plain(Conn),
    /// TLS over TCP.
    Tls(Box<TlsStream<Conn>>),
}

impl Connected for Stream {
    type ConnectInfo = ConnInfo;
    fn connect_info(&self) -> ConnInfo {
        match self {
            Stream::Plain(c) => c.connect_info(),
            Stream::Tls(t) => t.get_ref().0.connect_info(),
        }
    }
}

impl AsyncRead for Stream {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Stream::Plain(c) => Pin::new(c).poll_read(cx, buf),
            Stream::Tls(t) => Pin::new(t.as_mut()).poll_read(cx, buf),
        }
    }
}

impl AsyncWrite for Stream {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, data: &[u8]) -> Poll<io::Result<usize>> {
        match self.get_mut() {
            Stream::Plain(c) => Pin::new(c).poll_write(cx, data),
            Stream::Tls(t) => Pin::new(t.as_mut()).poll_write(cx, data),
        }
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Stream::Plain(c) => Pin::new(c).poll_flush(cx),
            Stream::Tls(t) => Pin::new(t.as_mut()).poll_flush(cx),
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Stream::Plain(c) => Pin::new(c).poll_shutdown(cx),
            Stream::Tls(t) => Pin::new(t.as_mut()).poll_shutdown(cx),
        }
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        match self.get_mut() {
            Stream::Plain(c) => Pin::new(c).poll_write_vectored(cx, bufs),
            Stream::Tls(t) => Pin::new(t.as_mut()).poll_write_vectored(cx, bufs),
        }
    }

    fn is_write_vectored(&self) -> bool {
        match self {
            Stream::Plain(c) => c.is_write_vectored(),
            Stream::Tls(t) => t.is_write_vectored(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_without_a_certificate_or_key_is_named() {
        let e = acceptor(b"not pem", b"").err().unwrap();
        assert!(matches!(e, TlsError::NoCertificate(_)), "{e}");
        let cert = b"-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n";
        let e = acceptor(cert, b"no key here").err().unwrap();
        assert!(e.to_string().contains("no PEM private key"), "{e}");
    }
}
