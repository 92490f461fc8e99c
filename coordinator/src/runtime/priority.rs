//! The OS scheduling class of the threads the coordinator creates for
//! background work (the bulk pool's, which move checkpoint bytes and render
//! pages), demoted so that the threads answering heartbeats and leases get
//! a CPU first. Only threads the project starts are demoted, each by
//! itself as it starts ([`demote_current`]); threads that libraries start
//! (sled's I/O pool, tokio's blocking pool) keep the class they were given.
//!
//! Why `SCHED_IDLE` and not only a higher niceness: on Linux, a thread
//! that wakes goes to a CPU the kernel sees as idle, and a CPU that runs
//! only `SCHED_IDLE` work counts as idle, whereas one that runs a nice +10
//! thread does not. So a heartbeat's thread woken while a background thread
//! held a CPU queued behind another async thread on the other one: in the
//! load bench, heartbeat p99 with uploads was about twice the figure without
//! them, and with the bulk thread (and the bench's uploaders) at `SCHED_IDLE`
//! it came down to 1.2 times (docs/design/measurements.md). A 100 µs
//! scheduler slice for the same threads changed nothing.
//!
//! The cost: under `SCHED_IDLE` a thread gets almost no CPU while every CPU
//! has other work (weight 3 against nice 0's 1,024), so on a saturated
//! coordinator checkpoint bytes slow down before heartbeats do. They still
//! progress (tested below). That is why a coordinator that shares its
//! machine with its own training workers (`coordinator sweep`) keeps the
//! milder [`Demotion::SHARED`].

/// How a background thread is demoted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ThreadClass {
    /// `SCHED_IDLE` (Linux only; elsewhere the thread is left as it is).
    Idle,
    /// Added to the process's niceness (0 to 19).
    Nice(i32),
}

/// How the coordinator's background threads are demoted, by where it runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Demotion {
    /// The bulk thread of checkpoint bytes.
    pub bulk: ThreadClass,
}

impl Demotion {
    /// A coordinator on a machine of its own (`serve`; our choice):
    /// idle-class.
    pub const DEDICATED: Self = Self { bulk: ThreadClass::Idle };
    /// A coordinator that shares its machine with its own workers
    /// (`coordinator sweep`), whose training keeps every CPU busy: there an
    /// idle-class thread would barely run, so the bulk thread is at
    /// niceness +10.
    pub const SHARED: Self = Self { bulk: ThreadClass::Nice(10) };
}

/// Demotes the calling thread (on Linux, that thread alone). Best effort: a
/// failure leaves it as it was.
pub fn demote_current(class: ThreadClass) {
    #[cfg(target_os = "linux")]
    // SAFETY: `gettid` has no preconditions.
    demote(unsafe { libc::gettid() }, class);
    #[cfg(not(target_os = "linux"))]
    let _ = class;
}

#[cfg(target_os = "linux")]
fn demote(tid: libc::pid_t, class: ThreadClass) {
    // SAFETY: plain syscalls on a thread id of this process; failures are
    // returned, not undefined.
    unsafe {
        match class {
            ThreadClass::Idle => {
                let param = libc::sched_param { sched_priority: 0 };
                libc::sched_setscheduler(tid, libc::SCHED_IDLE, &param);
            }
            ThreadClass::Nice(nice) => {
                *libc::__errno_location() = 0;
                let now = libc::getpriority(libc::PRIO_PROCESS, tid as libc::id_t);
                if *libc::__errno_location() == 0 {
                    libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, (now + nice).min(19));
                }
            }
        }
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{mpsc, Arc};
    use std::time::{Duration, Instant};

    fn policy() -> i32 {
        // SAFETY: a plain syscall on the calling thread.
        unsafe { libc::sched_getscheduler(0) }
    }

    /// A thread demotes itself alone: the thread that started it keeps its
    /// class.
    #[test]
    fn a_thread_demotes_itself_and_no_other() {
        let before = policy();
        let theirs = std::thread::spawn(|| {
            demote_current(ThreadClass::Idle);
            policy()
        });
        assert_eq!(theirs.join().unwrap(), libc::SCHED_IDLE);
        assert_eq!(policy(), before, "the caller is untouched");
    }

    /// With every CPU busy at normal priority, an idle-class thread still
    /// finishes its work: slowly, but it is not starved outright.
    #[test]
    fn an_idle_thread_progresses_while_every_cpu_is_busy() {
        let cpus = std::thread::available_parallelism().map_or(2, |n| n.get());
        let stop = Arc::new(AtomicBool::new(false));
        let spinners: Vec<_> = (0..cpus)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        std::hint::spin_loop();
                    }
                })
            })
            .collect();
        let (done, finished) = mpsc::channel();
        std::thread::spawn(move || {
            demote_current(ThreadClass::Idle);
            assert_eq!(policy(), libc::SCHED_IDLE);
            // About a millisecond of arithmetic.
            let x = (0..1_000_000u64).fold(1u64, |x, i| std::hint::black_box(x.wrapping_mul(6364136223846793005) ^ i));
            done.send(x).unwrap();
        });
        let deadline = Instant::now() + Duration::from_secs(120);
        let got = loop {
            match finished.recv_timeout(Duration::from_millis(50)) {
                Ok(x) => break Some(x),
                Err(_) if Instant::now() < deadline => continue,
                Err(_) => break None,
            }
        };
        stop.store(true, Ordering::Relaxed);
        spinners.into_iter().for_each(|h| h.join().unwrap());
        assert!(got.is_some(), "the idle-class thread made no progress in 120 s");
    }
}
