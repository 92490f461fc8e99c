//! One gate, process-wide, between sled's flushes and its transactions:
//! the way around a deadlock in sled 0.34.7 that stopped the coordinator.
//!
//! sled guards its operations with one reader-writer lock for the whole
//! process (its `concurrency_control`), and the lock is fair: a writer that
//! waits blocks every new reader. A transaction takes it for writing. A
//! flush takes it for reading and keeps it while it waits for the log to
//! reach the disk, and that write can need the database's own flusher
//! thread, which takes it for reading anew. With a transaction waiting in
//! between, the flush waits for the flusher, the flusher for the
//! transaction, and the transaction for the flush, for ever. (Found in the
//! load bench with uploads: a checkpoint's flush on a bulk thread, a
//! completion's transaction, and the checkpoint database's flusher; every
//! later write then queued behind them, and the server stopped answering.)
//!
//! Here a transaction first waits, in this gate, until no flush is under
//! way, and no flush starts while one runs; so sled's lock never has a
//! writer waiting while a flush holds it. A transaction already waited for
//! every flush under way (sled's lock makes it), so this costs it nothing
//! more; inserts and reads do not pass the gate. Every transaction and
//! every flush of the coordinator's databases goes through here.

use std::sync::RwLock;

use sled::transaction::{ConflictableTransactionResult, TransactionResult, Transactional};

static GATE: RwLock<()> = RwLock::new(());

/// `db.flush()`, while no transaction runs or waits in sled.
pub(super) fn flush(db: &sled::Db) -> sled::Result<usize> {
    let _shared = GATE.read().unwrap_or_else(|p| p.into_inner());
    db.flush()
}

/// `trees.transaction(f)`, while no flush runs.
pub(super) fn transaction<T, F, A, E>(trees: &T, f: F) -> TransactionResult<A, E>
where
    T: Transactional<E>,
    F: Fn(&T::View) -> ConflictableTransactionResult<A, E>,
{
    let _alone = GATE.write().unwrap_or_else(|p| p.into_inner());
    trees.transaction(f)
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    use sled::transaction::{ConflictableTransactionError, TransactionalTree};

    type Pair = (TransactionalTree, TransactionalTree);

    #[test]
    fn no_flush_starts_while_a_transaction_runs() {
        let dir = tempfile::tempdir().unwrap();
        let db = sled::open(dir.path()).unwrap();
        let (a, b) = (db.open_tree("a").unwrap(), db.open_tree("b").unwrap());
        super::transaction(&(&a, &b), |(a, b): &Pair| {
            assert!(super::GATE.try_read().is_err(), "a flush could start inside a transaction");
            a.insert(&b"k"[..], &b"1"[..])?;
            b.insert(&b"k"[..], &b"2"[..])?;
            Ok::<_, ConflictableTransactionError<()>>(())
        })
        .unwrap();
        // And the gate is open again after it.
        assert!(super::GATE.try_write().is_ok());
        super::flush(&db).unwrap();
        assert_eq!(a.get(b"k").unwrap().as_deref(), Some(&b"1"[..]));
    }

    /// Transactions and flushes of one database, and big writes and
    /// flushes of another, from several threads at once (as completions
    /// and checkpoint uploads do), all end.
    #[test]
    fn transactions_and_flushes_of_two_databases_at_once_all_end() {
        let dirs = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let meta = sled::open(dirs.0.path()).unwrap();
        let bulk = sled::Config::new().path(dirs.1.path()).flush_every_ms(Some(1)).open().unwrap();
        let (a, b) = (meta.open_tree("a").unwrap(), meta.open_tree("b").unwrap());
        let stop = Arc::new(AtomicBool::new(false));
        let rounds: Arc<Vec<AtomicU64>> = Arc::new((0..8).map(|_| AtomicU64::new(0)).collect());
        let mut threads = vec![];
        for k in 0..4u8 {
            let (meta, a, b, stop, rounds) = (meta.clone(), a.clone(), b.clone(), stop.clone(), rounds.clone());
            threads.push(std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    super::transaction(&(&a, &b), |(a, b): &Pair| {
                        a.insert(&[k][..], &[1u8; 64][..])?;
                        b.insert(&[k][..], &[2u8; 64][..])?;
                        Ok::<_, ConflictableTransactionError<()>>(())
                    })
                    .unwrap();
                    super::flush(&meta).unwrap();
                    rounds[usize::from(k)].fetch_add(1, Ordering::Relaxed);
                }
            }));
        }
        for k in 0..4u8 {
            let (bulk, stop, rounds) = (bulk.clone(), stop.clone(), rounds.clone());
            threads.push(std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    bulk.insert([k], vec![k; 1 << 20]).unwrap();
                    super::flush(&bulk).unwrap();
                    rounds[4 + usize::from(k)].fetch_add(1, Ordering::Relaxed);
                }
            }));
        }
        // Until every thread has done 20 rounds; then they all stop.
        let deadline = Instant::now() + Duration::from_secs(60);
        while rounds.iter().any(|r| r.load(Ordering::Relaxed) < 20) {
            assert!(Instant::now() < deadline, "transactions and flushes deadlocked: {rounds:?}");
            std::thread::yield_now();
        }
        stop.store(true, Ordering::Relaxed);
        while !threads.iter().all(|t| t.is_finished()) {
            assert!(Instant::now() < deadline, "transactions and flushes deadlocked at the end");
            std::thread::yield_now();
        }
        threads.into_iter().for_each(|t| t.join().unwrap());
    }
}
