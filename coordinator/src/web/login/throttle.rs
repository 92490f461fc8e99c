//! The backoff on failed logins ([`Throttle`]): after a wrong token, a
//! peer waits [`FIRST_WAIT`] before its next try is even checked, doubling
//! with each further failure up to [`MAX_WAIT`], and forgotten after
//! [`FORGET_AFTER`] without one. A person who mistypes waits a moment; a
//! script that guesses gets a handful of tries a minute instead of
//! thousands a second. Peers are told apart by address (IPv6 by its /64,
//! which one host usually holds whole); the table keeps at most
//! [`MAX_PEERS`], and peers beyond that share one entry, so that a flood of
//! addresses slows itself rather than growing the table.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The wait after a first failure (our choice).
pub const FIRST_WAIT: Duration = Duration::from_millis(500);
/// The longest wait (our choice).
pub const MAX_WAIT: Duration = Duration::from_secs(60);
/// Failures older than this are forgotten (our choice).
pub const FORGET_AFTER: Duration = Duration::from_secs(15 * 60);
/// Most peers tracked one by one (our choice).
pub const MAX_PEERS: usize = 4096;

/// Who tried: an address, its /64 for IPv6; `None` is the shared entry
/// (an unknown peer, or the table full).
type Peer = Option<u128>;

#[derive(Debug, Clone, Copy)]
struct Strikes {
    failures: u32,
    last: Instant,
    until: Instant,
}

/// Failed logins by peer.
#[derive(Default)]
pub struct Throttle {
    peers: Mutex<HashMap<Peer, Strikes>>,
}

fn peer_of(addr: Option<IpAddr>) -> Peer {
    match addr? {
        IpAddr::V4(v4) => Some(u128::from(u32::from(v4))),
        IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
            Some(v4) => Some(u128::from(u32::from(v4))),
            None => Some(u128::from(v6) & !u128::from(u64::MAX)),
        },
    }
}

/// The wait after `failures` failures in a row.
fn wait_after(failures: u32) -> Duration {
    let doublings = failures.saturating_sub(1).min(16);
    (FIRST_WAIT * (1u32 << doublings)).min(MAX_WAIT)
}

impl Throttle {
    /// Whether `addr` may try now; `Err` is how long it must still wait.
    pub fn check(&self, addr: Option<IpAddr>, now: Instant) -> Result<(), Duration> {
        let peers = self.peers.lock().unwrap_or_else(|e| e.into_inner());
        // A peer the full table has no room for is the shared entry's.
        let own = peers.get(&peer_of(addr));
        match own.or_else(|| (peers.len() >= MAX_PEERS).then(|| peers.get(&None)).flatten()) {
            Some(s) if s.until > now => Err(s.until - now),
            _ => Ok(()),
        }
    }

    /// Counts a wrong token from `addr`.
    pub fn failed(&self, addr: Option<IpAddr>, now: Instant) {
        let mut peers = self.peers.lock().unwrap_or_else(|e| e.into_inner());
        let mut peer = peer_of(addr);
        if !peers.contains_key(&peer) && peers.len() >= MAX_PEERS {
            peers.retain(|_, s| now.saturating_duration_since(s.last) < FORGET_AFTER);
            if peers.len() >= MAX_PEERS {
                peer = None;
            }
        }
        let s = peers.entry(peer).or_insert(Strikes { failures: 0, last: now, until: now });
        if now.saturating_duration_since(s.last) >= FORGET_AFTER {
            s.failures = 0;
        }
        s.failures = s.failures.saturating_add(1);
        s.last = now;
        s.until = now + wait_after(s.failures);
    }

    /// Forgets `addr`'s failures: it knew the token.
    pub fn succeeded(&self, addr: Option<IpAddr>) {
        let peer = peer_of(addr);
        if peer.is_some() {
            self.peers.lock().unwrap_or_else(|e| e.into_inner()).remove(&peer);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ip(s: &str) -> Option<IpAddr> {
        Some(s.parse().unwrap())
    }

    #[test]
    fn each_failure_doubles_the_wait_up_to_the_cap() {
        assert_eq!(wait_after(1), Duration::from_millis(500));
        assert_eq!(wait_after(2), Duration::from_secs(1));
        assert_eq!(wait_after(4), Duration::from_secs(4));
        assert_eq!(wait_after(8), MAX_WAIT, "500 ms x 128 is past the cap");
        assert_eq!(wait_after(u32::MAX), MAX_WAIT);
    }

    #[test]
    fn a_peer_waits_after_failing_and_others_do_not() {
        let t = Throttle::default();
        let t0 = Instant::now();
        assert_eq!(t.check(ip("10.0.0.1"), t0), Ok(()));
        t.failed(ip("10.0.0.1"), t0);
        assert_eq!(t.check(ip("10.0.0.1"), t0), Err(FIRST_WAIT));
        assert_eq!(t.check(ip("::ffff:10.0.0.1"), t0), Err(FIRST_WAIT), "the same host by its mapped address");
        assert_eq!(t.check(ip("10.0.0.2"), t0), Ok(()));
        assert_eq!(t.check(ip("10.0.0.1"), t0 + FIRST_WAIT), Ok(()));
        t.failed(ip("10.0.0.1"), t0 + FIRST_WAIT);
        assert_eq!(t.check(ip("10.0.0.1"), t0 + FIRST_WAIT), Err(2 * FIRST_WAIT));
        // A failure long after the last starts again from the first wait.
        let later = t0 + FORGET_AFTER * 2;
        t.failed(ip("10.0.0.1"), later);
        assert_eq!(t.check(ip("10.0.0.1"), later), Err(FIRST_WAIT));
        t.succeeded(ip("10.0.0.1"));
        assert_eq!(t.check(ip("10.0.0.1"), later), Ok(()));
    }

    #[test]
    fn an_ipv6_host_is_one_peer_by_its_64_and_a_flood_shares_one_entry() {
        let t = Throttle::default();
        let t0 = Instant::now();
        t.failed(ip("2001:db8:1:2::1"), t0);
        assert!(t.check(ip("2001:db8:1:2:ffff::9"), t0).is_err(), "the same /64");
        assert!(t.check(ip("2001:db8:1:3::1"), t0).is_ok());
        t.failed(None, t0);
        assert!(t.check(None, t0).is_err(), "unknown peers share an entry");
        assert!(t.check(ip("12.0.0.1"), t0).is_ok(), "while the table has room, a new peer is its own");
        for i in 0..MAX_PEERS as u32 {
            t.failed(Some(IpAddr::from(std::net::Ipv4Addr::from(0x0b00_0000 + i))), t0);
        }
        assert_eq!(t.peers.lock().unwrap().len(), MAX_PEERS, "a flood does not grow the table");
        assert!(t.check(ip("12.0.0.1"), t0).is_err(), "once it is full, a new peer waits with the flood");
        // Entries whose failures are forgotten make room again.
        let later = t0 + FORGET_AFTER;
        t.failed(ip("12.0.0.1"), later);
        assert_eq!(t.check(ip("12.0.0.1"), later), Err(FIRST_WAIT));
        assert!(t.check(ip("12.0.0.2"), later).is_ok());
    }
}
