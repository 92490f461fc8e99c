//! Bearer-token authentication: the client side, shared by the
//! `coordinator` client subcommands and `worker join`; the server's check,
//! shared by its gRPC and HTTP routes; and the one rule for token files
//! that both binaries (and `coordinator serve`) apply.

use std::path::{Path, PathBuf};

use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;

/// A coordinator client whose every request carries the token.
pub type Client<T> = crate::v1::coordinator_client::CoordinatorClient<InterceptedService<T, BearerToken>>;

/// Adds `authorization: Bearer <token>` to every request (nothing when
/// there is no token) and, for a registered worker, its session key
/// ([`crate::SESSION_HEADER`]).
#[derive(Clone, Debug, Default)]
pub struct BearerToken {
    token: Option<MetadataValue<Ascii>>,
    session: Option<MetadataValue<Ascii>>,
}

/// The token cannot be sent as an HTTP header value.
#[derive(Debug, thiserror::Error)]
#[error("the token is not a valid header value (printable ASCII only)")]
pub struct InvalidToken;

impl BearerToken {
    /// The interceptor for `token`.
    pub fn new(token: Option<&str>) -> Result<Self, InvalidToken> {
        let token = token.map(|t| format!("Bearer {t}").parse().map_err(|_| InvalidToken)).transpose()?;
        Ok(Self { token, session: None })
    }

    /// The same, also sending the session `key` a worker registered with.
    pub fn with_session(&self, key: &str) -> Result<Self, InvalidToken> {
        let session = Some(key.parse().map_err(|_| InvalidToken)?);
        Ok(Self { token: self.token.clone(), session })
    }
}

impl tonic::service::Interceptor for BearerToken {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(t) = &self.token {
            req.metadata_mut().insert("authorization", t.clone());
        }
        if let Some(k) = &self.session {
            req.metadata_mut().insert(crate::SESSION_HEADER, k.clone());
        }
        Ok(req)
    }
}

/// Why a request's `authorization` header was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Refused {
    /// No `Bearer` token came.
    #[error("missing bearer token (header `authorization: Bearer ...`)")]
    Missing,
    /// Another token came.
    #[error("wrong bearer token")]
    Wrong,
}

/// Checks an `authorization` header's value against the server's token,
/// in constant time.
pub fn check_bearer(authorization: Option<&[u8]>, want: &[u8]) -> Result<(), Refused> {
    use subtle::ConstantTimeEq;
    match authorization.and_then(|v| v.strip_prefix(b"Bearer ")) {
        Some(got) if bool::from(got.ct_eq(want)) => Ok(()),
        Some(_) => Err(Refused::Wrong),
        None => Err(Refused::Missing),
    }
}

/// Why a token file was refused.
#[derive(Debug, thiserror::Error)]
pub enum TokenFileError {
    /// It could not be read.
    #[error("reading token file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// It holds nothing but whitespace: a token that authenticates nobody.
    #[error("token file {} is empty", .0.display())]
    Empty(PathBuf),
    /// It holds what no client could send as a token.
    #[error("token file {}: {reason}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// The longest token file read, in bytes (our choice): a token is a few
/// dozen characters, and `--token-file /dev/zero` must not fill memory.
pub const MAX_TOKEN_FILE_BYTES: u64 = 4096;

/// Reads a bearer token file, trimmed. An empty file, one over
/// [`MAX_TOKEN_FILE_BYTES`], and a token of anything but visible ASCII
/// (what a client can send in a header) are refused, by the server and by
/// every client alike.
pub fn read_token_file(path: &Path) -> Result<String, TokenFileError> {
    use std::io::Read;
    let read = |source| TokenFileError::Read { path: path.to_owned(), source };
    let mut bytes = Vec::new();
    std::fs::File::open(path).and_then(|f| f.take(MAX_TOKEN_FILE_BYTES + 1).read_to_end(&mut bytes)).map_err(read)?;
    let invalid = |reason: String| TokenFileError::Invalid { path: path.to_owned(), reason };
    if bytes.len() as u64 > MAX_TOKEN_FILE_BYTES {
        return Err(invalid(format!("over {MAX_TOKEN_FILE_BYTES} bytes")));
    }
    let text = String::from_utf8(bytes).map_err(|_| invalid("not UTF-8 text".into()))?;
    let token = text.trim();
    if token.is_empty() {
        return Err(TokenFileError::Empty(path.to_owned()));
    }
    if let Some(c) = token.chars().find(|c| !c.is_ascii_graphic()) {
        return Err(invalid(format!("the token holds {c:?}; only visible ASCII characters can be sent")));
    }
    if readable_by_others(path) {
        // As ssh does with keys, but a warning: Kubernetes mounts secrets
        // 0644 unless told otherwise.
        tracing::warn!("token file {} is readable by other users; chmod 600 it", path.display());
    }
    Ok(token.to_owned())
}

/// Whether the group or others may read `path`.
pub fn readable_by_others(path: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(path).is_ok_and(|m| m.permissions().mode() & 0o044 != 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bearer_check_wants_the_scheme_and_the_exact_token() {
        assert_eq!(check_bearer(Some(b"Bearer s3cret"), b"s3cret"), Ok(()));
        assert_eq!(check_bearer(Some(b"Bearer s3cre"), b"s3cret"), Err(Refused::Wrong));
        assert_eq!(check_bearer(Some(b"Bearer s3cret2"), b"s3cret"), Err(Refused::Wrong));
        assert_eq!(check_bearer(Some(b"s3cret"), b"s3cret"), Err(Refused::Missing));
        assert_eq!(check_bearer(Some(b"Basic s3cret"), b"s3cret"), Err(Refused::Missing));
        assert_eq!(check_bearer(None, b"s3cret"), Err(Refused::Missing));
    }

    #[test]
    fn token_files_are_trimmed_and_an_empty_one_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let (good, empty) = (dir.join("good"), dir.join("empty"));
        std::fs::write(&good, "  s3cret\n").unwrap();
        std::fs::write(&empty, " \n\t").unwrap();
        assert_eq!(read_token_file(&good).unwrap(), "s3cret");
        assert!(matches!(read_token_file(&empty), Err(TokenFileError::Empty(_))));
        assert!(matches!(read_token_file(&dir.join("missing")), Err(TokenFileError::Read { .. })));
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&good, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert!(!readable_by_others(&good));
        std::fs::set_permissions(&good, std::fs::Permissions::from_mode(0o644)).unwrap();
        assert!(readable_by_others(&good));
    }

    #[test]
    fn a_token_file_past_its_bound_or_holding_what_no_client_sends_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let file = |name: &str, bytes: &[u8]| {
            let p = tmp.path().join(name);
            std::fs::write(&p, bytes).unwrap();
            p
        };
        let reason = |p: &Path| match read_token_file(p) {
            Err(TokenFileError::Invalid { reason, .. }) => reason,
            other => panic!("{other:?}"),
        };
        // /dev/zero: read no further than the bound.
        assert!(reason(Path::new("/dev/zero")).contains("over 4096 bytes"));
        assert!(reason(&file("long", &[b'a'; 4097])).contains("over 4096 bytes"));
        assert_eq!(read_token_file(&file("edge", &[b'a'; 4096])).unwrap().len(), 4096);
        assert!(reason(&file("latin1", b"s3cr\xe9t")).contains("not UTF-8"));
        assert!(reason(&file("accent", "s3cré".as_bytes())).contains("'é'"));
        assert!(reason(&file("lines", b"s3cret\nmore\n")).contains("'\\n'"));
        assert!(reason(&file("space", b"two words")).contains("' '"));
        // Whatever the file accepts, a client can send.
        for ok in ["s3cret", "A-Za-z0-9._~+/=!#$%&*"] {
            let t = read_token_file(&file("ok", ok.as_bytes())).unwrap();
            assert!(BearerToken::new(Some(&t)).is_ok(), "{t}");
        }
    }
}
