//! The OS scheduling class of the coordinator's background threads: those
//! that move checkpoint bytes ([`crate::runtime::bulk_pool`]) and sled's I/O
//! threads (`sled-io-N`, which write both databases' logs), demoted so
//! that the threads answering heartbeats and leases get a CPU first.
//!
//! Why `SCHED_IDLE` and not only a higher niceness: on Linux, a thread
//! that wakes goes to a CPU the kernel sees as idle, and a CPU that runs
//! only `SCHED_IDLE` work counts as idle, whereas one that runs a nice +10
//! thread does not. So a heartbeat's thread woken while a background thread
//! held a CPU queued behind another async thread on the other one: in the
//! load bench, heartbeat p99 with uploads was about twice the figure without
//! them, and with these threads (and the bench's uploaders) at `SCHED_IDLE`
//! it came down to 1.2 times (README, "Load": "Idle class"). A 100 µs
//! scheduler slice for the same threads changed nothing.
//!
//! The cost: under `SCHED_IDLE` a thread gets almost no CPU while every CPU
//! has other work (weight 3 against nice 0's 1,024), so on a saturated
//! coordinator checkpoint bytes and durable flushes slow down before
//! heartbeats do. They still progress (tested below). That is why a
//! coordinator that shares its machine with its own training workers
//! (`coordinator sweep`) keeps the milder [`Demotion::SHARED`]. sled spawns
//! its I/O threads itself, from whichever thread needs one, so they are
//! found by name and demoted after they start ([`demote_threads_named`]).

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
    /// sled's I/O threads, if they are demoted at all.
    pub sled_io: Option<ThreadClass>,
}

impl Demotion {
    /// A coordinator on a machine of its own (`serve`; our choice): both
    /// idle-class.
    pub const DEDICATED: Self = Self { bulk: ThreadClass::Idle, sled_io: Some(ThreadClass::Idle) };
    /// A coordinator that shares its machine with its own workers
    /// (`coordinator sweep`), whose training keeps every CPU busy: there
    /// idle-class threads would barely run, so the bulk thread is at
    /// niceness +10 and sled's threads are left as they are.
    pub const SHARED: Self = Self { bulk: ThreadClass::Nice(10), sled_io: None };
}

/// Threads of this name prefix are sled's I/O threads.
pub const SLED_IO_PREFIX: &str = "sled-io";

/// Demotes the calling thread (on Linux, that thread alone). Best effort: a
/// failure leaves it as it was.
pub fn demote_current(class: ThreadClass) {
    #[cfg(target_os = "linux")]
    // SAFETY: `gettid` has no preconditions.
    demote(unsafe { libc::gettid() }, class);
    #[cfg(not(target_os = "linux"))]
    let _ = class;
}

/// Demotes every thread of this process whose name starts with `prefix`
/// and is not demoted yet; returns how many it changed. Reads
/// `/proc/self/task` (blocking, but procfs only: microseconds a thread).
/// Elsewhere than Linux, changes none.
pub fn demote_threads_named(prefix: &str, class: ThreadClass) -> usize {
    #[cfg(target_os = "linux")]
    {
        let Ok(tasks) = std::fs::read_dir("/proc/self/task") else { return 0 };
        let mut changed = 0;
        for task in tasks.flatten() {
            let Some(tid) = task.file_name().to_str().and_then(|t| t.parse::<libc::pid_t>().ok()) else { continue };
            let named = std::fs::read_to_string(task.path().join("comm")).is_ok_and(|c| c.starts_with(prefix));
            if named && !is_demoted(tid, class) {
                demote(tid, class);
                changed += usize::from(is_demoted(tid, class));
            }
        }
        changed
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = (prefix, class);
        0
    }
}

/// Whether thread `tid` already runs in `class`.
#[cfg(target_os = "linux")]
fn is_demoted(tid: libc::pid_t, class: ThreadClass) -> bool {
    // SAFETY: plain syscalls on a thread id; an unknown id gives -1.
    unsafe {
        match class {
            ThreadClass::Idle => libc::sched_getscheduler(tid) == libc::SCHED_IDLE,
            // A nice thread counts as demoted once it has any positive niceness.
            ThreadClass::Nice(_) => {
                *libc::__errno_location() = 0;
                let now = libc::getpriority(libc::PRIO_PROCESS, tid as libc::id_t);
                *libc::__errno_location() == 0 && now > 0
            }
        }
    }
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
        // SAFETY: as in `is_demoted`.
        unsafe { libc::sched_getscheduler(0) }
    }

    /// Starts a thread named `name` that reports its policy when told to.
    fn parked(name: &str) -> (mpsc::Sender<()>, mpsc::Receiver<i32>, std::thread::JoinHandle<()>) {
        let (go, wait) = mpsc::channel::<()>();
        let (tell, told) = mpsc::channel();
        let started = mpsc::channel();
        let h = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || {
                started.0.send(()).unwrap();
                while wait.recv().is_ok() {
                    tell.send(policy()).unwrap();
                }
            })
            .unwrap();
        started.1.recv().unwrap();
        (go, told, h)
    }

    #[test]
    fn threads_are_demoted_by_name_once_and_others_are_left() {
        let (mine, theirs) = (parked("demote-me-0"), parked("keep-me"));
        let second = parked("demote-me-1");
        assert_eq!(demote_threads_named("demote-me", ThreadClass::Idle), 2);
        assert_eq!(demote_threads_named("demote-me", ThreadClass::Idle), 0, "already demoted");
        for (go, told, _) in [&mine, &second] {
            go.send(()).unwrap();
            assert_eq!(told.recv().unwrap(), libc::SCHED_IDLE);
        }
        theirs.0.send(()).unwrap();
        assert_eq!(theirs.1.recv().unwrap(), libc::SCHED_OTHER);
        assert_eq!(policy(), libc::SCHED_OTHER, "the caller is untouched");
        for (go, _, h) in [mine, theirs, second] {
            drop(go);
            h.join().unwrap();
        }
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
