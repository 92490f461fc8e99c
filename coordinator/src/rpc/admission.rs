//! Which connections the server keeps when more come than it can hold: a
//! connection is *unproven* from its accept until it makes a request with
//! the token (any request, on a tokenless server), then *proven*.
//! Unproven connections are the only ones a stranger can open, so they
//! alone are bounded and given up: at most [`Quota::per_peer`] from one
//! peer and [`Quota::unproven`] in all, the rest of the connection limit
//! kept for proven clients. A newcomer past a bound closes the oldest
//! unproven connection of the peer holding the most (its own peer first,
//! past its own bound). A slow client that never finishes its headers, or
//! an idle HTTP/2 connection, can so hold at most a share of the unproven
//! connections, never lock a new client out: the newcomer's peer holds
//! fewest, so it is the last to lose one. And none lives past
//! the first request's deadline unproven (`conn`).
//!
//! Peers are IP addresses, IPv6 ones by their /64 (one host's addresses).

use std::collections::{BTreeSet, HashMap, VecDeque};
use std::net::IpAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::task::Waker;

/// The bounds on unproven connections.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Quota {
    /// Unproven connections in all.
    pub unproven: usize,
    /// Unproven connections from one peer.
    pub per_peer: usize,
}

impl Quota {
    /// The share of `max_connections` kept for proven clients (our choice:
    /// a quarter) and 32 unproven connections a peer (our choice: a host
    /// running a few dozen CLIs or browser tabs at once).
    pub fn of(max_connections: usize) -> Self {
        let reserve = (max_connections / 4).max(1);
        let unproven = max_connections.saturating_sub(reserve).max(1);
        Self { unproven, per_peer: 32.min(unproven) }
    }
}

/// A peer: an IPv4 address, or an IPv6 address's /64.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
struct PeerKey(u128);

impl From<IpAddr> for PeerKey {
    fn from(ip: IpAddr) -> Self {
        match ip {
            IpAddr::V4(v4) => Self(u32::from(v4).into()),
            IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
                Some(v4) => Self(u32::from(v4).into()),
                None => Self((u128::from(v6) >> 64) | 1 << 127),
            },
        }
    }
}

/// How a connection is told to close: a flag and its task's waker.
#[derive(Default)]
struct Notice {
    closed: AtomicBool,
    waker: Mutex<Option<Waker>>,
}

/// The unproven connections, by peer, oldest first.
#[derive(Default)]
struct Ledger {
    peers: HashMap<PeerKey, VecDeque<(u64, Arc<Notice>)>>,
    /// `(count, peer)` of every peer in `peers`: the largest last.
    by_count: BTreeSet<(usize, PeerKey)>,
    unproven: usize,
    next: u64,
}

impl Ledger {
    fn add(&mut self, peer: PeerKey, entry: (u64, Arc<Notice>)) {
        let list = self.peers.entry(peer).or_default();
        self.by_count.remove(&(list.len(), peer));
        list.push_back(entry);
        self.by_count.insert((list.len(), peer));
        self.unproven += 1;
    }

    /// Takes connection `id` (or, with `None`, the oldest) of `peer` off.
    fn remove(&mut self, peer: PeerKey, id: Option<u64>) -> Option<Arc<Notice>> {
        let list = self.peers.get_mut(&peer)?;
        let at = match id {
            Some(id) => list.iter().position(|(i, _)| *i == id)?,
            None => 0,
        };
        self.by_count.remove(&(list.len(), peer));
        let (_, notice) = list.remove(at)?;
        if list.is_empty() {
            self.peers.remove(&peer);
        } else {
            self.by_count.insert((list.len(), peer));
        }
        self.unproven -= 1;
        Some(notice)
    }

    /// The peer holding the most unproven connections.
    fn largest(&self) -> Option<PeerKey> {
        self.by_count.last().map(|(_, p)| *p)
    }
}

/// The unproven connections of one listener, and their bounds.
pub struct Admission {
    quota: Quota,
    ledger: Arc<Mutex<Ledger>>,
}

impl Admission {
    pub fn new(quota: Quota) -> Self {
        Self { quota, ledger: Default::default() }
    }

    /// Enters a new connection from `peer` as unproven, closing others
    /// past the bounds first.
    pub fn admit(&self, peer: IpAddr) -> Standing {
        let peer = PeerKey::from(peer);
        let notice = Arc::new(Notice::default());
        let mut ledger = lock(&self.ledger);
        let mine = ledger.peers.get(&peer).map_or(0, VecDeque::len);
        let victim = if mine >= self.quota.per_peer {
            Some(peer)
        } else if ledger.unproven >= self.quota.unproven {
            ledger.largest()
        } else {
            None
        };
        let closed = victim.and_then(|v| ledger.remove(v, None));
        let id = ledger.next;
        ledger.next += 1;
        ledger.add(peer, (id, notice.clone()));
        drop(ledger);
        if let Some(n) = closed {
            close(&n);
        }
        Standing { id, peer, proven: AtomicBool::new(false), notice, ledger: self.ledger.clone() }
    }

    /// Closes the oldest unproven connection of the peer holding the most,
    /// to make room for a newcomer when every connection slot is taken;
    /// `false` when none is unproven.
    pub fn make_room(&self) -> bool {
        let mut ledger = lock(&self.ledger);
        let closed = ledger.largest().and_then(|v| ledger.remove(v, None));
        drop(ledger);
        closed.map(|n| close(&n)).is_some()
    }

    /// Unproven connections now.
    #[cfg(test)]
    pub fn unproven(&self) -> usize {
        lock(&self.ledger).unproven
    }
}

fn close(n: &Notice) {
    n.closed.store(true, Ordering::SeqCst);
    if let Some(w) = n.waker.lock().unwrap_or_else(|p| p.into_inner()).take() {
        w.wake();
    }
}

fn lock(ledger: &Mutex<Ledger>) -> MutexGuard<'_, Ledger> {
    // Each change leaves the ledger whole: a panic elsewhere cannot
    // have left it half-made.
    ledger.lock().unwrap_or_else(|p| p.into_inner())
}

/// One connection's standing: unproven until [`Standing::prove`], and
/// whether it was told to close. Leaving the ledger when dropped.
pub struct Standing {
    id: u64,
    peer: PeerKey,
    proven: AtomicBool,
    notice: Arc<Notice>,
    ledger: Arc<Mutex<Ledger>>,
}

impl Standing {
    /// Marks the connection proven: it leaves the unproven ones, for good.
    pub fn prove(&self) {
        if !self.proven.swap(true, Ordering::SeqCst) {
            lock(&self.ledger).remove(self.peer, Some(self.id));
        }
    }

    pub fn is_proven(&self) -> bool {
        self.proven.load(Ordering::SeqCst)
    }

    /// Whether the connection was told to close; if not, `waker` is woken
    /// when it is.
    pub fn closed(&self, waker: &Waker) -> bool {
        if self.notice.closed.load(Ordering::SeqCst) {
            return true;
        }
        let mut slot = self.notice.waker.lock().unwrap_or_else(|p| p.into_inner());
        if !slot.as_ref().is_some_and(|w| w.will_wake(waker)) {
            *slot = Some(waker.clone());
        }
        drop(slot);
        // Told between the first look and the waker's registration.
        self.notice.closed.load(Ordering::SeqCst)
    }
}

impl Drop for Standing {
    fn drop(&mut self) {
        if !self.proven.load(Ordering::SeqCst) {
            lock(&self.ledger).remove(self.peer, Some(self.id));
        }
    }
}

#[cfg(test)]
mod tests {
    use std::net::Ipv4Addr;
    use std::task::Wake;

    use super::*;

    struct Nop;
    impl Wake for Nop {
        fn wake(self: Arc<Self>) {}
    }

    fn ip(last: u8) -> IpAddr {
        IpAddr::V4(Ipv4Addr::new(10, 0, 0, last))
    }

    fn is_closed(s: &Standing) -> bool {
        s.closed(&Waker::from(Arc::new(Nop)))
    }

    #[test]
    fn a_peer_past_its_share_loses_its_own_oldest() {
        let a = Admission::new(Quota { unproven: 10, per_peer: 2 });
        let first = a.admit(ip(1));
        let second = a.admit(ip(1));
        let other = a.admit(ip(2));
        let third = a.admit(ip(1));
        assert!(is_closed(&first), "the peer's oldest is closed");
        assert!(!is_closed(&second) && !is_closed(&third) && !is_closed(&other));
        drop(first);
        assert_eq!(a.unproven(), 3);
    }

    #[test]
    fn a_full_ledger_takes_from_the_largest_peer_never_the_newcomer() {
        let a = Admission::new(Quota { unproven: 6, per_peer: 6 });
        let flood: Vec<Standing> = (0..5).map(|_| a.admit(ip(1))).collect();
        let lone = a.admit(ip(2));
        // Full: each further newcomer, from anywhere, takes the flood's oldest.
        let newcomer = a.admit(ip(3));
        assert!(is_closed(&flood[0]) && !is_closed(&flood[1]));
        let again = a.admit(ip(1));
        assert!(is_closed(&flood[1]));
        assert!(!is_closed(&lone) && !is_closed(&newcomer) && !is_closed(&again));
        assert_eq!(a.unproven(), 6);
        drop(again);
        drop(flood);
        assert_eq!(a.unproven(), 2);
    }

    #[test]
    fn a_proven_connection_is_never_closed_and_frees_its_place() {
        let a = Admission::new(Quota { unproven: 2, per_peer: 2 });
        let kept = a.admit(ip(1));
        kept.prove();
        assert_eq!(a.unproven(), 0);
        let others: Vec<Standing> = (0..4).map(|_| a.admit(ip(1))).collect();
        assert!(!is_closed(&kept));
        assert!(is_closed(&others[0]) && is_closed(&others[1]));
        assert!(a.make_room());
        assert!(is_closed(&others[2]) && !is_closed(&others[3]));
        drop(kept);
        assert_eq!(a.unproven(), 1);
        assert!(a.make_room());
        assert!(!a.make_room(), "nothing unproven is left to close");
    }

    #[test]
    fn ipv6_peers_are_their_64() {
        let one: IpAddr = "2001:db8:1:2::1".parse().unwrap();
        let same: IpAddr = "2001:db8:1:2:ffff::9".parse().unwrap();
        let other: IpAddr = "2001:db8:1:3::1".parse().unwrap();
        assert_eq!(PeerKey::from(one), PeerKey::from(same));
        assert_ne!(PeerKey::from(one), PeerKey::from(other));
        let mapped: IpAddr = "::ffff:10.0.0.1".parse().unwrap();
        assert_eq!(PeerKey::from(mapped), PeerKey::from(ip(1)));
        assert_ne!(
            PeerKey::from(IpAddr::V4(Ipv4Addr::new(0, 0, 0, 0))),
            PeerKey::from("::".parse::<IpAddr>().unwrap())
        );
    }
}
