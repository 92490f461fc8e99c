//! Turns at writing the store, in the order the scheduler's transitions
//! happened.
//!
//! A transition takes a ticket while it holds the table lock, releases the
//! lock, and then waits for its turn. It used to take a write lock before
//! releasing the table lock: while one transition wrote, the next one
//! waited for the write lock *holding the table lock*, and every heartbeat
//! (memory only) waited behind the first one's store write. A ticket is
//! taken without waiting, so the table lock is never held across a write.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::thread::Thread;

/// The order's state.
#[derive(Default)]
struct State {
    /// The ticket being served.
    serving: u64,
    /// Holders asleep until their turn. Each turn wakes only the next
    /// holder: hundreds may wait under load, and waking them all at every
    /// turn cost more CPU than the writes.
    parked: HashMap<u64, Thread>,
}

/// Hands out tickets and serves them in order.
#[derive(Default)]
pub(super) struct WriteOrder {
    /// The next ticket to hand out. An atomic, not a field of `state`:
    /// tickets are taken under the table lock, and `state` is the lock
    /// that hundreds of waiting writers take and retake, so taking it
    /// there nested the two, and a heartbeat waited for the table lock
    /// while its holder waited for `state` behind them (measured: table
    /// lock holds of up to 10 ms in the load bench with uploads).
    next: AtomicU64,
    state: Mutex<State>,
}

/// A ticket: its holder's place in the order.
#[must_use = "a ticket not waited on holds up every later one"]
pub(super) struct Ticket(u64);

/// Holds a turn; the next ticket is served when it drops, however its
/// holder's write ended (a panic too).
pub(super) struct Turn<'a> {
    order: &'a WriteOrder,
}

impl WriteOrder {
    fn state(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The next place in the order. Call it under the table lock: the
    /// order of tickets is the order of transitions.
    pub(super) fn ticket(&self) -> Ticket {
        // The caller's lock orders the tickets; the atomic only counts.
        Ticket(self.next.fetch_add(1, Ordering::Relaxed))
    }

    /// Tickets handed out so far.
    #[cfg(test)]
    pub(super) fn issued(&self) -> u64 {
        self.next.load(Ordering::Relaxed)
    }

    /// Waits until every earlier ticket's turn has ended.
    pub(super) fn wait(&self, ticket: Ticket) -> Turn<'_> {
        loop {
            {
                let mut s = self.state();
                if s.serving == ticket.0 {
                    s.parked.remove(&ticket.0);
                    return Turn { order: self };
                }
                s.parked.insert(ticket.0, std::thread::current());
            }
            // Woken by the turn before (or spuriously: look again).
            std::thread::park();
        }
    }
}

impl Drop for Turn<'_> {
    fn drop(&mut self) {
        let mut s = self.order.state();
        s.serving += 1;
        if let Some(next) = s.parked.get(&s.serving) {
            next.unpark();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn turns_follow_tickets_whatever_order_their_holders_arrive_in() {
        let order = Arc::new(WriteOrder::default());
        let log = Arc::new(Mutex::new(Vec::new()));
        let tickets: Vec<Ticket> = (0..8).map(|_| order.ticket()).collect();
        // Holders are started last ticket first: each waits for all before.
        let mut threads = Vec::new();
        for (i, t) in tickets.into_iter().enumerate().rev() {
            let (order, log) = (order.clone(), log.clone());
            threads.push(std::thread::spawn(move || {
                let _turn = order.wait(t);
                log.lock().unwrap().push(i);
                if i == 3 {
                    panic!("a write that panics still ends its turn");
                }
            }));
        }
        let panicked = threads.into_iter().map(|t| t.join().is_err()).filter(|p| *p).count();
        assert_eq!(panicked, 1);
        assert_eq!(*log.lock().unwrap(), (0..8).collect::<Vec<_>>());
        // And the order goes on.
        let t = order.ticket();
        drop(order.wait(t));
    }
}
