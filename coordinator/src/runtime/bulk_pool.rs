//! Low-priority threads apart from those that answer heartbeats and
//! leases: for the work that may take a core for long, such as moving
//! checkpoint bytes (uploads into the store, downloads out of it; `rpc`)
//! and rendering the dashboard's pages and aggregates (`web`).
//!
//! Why: a 150 MB upload costs the coordinator about a second of CPU (sled
//! copies, checksums and writes every byte), and twenty at once used to be
//! twenty blocking threads beside the two that run the async handlers; the
//! kernel shared the CPU evenly among them, and a heartbeat, answered in
//! microseconds, waited seconds for its turn. Here threads of their own,
//! demoted ([`crate::runtime::priority`]: checkpoint bytes at `SCHED_IDLE`, the
//! web at niceness +10), do that work one file set at a time each: a
//! heartbeat's thread preempts them whenever it wakes, and the bytes move
//! in the CPU time heartbeats and leases leave.
//!
//! Checkpoint bytes get one thread (our choice): however many uploads
//! arrive, they then take at most one core from the async threads. sled
//! stores some 260 MB/s from one thread, sixteen times the intake's
//! default budget. In the load bench, heartbeat p99 with uploads was 1.4
//! to 2.3 times the figure without them (median 1.9) with one thread,
//! against 2.2 and 2.4 with two (README, "Load").

use std::sync::mpsc;
use std::sync::{Arc, Mutex};

use crate::runtime::priority::{self, ThreadClass};

type Task = Box<dyn FnOnce() + Send>;

/// How the pool is sized (our choice): threads, and how they are demoted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BulkThreads {
    /// Threads; uploads and downloads beyond them queue.
    pub threads: usize,
    /// Their OS scheduling class.
    pub class: ThreadClass,
}

impl Default for BulkThreads {
    /// One thread, of class [`priority::Demotion::DEDICATED`]'s.
    fn default() -> Self {
        Self { threads: 1, class: priority::Demotion::DEDICATED.bulk }
    }
}

/// A fixed set of low-priority threads running tasks in arrival order.
pub struct BulkPool {
    queue: Mutex<Option<mpsc::Sender<Task>>>,
}

impl BulkPool {
    /// Starts `cfg.threads` threads; they stop when the pool is dropped.
    pub fn start(cfg: BulkThreads) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::channel::<Task>();
        let rx = Arc::new(Mutex::new(rx));
        for i in 0..cfg.threads.max(1) {
            let rx = rx.clone();
            std::thread::Builder::new().name(format!("bulk-{i}")).spawn(move || {
                priority::demote_current(cfg.class);
                loop {
                    // The lock is held only to take the next task.
                    let next = rx.lock().unwrap_or_else(|p| p.into_inner()).recv();
                    match next {
                        // A task that panics takes only itself down: its
                        // caller gets `None`, and the thread goes on.
                        Ok(task) => drop(std::panic::catch_unwind(std::panic::AssertUnwindSafe(task))),
                        Err(_) => return, // the pool is gone
                    }
                }
            })?;
        }
        Ok(Self { queue: Mutex::new(Some(tx)) })
    }

    /// Runs `f` on a pool thread and waits for its value without holding
    /// an async thread; `None` if the pool stopped or `f` panicked.
    pub async fn run<T: Send + 'static>(&self, f: impl FnOnce() -> T + Send + 'static) -> Option<T> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let task: Task = Box::new(move || {
            let _ = tx.send(f());
        });
        self.queue.lock().unwrap_or_else(|p| p.into_inner()).as_ref()?.send(task).ok()?;
        rx.await.ok()
    }
}

impl Drop for BulkPool {
    fn drop(&mut self) {
        self.queue.lock().unwrap_or_else(|p| p.into_inner()).take();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn niceness() -> i32 {
        // SAFETY: plain syscalls on the calling thread's own id.
        unsafe { libc::getpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t) }
    }

    fn policy() -> i32 {
        // SAFETY: as in `niceness`.
        unsafe { libc::sched_getscheduler(0) }
    }

    #[tokio::test]
    async fn tasks_run_on_lower_priority_threads_and_return_their_values() {
        let pool = BulkPool::start(BulkThreads { threads: 2, class: ThreadClass::Nice(5) }).unwrap();
        let base = niceness();
        let (name, nice) = pool.run(|| (std::thread::current().name().map(str::to_owned), niceness())).await.unwrap();
        assert!(name.is_some_and(|n| n.starts_with("bulk-")));
        assert_eq!(nice, (base + 5).min(19));
        assert_eq!(niceness(), base, "the caller's thread is untouched");
        for i in 0..8u64 {
            assert_eq!(pool.run(move || (0..1000).map(|_| i).sum::<u64>()).await, Some(i * 1000));
        }
        assert_eq!(pool.run(|| -> u8 { panic!("a task that panics") }).await, None);
        assert_eq!(pool.run(|| 7).await, Some(7), "a panicking task takes only itself down");
    }

    #[tokio::test]
    async fn the_default_pool_runs_at_the_idle_class() {
        let pool = BulkPool::start(BulkThreads::default()).unwrap();
        assert_eq!(pool.run(policy).await, Some(libc::SCHED_IDLE));
        assert_eq!(policy(), libc::SCHED_OTHER, "the caller's thread is untouched");
    }
}
