//! Worker sessions. A worker id is public (status shows who holds each
//! job), so it cannot be what lets a client report for a worker. Register
//! hands the worker a secret session key as well; every call made as that
//! worker must carry it. The store keeps only the key's SHA-256, so a copy
//! of the data directory lets nobody act as a worker either, and a worker
//! keeps its session across coordinator restarts.

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use crate::model::ids::WorkerId;

/// A session key: 128 random bits, in hex. Only its holder sees it.
#[derive(Clone, PartialEq, Eq)]
pub struct SessionKey(pub String);

impl std::fmt::Debug for SessionKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never into logs.
        f.write_str("SessionKey(..)")
    }
}

impl SessionKey {
    /// A fresh key from the OS-seeded thread RNG.
    pub fn random() -> Self {
        Self(format!("{:032x}", rand::random::<u128>()))
    }

    /// The digest the store keeps, in hex.
    pub fn digest(&self) -> String {
        hex_digest(&self.0)
    }
}

fn hex_digest(key: &str) -> String {
    crate::model::ids::hex(&Sha256::digest(key.as_bytes()))
}

/// Why a call made as a worker was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SessionError {
    /// The call carried no session key.
    /// (`rpc` names where the key goes on the wire.)
    #[error("no worker session key: register first")]
    Missing,
    /// The key is not this worker's.
    #[error("the session key is not that of worker `{0}`")]
    Wrong(String),
    /// The worker was registered by a release without sessions.
    #[error("worker `{0}` has no session (registered by an older release): register again")]
    Unbound(String),
}

/// Every registered worker's key digest, kept apart from the job table:
/// each call made as a worker checks its key first, and under load that
/// check waited behind completions for the table's lock, once more per
/// heartbeat and lease. Workers are added (at open and on register), never
/// removed, so readers share the lock but for a register.
#[derive(Default)]
pub struct Sessions(RwLock<HashMap<WorkerId, Arc<str>>>);

impl Sessions {
    /// Records (or replaces) `worker`'s digest.
    pub fn bind(&self, worker: WorkerId, digest: &str) {
        self.0.write().unwrap_or_else(|p| p.into_inner()).insert(worker, digest.into());
    }

    /// The digest of `worker`'s key, if it registered.
    pub fn digest(&self, worker: &WorkerId) -> Option<Arc<str>> {
        // Cloned out, so the hash is computed with no lock held.
        self.0.read().unwrap_or_else(|p| p.into_inner()).get(worker).cloned()
    }
}

/// Checks `presented` against the stored digest of worker `id`'s key.
pub fn check(id: &str, stored_digest: &str, presented: Option<&str>) -> Result<(), SessionError> {
    if stored_digest.is_empty() {
        return Err(SessionError::Unbound(id.to_owned()));
    }
    let presented = presented.ok_or(SessionError::Missing)?;
    // Digests of equal length: the comparison time says nothing of the key.
    if bool::from(hex_digest(presented).as_bytes().ct_eq(stored_digest.as_bytes())) {
        Ok(())
    } else {
        Err(SessionError::Wrong(id.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_digest_is_sha256_of_the_key_text() {
        // sha256("abc"), from FIPS 180-2 appendix B.1.
        let abc = SessionKey("abc".into());
        assert_eq!(abc.digest(), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    }

    #[test]
    fn only_the_key_itself_passes() {
        let key = SessionKey::random();
        assert_eq!(key.0.len(), 32);
        assert_ne!(key, SessionKey::random(), "keys are random");
        let stored = key.digest();
        assert_eq!(check("w", &stored, Some(&key.0)), Ok(()));
        assert_eq!(check("w", &stored, None), Err(SessionError::Missing));
        assert_eq!(check("w", &stored, Some("guess")), Err(SessionError::Wrong("w".into())));
        // The digest itself is not a key.
        assert_eq!(check("w", &stored, Some(&stored)), Err(SessionError::Wrong("w".into())));
        assert_eq!(check("w", "", Some(&key.0)), Err(SessionError::Unbound("w".into())));
    }

    #[test]
    fn sessions_hold_the_latest_digest_of_each_worker() {
        let s = Sessions::default();
        let (a, b) = (WorkerId("a".into()), WorkerId("b".into()));
        assert_eq!(s.digest(&a), None);
        s.bind(a.clone(), "d1");
        s.bind(b.clone(), "d2");
        s.bind(a.clone(), "d3");
        assert_eq!(s.digest(&a).as_deref(), Some("d3"));
        assert_eq!(s.digest(&b).as_deref(), Some("d2"));
    }
}
