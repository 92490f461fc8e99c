//! What the worker keeps of each job it holds, for its heartbeats: the
//! progress, the stop flag, and the training episodes, of which each
//! heartbeat sends those the coordinator does not hold yet (it draws the
//! live curve from them, and says after each heartbeat how many it holds).

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use proto::v1 as pb;

use crate::record::EpisodeRecord;

/// A job this worker holds.
pub(super) struct Held {
    pub job: pb::JobRef,
    pub progress: (u64, u64),
    pub stop: Arc<AtomicBool>,
    /// Every training episode finished so far, oldest first (16 bytes
    /// each: 14,000 for a study's run).
    episodes: Vec<pb::EpisodeEnd>,
    /// How many of them the coordinator holds, as its last answer said.
    held: u64,
}

impl Held {
    pub fn new(job: pb::JobRef, total: u64, stop: Arc<AtomicBool>) -> Self {
        Self { job, progress: (0, total), stop, episodes: Vec::new(), held: 0 }
    }

    /// Takes in the training episodes finished so far (a resumed attempt's
    /// include those of its checkpoint).
    pub fn trained(&mut self, records: &[EpisodeRecord]) {
        let have = self.episodes.len();
        if records.len() > have {
            let new = &records[have..];
            self.episodes
                .extend(new.iter().map(|r| pb::EpisodeEnd { end_step: r.end_step, episode_return: r.episode_return }));
        }
    }

    /// Training episodes finished so far.
    pub fn finished(&self) -> u64 {
        self.episodes.len() as u64
    }

    /// What the next heartbeat sends: the number of the first episode the
    /// coordinator lacks and, from it on, at most
    /// [`proto::MAX_EPISODES_PER_BEAT`] episodes.
    pub fn undelivered(&self) -> (u64, &[pb::EpisodeEnd]) {
        let from = (self.held as usize).min(self.episodes.len());
        let to = (from + proto::MAX_EPISODES_PER_BEAT).min(self.episodes.len());
        (from as u64 + 1, &self.episodes[from..to])
    }

    /// The coordinator's answer: it holds the first `episodes`. A restarted
    /// coordinator holds none, and gets them all again.
    pub fn held(&mut self, episodes: u64) {
        self.held = episodes;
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

    fn sent(h: &Held) -> (u64, Vec<u64>) {
        let (first, eps) = h.undelivered();
        (first, eps.iter().map(|e| e.end_step).collect())
    }

    #[test]
    fn each_heartbeat_sends_from_the_first_episode_the_coordinator_lacks() {
        let mut h = Held::new(pb::JobRef::default(), 100, Arc::new(AtomicBool::new(false)));
        h.trained(&records(3));
        assert_eq!((h.finished(), sent(&h)), (3, (1, vec![10, 20, 30])));
        // A heartbeat carried 3; 2 more finished while it was in flight.
        h.trained(&records(5));
        h.held(3);
        assert_eq!(sent(&h), (4, vec![40, 50]));
        assert_eq!(h.undelivered().1[0].episode_return, -4.0);
        h.held(5);
        h.trained(&records(5));
        assert_eq!(sent(&h), (6, vec![]), "nothing new");
        // A long stall: the oldest first, at most a heartbeat's worth.
        let cap = proto::MAX_EPISODES_PER_BEAT as u64;
        h.trained(&records(5 + cap + 10));
        let (first, eps) = h.undelivered();
        assert_eq!((first, eps.len() as u64, eps[0].end_step), (6, cap, 60));
        h.held(5 + cap);
        assert_eq!(sent(&h).1.len(), 10, "the rest next time");
        // The coordinator restarted: it holds none, and gets them again.
        h.held(0);
        assert_eq!(sent(&h).0, 1);
    }
}
