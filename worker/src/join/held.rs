//! What the worker keeps of each job it holds, for its heartbeats: the
//! progress, the stop flag, and the training episodes that no heartbeat
//! has delivered yet (the coordinator draws the live curve from them).

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use proto::v1 as pb;

use crate::record::EpisodeRecord;

/// A job this worker holds.
pub(super) struct Held {
    pub job: pb::JobRef,
    pub progress: (u64, u64),
    pub stop: Arc<AtomicBool>,
    /// Training episodes finished so far.
    pub episodes: u64,
    /// The newest of them that no heartbeat has delivered, oldest first,
    /// at most [`proto::MAX_EPISODES_PER_BEAT`]; the last is `episodes`.
    pub undelivered: Vec<pb::EpisodeEnd>,
}

impl Held {
    pub fn new(job: pb::JobRef, total: u64, stop: Arc<AtomicBool>) -> Self {
        Self { job, progress: (0, total), stop, episodes: 0, undelivered: Vec::new() }
    }

    /// Takes in the training episodes finished so far: those past the ones
    /// held or delivered, the newest [`proto::MAX_EPISODES_PER_BEAT`].
    pub fn trained(&mut self, records: &[EpisodeRecord]) {
        let n = records.len() as u64;
        let delivered = self.episodes - self.undelivered.len() as u64;
        if n <= delivered {
            return;
        }
        let from = delivered.max(n.saturating_sub(proto::MAX_EPISODES_PER_BEAT as u64));
        self.undelivered = records[from as usize..]
            .iter()
            .map(|r| pb::EpisodeEnd { end_step: r.end_step, episode_return: r.episode_return })
            .collect();
        self.episodes = n;
    }

    /// A heartbeat delivered the episodes up to `episodes`.
    pub fn delivered(&mut self, episodes: u64) {
        let keep = self.episodes.saturating_sub(episodes).min(self.undelivered.len() as u64) as usize;
        self.undelivered.drain(..self.undelivered.len() - keep);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn records(n: u64) -> Vec<EpisodeRecord> {
        (1..=n)
            .map(|i| EpisodeRecord {
                end_step: 10 * i,
                episode_return: -(i as f64),
                length: 10,
                outcome: sim_core::Outcome::Success,
            })
            .collect()
    }

    fn steps(h: &Held) -> Vec<u64> {
        h.undelivered.iter().map(|e| e.end_step).collect()
    }

    #[test]
    fn each_episode_is_delivered_once_and_only_the_newest_when_too_many() {
        let mut h = Held::new(pb::JobRef::default(), 100, Arc::new(AtomicBool::new(false)));
        h.trained(&records(3));
        assert_eq!((h.episodes, steps(&h)), (3, vec![10, 20, 30]));
        // A heartbeat carried 3; 2 more finished while it was in flight.
        h.trained(&records(5));
        h.delivered(3);
        assert_eq!(steps(&h), vec![40, 50]);
        assert_eq!(h.undelivered[0].episode_return, -4.0);
        h.delivered(5);
        h.trained(&records(5));
        assert!(steps(&h).is_empty(), "nothing new");
        // A failed heartbeat delivers nothing; a long stall keeps the newest.
        let cap = proto::MAX_EPISODES_PER_BEAT as u64;
        h.trained(&records(5 + cap + 10));
        assert_eq!(h.undelivered.len() as u64, cap);
        assert_eq!(h.undelivered[0].end_step, 10 * (16), "episodes 6..=15 left out");
        assert_eq!(h.undelivered.last().unwrap().end_step, 10 * (5 + cap + 10));
    }
}
