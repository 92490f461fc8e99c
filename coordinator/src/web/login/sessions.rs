//! The dashboard's login sessions ([`Sessions`]), held by this process:
//! each login draws a fresh 256-bit session id and its own CSRF token, a
//! session lasts [`SESSION_TTL`], and logging out ends it on the server,
//! so a copied cookie admits no one afterwards. The table keeps at most
//! [`MAX_SESSIONS`]; a login beyond that ends the session nearest its
//! expiry. It is kept by the SHA-256 of each id, so a lookup's timing
//! tells nothing about the ids held. A restart ends every session.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// How long a login lasts (our choice): a working day of watching.
pub const SESSION_TTL: Duration = Duration::from_secs(12 * 3600);
/// Most sessions held at once (our choice): far more browsers than one
/// study has watchers, and a bound on what logins can make the server keep.
pub const MAX_SESSIONS: usize = 1024;

/// One login: the id its cookie carries and the CSRF token of its forms.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Session {
    pub id: String,
    pub csrf: String,
}

struct Held {
    csrf: String,
    expires: Instant,
}

/// The sessions of this process.
#[derive(Default)]
pub struct Sessions {
    held: Mutex<HashMap<[u8; 32], Held>>,
}

fn random_hex() -> String {
    crate::model::ids::hex(&rand::random::<[u8; 32]>())
}

fn key(id: &str) -> [u8; 32] {
    use sha2::{Digest, Sha256};
    Sha256::digest(id.as_bytes()).into()
}

impl Sessions {
    /// A new session, from `now` until [`SESSION_TTL`] later.
    pub fn open(&self, now: Instant) -> Session {
        let s = Session { id: random_hex(), csrf: random_hex() };
        let mut held = self.held.lock().unwrap_or_else(|e| e.into_inner());
        held.retain(|_, h| h.expires > now);
        if held.len() >= MAX_SESSIONS {
            if let Some(oldest) = held.iter().min_by_key(|(_, h)| h.expires).map(|(k, _)| *k) {
                held.remove(&oldest);
            }
        }
        held.insert(key(&s.id), Held { csrf: s.csrf.clone(), expires: now + SESSION_TTL });
        s
    }

    /// The live session whose cookie carries `id`.
    pub fn find(&self, id: &str, now: Instant) -> Option<Session> {
        let held = self.held.lock().unwrap_or_else(|e| e.into_inner());
        let h = held.get(&key(id)).filter(|h| h.expires > now)?;
        Some(Session { id: id.to_owned(), csrf: h.csrf.clone() })
    }

    /// Ends the session whose cookie carries `id`, if any.
    pub fn close(&self, id: &str) {
        self.held.lock().unwrap_or_else(|e| e.into_inner()).remove(&key(id));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_login_is_its_own_session_until_logout_or_expiry() {
        let s = Sessions::default();
        let t0 = Instant::now();
        let (a, b) = (s.open(t0), s.open(t0));
        assert_ne!(a.id, b.id, "every login gets its own cookie");
        assert_ne!(a.csrf, b.csrf);
        assert_eq!((a.id.len(), a.csrf.len()), (64, 64), "256 random bits each");
        assert_eq!(s.find(&a.id, t0).as_ref(), Some(&a));
        s.close(&a.id);
        assert_eq!(s.find(&a.id, t0), None, "logged out: the cookie admits no one");
        assert_eq!(s.find(&b.id, t0).as_ref(), Some(&b), "the other session lives on");
        assert_eq!(s.find(&b.id, t0 + SESSION_TTL - Duration::from_secs(1)).as_ref(), Some(&b));
        assert_eq!(s.find(&b.id, t0 + SESSION_TTL), None, "expired");
        assert_eq!(s.find("", t0), None);
    }

    #[test]
    fn the_table_is_bounded_and_sheds_the_session_nearest_expiry() {
        let s = Sessions::default();
        let t0 = Instant::now();
        let first = s.open(t0);
        let rest: Vec<Session> = (1..=MAX_SESSIONS).map(|i| s.open(t0 + Duration::from_millis(i as u64))).collect();
        assert_eq!(s.held.lock().unwrap().len(), MAX_SESSIONS);
        assert_eq!(s.find(&first.id, t0), None, "the oldest made room");
        assert!(rest.iter().all(|r| s.find(&r.id, t0).is_some()));
        // Expired sessions go first, whatever the count.
        let later = s.open(t0 + SESSION_TTL + Duration::from_secs(5));
        assert_eq!(s.held.lock().unwrap().len(), 1);
        assert!(s.find(&later.id, t0 + SESSION_TTL + Duration::from_secs(5)).is_some());
    }
}
