//! Which `Host` names the HTTP routes answer ([`AllowedHosts`]): the
//! defence against DNS rebinding. A page on an attacker's site can point
//! its own name at 127.0.0.1 and then read a loopback coordinator as
//! same-origin: the dashboard with its CSRF token, and the forms that
//! cancel sweeps. Its requests still carry the attacker's name in `Host`,
//! so answering only names that cannot be the attacker's ends it: IP
//! literals (a rebinding needs a DNS name), `localhost` and its
//! subdomains, this machine's own hostname, and the names the operator
//! lists with `--allowed-host`. gRPC is not checked: no browser can send
//! it, and workers dial whatever name their cluster gives them.

use std::net::{Ipv4Addr, Ipv6Addr};

use axum::extract::{Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::ApiError;

/// Longest name an allow-list entry may have: a DNS name's.
const MAX_NAME_BYTES: usize = 253;
/// Most characters of a refused `Host` quoted back.
const MAX_QUOTED: usize = 100;

/// The names HTTP requests may carry in `Host`, besides IP literals and
/// `localhost`.
#[derive(Debug, Clone)]
pub struct AllowedHosts {
    /// `--allowed-host '*'`: every name (behind a proxy that checks them).
    any: bool,
    /// Lower-case names; one that starts with `.` is that domain and every
    /// name under it.
    names: Vec<String>,
}

/// Why an `--allowed-host` entry was refused.
#[derive(Debug, thiserror::Error)]
#[error("--allowed-host {entry:?}: {reason}")]
pub struct BadHostEntry {
    entry: String,
    reason: &'static str,
}

impl AllowedHosts {
    /// IP literals, `localhost` and this machine's hostname.
    pub fn defaults() -> Self {
        Self { any: false, names: own_hostname().into_iter().collect() }
    }

    /// The defaults and `extra` (each a DNS name, `.domain` for a domain
    /// and its subdomains, or `*` for any).
    pub fn new(extra: &[String]) -> Result<Self, BadHostEntry> {
        let Self { mut names, mut any } = Self::defaults();
        for e in extra {
            let bad = |reason| BadHostEntry { entry: e.chars().take(MAX_QUOTED).collect(), reason };
            if e == "*" {
                any = true;
                continue;
            }
            let name = e.strip_prefix('.').unwrap_or(e);
            if name.is_empty() || e.len() > MAX_NAME_BYTES {
                return Err(bad("a name has 1 to 253 characters"));
            }
            if !name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'.') {
                return Err(bad("a name has only letters, digits, '-' and '.' (no port, no scheme)"));
            }
            names.push(e.to_ascii_lowercase());
        }
        Ok(Self { any, names })
    }

    /// Whether a request whose `Host` (or `:authority`) is `host` is
    /// answered.
    pub fn allows(&self, host: &str) -> bool {
        if self.any {
            return true;
        }
        let Some(name) = name_of(host) else { return false };
        if name.parse::<Ipv4Addr>().is_ok() || name.parse::<Ipv6Addr>().is_ok() {
            return true;
        }
        let name = name.trim_end_matches('.').to_ascii_lowercase();
        if name == "localhost" || name.ends_with(".localhost") {
            return true;
        }
        self.names.iter().any(|n| match n.strip_prefix('.') {
            Some(domain) => name == domain || name.strip_suffix(domain).is_some_and(|sub| sub.ends_with('.')),
            None => *n == name,
        })
    }
}

/// The name in a `Host` value, without its port; an IPv6 literal without
/// its brackets. None when it is no host at all.
fn name_of(host: &str) -> Option<&str> {
    if let Some(rest) = host.strip_prefix('[') {
        let (ip, after) = rest.split_once(']')?;
        return (after.is_empty() || is_port(after.strip_prefix(':')?)).then_some(ip);
    }
    match host.rsplit_once(':') {
        Some((name, port)) if is_port(port) => Some(name),
        Some(_) => None,
        None => Some(host),
    }
}

fn is_port(s: &str) -> bool {
    !s.is_empty() && s.len() <= 5 && s.bytes().all(|b| b.is_ascii_digit())
}

/// This machine's hostname, lower case, if it has a usable one.
fn own_hostname() -> Option<String> {
    let mut buf = [0u8; 256];
    // SAFETY: gethostname writes at most `buf.len()` bytes into our buffer.
    let ok = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } == 0;
    let end = buf.iter().position(|&b| b == 0)?;
    let name = std::str::from_utf8(&buf[..end]).ok()?.to_ascii_lowercase();
    (ok && !name.is_empty()).then_some(name)
}

/// Refuses an HTTP request whose `Host` is not allowed with 421
/// (Misdirected Request), naming the host and the flag. A request without
/// any host (HTTP/1.0) is no browser's and passes.
pub(super) async fn check(State(hosts): State<std::sync::Arc<AllowedHosts>>, req: Request, next: Next) -> Response {
    let host = req.headers().get(header::HOST).and_then(|v| v.to_str().ok()).map(str::to_owned);
    let host = host.or_else(|| req.uri().authority().map(|a| a.as_str().to_owned()));
    match host {
        Some(h) if !hosts.allows(&h) => {
            let shown: String = h.chars().take(MAX_QUOTED).collect();
            let text = format!(
                "this coordinator does not answer for host {shown:?}: use its IP address or localhost, \
                 or start it with --allowed-host NAME"
            );
            ApiError(StatusCode::MISDIRECTED_REQUEST, text).into_response()
        }
        _ => next.run(req).await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ip_literals_localhost_and_listed_names_pass_and_others_do_not() {
        let h = AllowedHosts::new(&["Coord.Example.org".into(), ".cluster.local".into()]).unwrap();
        for ok in [
            "127.0.0.1",
            "127.0.0.1:50051",
            "10.1.2.3:80",
            "[::1]:50051",
            "[fe80::1]",
            "localhost",
            "LOCALHOST:8080",
            "localhost.",
            "app.localhost:1",
            "coord.example.org:443",
            "coordinator.sweeps.svc.cluster.local:50051",
            "cluster.local",
        ] {
            assert!(h.allows(ok), "{ok}");
        }
        for refused in [
            "rebind.evil.example:50051",
            "evil.example",
            "example.org",
            "xcoord.example.org",
            "coord.example.org.evil.example",
            "evilcluster.local",
            "localhost.evil.example",
            "127.0.0.1.nip.io",
            "[::1",
            "[::1]x",
            "host:port",
            "",
        ] {
            assert!(!h.allows(refused), "{refused}");
        }
        assert!(AllowedHosts::new(&["*".into()]).unwrap().allows("anything.example"));
    }

    #[test]
    fn an_allow_list_entry_that_is_no_name_is_refused_naming_it() {
        for bad in ["", ".", "host:8080", "https://host", "a b", &"x".repeat(254)] {
            let e = AllowedHosts::new(&[bad.to_owned()]).unwrap_err().to_string();
            assert!(e.starts_with("--allowed-host "), "{e}");
        }
    }

    #[test]
    fn this_machines_hostname_is_allowed() {
        let h = AllowedHosts::new(&[]).unwrap();
        if let Some(own) = own_hostname() {
            assert!(h.allows(&format!("{own}:50051")), "{own}");
        }
        assert!(!h.allows("rebind.evil.example"));
    }
}
