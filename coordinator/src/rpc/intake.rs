//! How fast the coordinator takes in checkpoint bytes: one budget, in
//! bytes a second, that every upload draws on before it keeps a chunk. A
//! chunk beyond the budget waits, and so does its stream: HTTP/2 flow
//! control then stops its sender after one window, so nothing piles up.
//!
//! Why: heartbeats, leases and completions share the CPU and the disk
//! with the threads that store the bytes. Taken as fast as they came (some
//! 60 to 100 MB/s on the 2-vCPU development machine), uploads slowed
//! completions to a median of 14 to 35 s and put heartbeat p99 at 45 to
//! 225 ms (README, "Load"; then every metadata transaction also waited
//! for every flush under way, which no longer holds). A budget bounds how
//! many checkpoint bytes a second compete with those calls; a checkpoint
//! is only the restart point of a job that is still training, so it can
//! wait.
//!
//! The budget is a virtual clock (the generic cell rate algorithm): each
//! chunk takes the next `bytes / rate` of it and waits until its share
//! starts. Credit saved while idle is capped at [`BURST`].

use std::num::NonZeroU64;
use std::sync::Mutex;
use std::time::Duration;

use tokio::time::Instant;

/// The default budget, MB/s (our choice): it moves a 1.5M-step run's
/// 150 MB replay in under ten seconds. (The load bench's 20 s runs at it
/// kept completions under 0.45 s at p99 only because they stored no
/// checkpoint byte: README, "Load".) `--checkpoint-mb-per-s` raises it
/// for a coordinator with the cores and disk to spare.
pub const DEFAULT_MB_PER_S: u64 = 16;

/// The most a budget may be, MB/s: past it, say 0 (none).
pub const MAX_MB_PER_S: u64 = 1_000_000;

/// Credit an idle budget keeps (our choice): a worker's small checkpoint
/// goes at once after a quiet spell, and a stream of them still keeps the
/// rate over any 100 ms.
pub const BURST: Duration = Duration::from_millis(100);

/// A budget of bytes a second, shared by every upload.
#[derive(Debug)]
pub struct Intake {
    rate: Option<NonZeroU64>,
    /// When the budget's next share starts.
    next: Mutex<Option<Instant>>,
}

impl Intake {
    /// A budget of `mb_per_s` megabytes (10^6 bytes) a second; 0 is none.
    /// Above [`MAX_MB_PER_S`], refused with the reason.
    pub fn new(mb_per_s: u64) -> Result<Self, String> {
        if mb_per_s > MAX_MB_PER_S {
            return Err(format!("{mb_per_s} MB/s is past the most, {MAX_MB_PER_S}; 0 takes uploads unpaced"));
        }
        Ok(Self { rate: NonZeroU64::new(mb_per_s * 1_000_000), next: Mutex::new(None) })
    }

    /// Bytes a second, if paced.
    pub fn bytes_per_s(&self) -> Option<u64> {
        self.rate.map(NonZeroU64::get)
    }

    /// Waits until `bytes` may be taken.
    pub async fn take(&self, bytes: usize) {
        if let Some(start) = self.reserve(bytes, Instant::now()) {
            tokio::time::sleep_until(start).await;
        }
    }

    /// Books `bytes` at `now`: when their share starts, if later than now.
    fn reserve(&self, bytes: usize, now: Instant) -> Option<Instant> {
        let rate = self.rate?.get();
        let cost = Duration::from_secs_f64(bytes as f64 / rate as f64);
        let mut next = self.next.lock().unwrap_or_else(|p| p.into_inner());
        let floor = now.checked_sub(BURST).unwrap_or(now);
        let start = next.map_or(floor, |n| n.max(floor));
        *next = Some(start + cost);
        (start > now).then_some(start)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;

    #[test]
    fn a_budget_past_the_most_is_refused_and_zero_is_none() {
        let e = Intake::new(MAX_MB_PER_S + 1).unwrap_err();
        assert!(e.contains("1000001 MB/s") && e.contains("0 takes uploads unpaced"), "{e}");
        assert_eq!(Intake::new(0).unwrap().bytes_per_s(), None);
        assert_eq!(Intake::new(16).unwrap().bytes_per_s(), Some(16_000_000));
        assert!(Intake::new(0).unwrap().reserve(usize::MAX, Instant::now()).is_none());
    }

    #[test]
    fn shares_follow_one_another_at_the_rate() {
        // 2 MB/s: a 1 MB chunk is half a second of budget.
        let intake = Intake::new(2).unwrap();
        let t0 = Instant::now() + Duration::from_secs(10);
        // The first goes at once, from credit of BURST, so its share ends
        // 0.4 s on; the next starts there.
        assert_eq!(intake.reserve(1_000_000, t0), None);
        assert_eq!(intake.reserve(1_000_000, t0), Some(t0 + Duration::from_millis(400)));
        assert_eq!(intake.reserve(500_000, t0), Some(t0 + Duration::from_millis(900)));
        // Idle for a minute: the credit is BURST, not a minute's bytes.
        let t1 = t0 + Duration::from_secs(60);
        assert_eq!(intake.reserve(200_000, t1), None); // 0.1 s of budget, all credit
        assert_eq!(intake.reserve(200_000, t1), None); // ends exactly now
        assert_eq!(intake.reserve(200_000, t1), Some(t1 + Duration::from_millis(100)));
    }

    #[tokio::test(start_paused = true)]
    async fn concurrent_uploads_share_the_budget() {
        // Four uploads of 2 MB each at 4 MB/s, in 0.5 MB chunks of 0.125 s
        // of budget each, whoever sends them.
        let intake = Arc::new(Intake::new(4).unwrap());
        let t0 = Instant::now();
        let mut tasks = Vec::new();
        for _ in 0..4 {
            let intake = intake.clone();
            tasks.push(tokio::spawn(async move {
                for _ in 0..4 {
                    intake.take(500_000).await;
                }
            }));
        }
        for t in tasks {
            t.await.unwrap();
        }
        // The last chunk's share starts at 7.5 MB of budget less the burst.
        assert_eq!(t0.elapsed(), Duration::from_millis(1775));
    }

    #[tokio::test(start_paused = true)]
    async fn an_unpaced_intake_never_waits() {
        let intake = Intake::new(0).unwrap();
        let t0 = Instant::now();
        for _ in 0..1000 {
            intake.take(1 << 30).await;
        }
        assert_eq!(t0.elapsed(), Duration::ZERO);
    }
}
