//! How long the store's fsyncs take: a lock-free histogram (fixed bucket
//! bounds, atomic counts) that every flush adds to and `/metrics` reads.
//! A plain fact of the store, in no metrics library's types, so `sched`
//! stays free of output concerns.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Upper bounds of the buckets, seconds: 50 µs doubling to about 3.3 s;
/// a last, unbounded bucket catches the rest.
pub const BOUNDS: [f64; 17] = {
    let mut b = [0.0; 17];
    let mut i = 0;
    let mut v = 5e-5;
    while i < 17 {
        b[i] = v;
        v *= 2.0;
        i += 1;
    }
    b
};

/// Counts per bucket (the last past every bound), total nanoseconds.
#[derive(Debug, Default)]
pub struct FsyncTimes {
    counts: [AtomicU64; BOUNDS.len() + 1],
    nanos: AtomicU64,
}

/// A reading: `(upper bound, count in that bucket)` with `f64::INFINITY`
/// last, the sum in seconds, and the count.
#[derive(Debug, Clone, PartialEq)]
pub struct FsyncReading {
    /// Per bucket, not cumulative.
    pub buckets: Vec<(f64, u64)>,
    /// Seconds in all.
    pub sum: f64,
    /// Flushes timed.
    pub count: u64,
}

impl FsyncTimes {
    /// Adds one flush's time.
    pub fn observe(&self, took: Duration) {
        let s = took.as_secs_f64();
        let i = BOUNDS.iter().position(|&b| s <= b).unwrap_or(BOUNDS.len());
        self.counts[i].fetch_add(1, Ordering::Relaxed);
        self.nanos.fetch_add(u64::try_from(took.as_nanos()).unwrap_or(u64::MAX), Ordering::Relaxed);
    }

    /// What has been observed so far.
    pub fn read(&self) -> FsyncReading {
        let bounds = BOUNDS.iter().copied().chain([f64::INFINITY]);
        let buckets: Vec<(f64, u64)> = bounds.zip(&self.counts).map(|(b, c)| (b, c.load(Ordering::Relaxed))).collect();
        let count = buckets.iter().map(|b| b.1).sum();
        FsyncReading { buckets, sum: self.nanos.load(Ordering::Relaxed) as f64 / 1e9, count }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flushes_land_in_their_buckets_by_hand() {
        assert_eq!(BOUNDS[0], 5e-5);
        assert_eq!(BOUNDS[3], 4e-4);
        let t = FsyncTimes::default();
        t.observe(Duration::from_micros(50)); // exactly the first bound
        t.observe(Duration::from_micros(300)); // 0.2 ms < 0.3 ms <= 0.4 ms
        t.observe(Duration::from_secs(10)); // past every bound
        let r = t.read();
        assert_eq!(r.count, 3);
        assert_eq!((r.buckets[0].1, r.buckets[3].1, r.buckets[17]), (1, 1, (f64::INFINITY, 1)));
        assert!((r.sum - 10.00035).abs() < 1e-9, "{}", r.sum);
    }
}
