//! Registrations at a bounded rate ([`Registrations`]), a token bucket:
//! every registration stores a worker record, so a client that registers
//! in a loop (3,000 in 5 s, once) would grow the store without bound. A
//! burst of [`BURST`] is taken at once, so a thousand-task Slurm array that
//! starts together registers without waiting, and then [`PER_SECOND`]; a
//! registration past that is refused as `unavailable` with the time to
//! wait, which workers retry with backoff.

use crate::model::ids::Millis;

/// Registrations taken at once (our choice).
pub const BURST: f64 = 1000.0;
/// Registrations a second after a burst (our choice).
pub const PER_SECOND: f64 = 100.0;

/// The bucket.
#[derive(Debug)]
pub struct Registrations {
    tokens: f64,
    at: Millis,
}

impl Default for Registrations {
    fn default() -> Self {
        Self { tokens: BURST, at: 0 }
    }
}

impl Registrations {
    /// A bucket with nothing left at `now`, for tests of what a refusal does.
    #[cfg(test)]
    pub fn drained(now: Millis) -> Self {
        Self { tokens: 0.0, at: now }
    }

    /// Takes one registration at `now`; `Err` is how long, in ms, until
    /// one is free.
    pub fn admit(&mut self, now: Millis) -> Result<(), Millis> {
        let elapsed = now.saturating_sub(self.at) as f64 / 1000.0;
        self.tokens = (self.tokens + elapsed * PER_SECOND).min(BURST);
        self.at = self.at.max(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            return Ok(());
        }
        Err((((1.0 - self.tokens) / PER_SECOND) * 1000.0).ceil() as Millis)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_burst_is_taken_then_the_steady_rate() {
        let mut r = Registrations::default();
        let admitted = (0..3000).filter(|_| r.admit(0).is_ok()).count();
        assert_eq!(admitted, BURST as usize, "3,000 at once: the burst");
        assert_eq!(r.admit(0), Err(10), "the next in 1/100 s");
        assert_eq!(r.admit(10), Ok(()));
        assert!(r.admit(10).is_err());
        // A second later, a second's worth.
        let later = (0..1000).filter(|_| r.admit(1010).is_ok()).count();
        assert_eq!(later, PER_SECOND as usize);
        // A clock set back takes nothing it has not earned.
        assert!(r.admit(5).is_err());
    }
}
