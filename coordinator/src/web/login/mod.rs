//! The dashboard's login and CSRF rules. With a token set, a browser logs
//! in by POSTing the token to `/login` and gets a session cookie of its
//! own ([`sessions`]): HttpOnly, SameSite=Strict, Secure when served over
//! TLS, ended on the server by logging out, by its expiry or by a restart.
//! The token never travels again, nor sits in a URL or a log. Wrong tokens
//! meet a backoff by peer ([`throttle`]). Forms that change something
//! (cancel, log out) carry the session's CSRF token, checked in constant
//! time; without a token, pages are open and the CSRF token is this
//! process's.

use std::net::IpAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::http::{header, HeaderMap};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use crate::model::worker_keys::SessionKey;

mod sessions;
mod throttle;

/// The session cookie's name.
pub const COOKIE: &str = "mergesweep_session";

/// The CSRF token of the forms a request's pages carry.
#[derive(Debug, Clone)]
pub struct Csrf(pub String);

/// What a login attempt came to.
#[derive(Debug)]
pub enum Login {
    /// No token is set: there is nothing to log in to.
    Open,
    /// The token matched: the `Set-Cookie` value of the new session.
    Admitted(String),
    /// A wrong token: the peer now waits before its next try.
    Wrong,
    /// The peer failed recently: not checked, try again after this.
    Wait(Duration),
}

/// The secrets behind sessions and CSRF tokens, and the sessions.
#[derive(Clone)]
pub struct Gate {
    token: Option<Arc<Vec<u8>>>,
    /// The CSRF secret of a tokenless coordinator's pages.
    secret: String,
    tls: bool,
    sessions: Arc<sessions::Sessions>,
    throttle: Arc<throttle::Throttle>,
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
    pub fn new(token: Option<Arc<Vec<u8>>>, tls: bool) -> Self {
        let secret = SessionKey::random().0;
        Self { token, secret, tls, sessions: Default::default(), throttle: Default::default() }
    }

    /// Whether pages need a login.
    pub fn needs_login(&self) -> bool {
        self.token.is_some()
    }

    /// The bearer token the API wants, if any.
    pub fn token(&self) -> Option<&[u8]> {
        self.token.as_deref().map(Vec::as_slice)
    }

    /// Checks `presented` from `peer` against the token, unless the peer
    /// must still wait after failing.
    pub fn login(&self, presented: &str, peer: Option<IpAddr>, now: Instant) -> Login {
        let Some(token) = &self.token else { return Login::Open };
        if let Err(wait) = self.throttle.check(peer, now) {
            return Login::Wait(wait);
        }
        if !bool::from(presented.as_bytes().ct_eq(token)) {
            self.throttle.failed(peer, now);
            return Login::Wrong;
        }
        self.throttle.succeeded(peer);
        let s = self.sessions.open(now);
        let (secure, age) = (if self.tls { "; Secure" } else { "" }, sessions::SESSION_TTL.as_secs());
        Login::Admitted(format!("{COOKIE}={}; Path=/; HttpOnly; SameSite=Strict; Max-Age={age}{secure}", s.id))
    }

    /// Ends the request's session, if it has one; the `Set-Cookie` value
    /// that clears the cookie.
    pub fn logout(&self, headers: &HeaderMap) -> String {
        if let Some(id) = cookie(headers, COOKIE) {
            self.sessions.close(&id);
        }
        let secure = if self.tls { "; Secure" } else { "" };
        format!("{COOKIE}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0{secure}")
    }

    /// The CSRF token of a request that may see the pages: no token is
    /// set, or it carries a live session's cookie. `None`: it may not.
    pub fn admits(&self, headers: &HeaderMap, now: Instant) -> Option<Csrf> {
        if self.token.is_none() {
            return Some(Csrf(digest(&[b"csrf", self.secret.as_bytes()])));
        }
        let id = cookie(headers, COOKIE)?;
        self.sessions.find(&id, now).map(|s| Csrf(s.csrf))
    }
}

impl Csrf {
    /// Whether a form's CSRF token is this one.
    pub fn matches(&self, presented: &str) -> bool {
        same(presented, &self.0)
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

    fn admitted(l: Login) -> String {
        match l {
            Login::Admitted(set) => set,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_login_cookie_admits_until_logout_and_is_neither_the_token_nor_another_login() {
        let g = Gate::new(Some(Arc::new(b"s3cret".to_vec())), true);
        let now = Instant::now();
        let set = admitted(g.login("s3cret", None, now));
        assert!(set.contains("HttpOnly") && set.contains("SameSite=Strict") && set.ends_with("; Secure"), "{set}");
        assert!(set.contains("; Max-Age=43200"), "{set}");
        assert!(!set.contains("s3cret"));
        let value = set.split(';').next().unwrap();
        let csrf = g.admits(&with_cookie(&format!("theme=dark; {value}")), now).unwrap();
        assert!(csrf.matches(&csrf.0) && !csrf.matches("") && !csrf.matches("00"));
        assert!(g.admits(&with_cookie("mergesweep_session=00"), now).is_none());
        assert!(g.admits(&HeaderMap::new(), now).is_none());

        let second = admitted(g.login("s3cret", None, now));
        assert_ne!(second, set, "each login is a session of its own");
        let other_csrf = g.admits(&with_cookie(second.split(';').next().unwrap()), now).unwrap();
        assert_ne!(other_csrf.0, csrf.0, "with its own CSRF token");

        let cleared = g.logout(&with_cookie(value));
        assert!(cleared.contains("Max-Age=0"), "{cleared}");
        assert!(g.admits(&with_cookie(value), now).is_none(), "the old cookie no longer admits");
        assert!(g.admits(&with_cookie(second.split(';').next().unwrap()), now).is_some());
        let restarted = Gate::new(Some(Arc::new(b"s3cret".to_vec())), false);
        assert!(restarted.admits(&with_cookie(value), now).is_none(), "a restart ends sessions");
        assert!(!admitted(restarted.login("s3cret", None, now)).contains("Secure"));
    }

    #[test]
    fn wrong_tokens_meet_a_backoff_during_which_even_the_right_one_waits() {
        let g = Gate::new(Some(Arc::new(b"s3cret".to_vec())), false);
        let (peer, now) = (Some(IpAddr::from([10, 0, 0, 7])), Instant::now());
        assert!(matches!(g.login("guess", peer, now), Login::Wrong));
        assert!(matches!(g.login("s3cret", peer, now), Login::Wait(w) if w == throttle::FIRST_WAIT));
        assert!(matches!(g.login("s3cre", Some(IpAddr::from([10, 0, 0, 8])), now), Login::Wrong), "another peer");
        admitted(g.login("s3cret", peer, now + throttle::FIRST_WAIT));
    }

    #[test]
    fn without_a_token_pages_are_open_with_one_csrf_token_per_process() {
        let g = Gate::new(None, false);
        let now = Instant::now();
        assert!(matches!(g.login("anything", None, now), Login::Open));
        let csrf = g.admits(&HeaderMap::new(), now).unwrap();
        assert!(csrf.matches(&g.admits(&HeaderMap::new(), now).unwrap().0));
        assert!(!csrf.matches("") && !csrf.matches(&Gate::new(None, false).admits(&HeaderMap::new(), now).unwrap().0));
    }
}
