//! The dashboard's login and CSRF rules. With a token set, a browser logs
//! in once by POSTing the token to `/login` and gets a session cookie:
//! HttpOnly, SameSite=Strict, Secure when served over TLS. The cookie is a
//! digest of the token and of a secret this process drew at start, so it
//! is not the token (which never travels again, nor sits in a URL or a
//! log), and a coordinator restart ends every session. Forms that change
//! something (cancel, log out) carry a CSRF token derived the same way
//! from the session, checked in constant time.

use axum::http::{header, HeaderMap};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use crate::model::worker_keys::SessionKey;

/// The session cookie's name.
pub const COOKIE: &str = "mergesweep_session";

/// The secrets behind sessions and CSRF tokens.
#[derive(Clone)]
pub struct Gate {
    token: Option<std::sync::Arc<Vec<u8>>>,
    secret: String,
    tls: bool,
}

/// SHA-256 of `parts`, in hex; the dashboard's figure tags use it too.
pub(super) fn digest(parts: &[&[u8]]) -> String {
    let mut h = Sha256::new();
    for p in parts {
        // Length-prefixed, so no two splits of the same bytes collide.
        h.update((p.len() as u64).to_be_bytes());
        h.update(p);
    }
    crate::model::ids::hex(&h.finalize())
}

fn same(a: &str, b: &str) -> bool {
    bool::from(a.as_bytes().ct_eq(b.as_bytes()))
}

impl Gate {
    /// The gate for `token` (none: pages are open), over TLS or not.
    pub fn new(token: Option<std::sync::Arc<Vec<u8>>>, tls: bool) -> Self {
        Self { token, secret: SessionKey::random().0, tls }
    }

    /// Whether pages need a login.
    pub fn needs_login(&self) -> bool {
        self.token.is_some()
    }

    /// The bearer token the API wants, if any.
    pub fn token(&self) -> Option<&[u8]> {
        self.token.as_deref().map(Vec::as_slice)
    }

    fn session(&self) -> Option<String> {
        self.token.as_ref().map(|t| digest(&[b"session", self.secret.as_bytes(), t]))
    }

    /// Whether `presented` is this coordinator's token.
    pub fn token_matches(&self, presented: &str) -> bool {
        self.token.as_ref().is_some_and(|t| bool::from(presented.as_bytes().ct_eq(t)))
    }

    /// The `Set-Cookie` value that logs a browser in.
    pub fn login_cookie(&self) -> Option<String> {
        let secure = if self.tls { "; Secure" } else { "" };
        self.session().map(|s| format!("{COOKIE}={s}; Path=/; HttpOnly; SameSite=Strict{secure}"))
    }

    /// The `Set-Cookie` value that logs it out.
    pub fn logout_cookie(&self) -> String {
        let secure = if self.tls { "; Secure" } else { "" };
        format!("{COOKIE}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0{secure}")
    }

    /// Whether a request may see the pages: no token is set, or it carries
    /// this process's session cookie.
    pub fn admits(&self, headers: &HeaderMap) -> bool {
        match self.session() {
            None => true,
            Some(want) => cookie(headers, COOKIE).is_some_and(|got| same(&got, &want)),
        }
    }

    /// The CSRF token for pages served to this session.
    pub fn csrf(&self) -> String {
        digest(&[b"csrf", self.secret.as_bytes(), self.session().unwrap_or_default().as_bytes()])
    }

    /// Whether a form's CSRF token is this session's.
    pub fn csrf_ok(&self, presented: &str) -> bool {
        same(presented, &self.csrf())
    }
}

/// The value of cookie `name` in a request.
fn cookie(headers: &HeaderMap, name: &str) -> Option<String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == name)
        .map(|(_, v)| v.to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn with_cookie(v: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::COOKIE, HeaderValue::from_str(v).unwrap());
        h
    }

    #[test]
    fn a_login_cookie_admits_and_is_neither_the_token_nor_another_processes() {
        let g = Gate::new(Some(std::sync::Arc::new(b"s3cret".to_vec())), true);
        let set = g.login_cookie().unwrap();
        assert!(set.contains("HttpOnly") && set.contains("SameSite=Strict") && set.ends_with("; Secure"), "{set}");
        assert!(!set.contains("s3cret"));
        let value = set.split(';').next().unwrap();
        assert!(g.admits(&with_cookie(&format!("theme=dark; {value}"))));
        assert!(!g.admits(&with_cookie("mergesweep_session=00")));
        assert!(!g.admits(&HeaderMap::new()));
        let other = Gate::new(Some(std::sync::Arc::new(b"s3cret".to_vec())), false);
        assert!(!other.admits(&with_cookie(value)), "a restart ends sessions");
        assert!(!other.login_cookie().unwrap().contains("Secure"));
        assert!(g.token_matches("s3cret") && !g.token_matches("s3cre") && !g.token_matches(""));
    }

    #[test]
    fn csrf_tokens_are_per_process_and_checked() {
        let g = Gate::new(None, false);
        assert!(g.admits(&HeaderMap::new()) && g.login_cookie().is_none());
        assert!(g.csrf_ok(&g.csrf()));
        assert!(!g.csrf_ok("") && !g.csrf_ok(&Gate::new(None, false).csrf()));
    }
}
