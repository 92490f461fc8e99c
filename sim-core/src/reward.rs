//! The per-step reward (spec section 6), as pure functions of the state
//! after the step, so each part can be checked against a hand computation.

use serde::{Deserialize, Serialize};

use crate::config::EnvConfig;
use crate::observation::Observation;

/// How an episode ended (spec 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Reached the end of the control zone.
    Success,
    /// A gap to a main-road vehicle fell below the collision gap.
    Collision,
    /// The merging vehicle's speed reached 0.
    Stop,
    /// Truncated at the time limit: not a terminal transition for the critic.
    Timeout,
}

impl Outcome {
    /// Whether the critic should treat the transition as terminal (no
    /// bootstrap). A timeout is a truncation, so it is not (spec 4, 7).
    pub fn is_terminal(self) -> bool {
        !matches!(self, Outcome::Timeout)
    }
}

/// The reward of one step, by part. The total is their sum.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RewardParts {
    /// Merge-midway term `r_m` (<= 0).
    pub merge: f64,
    /// Braking-caused term `r_b` (<= 0).
    pub braking: f64,
    /// Jerk term `r_j` (<= 0).
    pub jerk: f64,
    /// Terminal reward: success, collision or stop, else 0.
    pub terminal: f64,
}

impl RewardParts {
    /// The step's reward.
    pub fn total(&self) -> f64 {
        self.merge + self.braking + self.jerk + self.terminal
    }
}

/// The midway ratio `w = |g_front - g_back| / (g_front + g_back)`. It is 0
/// when centred and 1 when touching either neighbour. A negative gap (an
/// overlap, which is a collision anyway) would push it outside [0, 1], so it
/// is clamped there.
pub fn midway_ratio(gap_front: f64, gap_back: f64) -> f64 {
    let sum = gap_front + gap_back;
    if sum <= 0.0 {
        return 1.0;
    }
    ((gap_front - gap_back).abs() / sum).clamp(0.0, 1.0)
}

/// Merge-midway term: only while `zone_end <= d_m <= 0`.
pub fn merge_term(cfg: &EnvConfig, obs: &Observation) -> f64 {
    let d = obs.m.d;
    if !(cfg.road.zone_end_d..=0.0).contains(&d) {
        return 0.0;
    }
    let len = cfg.road.vehicle_length;
    let w = midway_ratio(obs.gap_front(len), obs.gap_back(len));
    let speed = ((obs.p1.v + obs.f1.v) / 2.0 - obs.m.v).abs() / cfg.reward.dv_max;
    -cfg.reward.w_m * (w + speed)
}

/// Braking-caused term: while in the control zone, when `f1` braked in this
/// step; normalised by `max(|a_min|, a_max)` of the merging vehicle.
pub fn braking_term(cfg: &EnvConfig, obs: &Observation) -> f64 {
    let d = obs.m.d;
    let in_zone = (cfg.road.zone_end_d..=cfg.road.zone_start_d).contains(&d);
    if !in_zone || obs.f1.a >= 0.0 {
        return 0.0;
    }
    let scale = cfg.merger.a_min.abs().max(cfg.merger.a_max);
    -cfg.reward.w_b * obs.f1.a.abs() / scale
}

/// Jerk term `-w_j |j| / j_max`.
pub fn jerk_term(cfg: &EnvConfig, jerk: f64) -> f64 {
    -cfg.reward.w_j * jerk.abs() / cfg.reward.j_max
}

/// Terminal reward of an outcome.
pub fn terminal_reward(cfg: &EnvConfig, outcome: Option<Outcome>) -> f64 {
    match outcome {
        Some(Outcome::Success) => cfg.reward.success,
        Some(Outcome::Collision) => cfg.reward.collision,
        Some(Outcome::Stop) => cfg.reward.stop,
        Some(Outcome::Timeout) | None => 0.0,
    }
}

/// The outcome of the state after a step, if any (spec 4): collision beats
/// stop, and stop beats success. Timeouts are decided by the env.
pub fn outcome_of(cfg: &EnvConfig, obs: &Observation) -> Option<Outcome> {
    let len = cfg.road.vehicle_length;
    let gap = cfg.episode.collision_gap;
    let exposed = obs.m.d <= cfg.road.junction_length;
    let hit_front = obs.p1.is_real() && obs.gap_front(len) < gap;
    let hit_back = obs.f1.is_real() && obs.gap_back(len) < gap;
    if exposed && (hit_front || hit_back) {
        Some(Outcome::Collision)
    } else if obs.m.v <= 0.0 {
        Some(Outcome::Stop)
    } else if obs.m.d <= cfg.road.zone_end_d {
        Some(Outcome::Success)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::observation::{Kinematics, Sensed};

    fn sensed(d: f64, v: f64, a: f64) -> Sensed {
        Sensed { d, v, a, id: Some(1) }
    }

    /// p1 at d_m - 5 - gf, f1 at d_m + 5 + gb.
    fn obs(d_m: f64, v_m: f64, gf: f64, gb: f64, v_p1: f64, v_f1: f64, a_f1: f64) -> Observation {
        Observation {
            p2: sensed(d_m - 150.0, 29.06, 0.0),
            p1: sensed(d_m - 5.0 - gf, v_p1, 0.0),
            m: Kinematics { d: d_m, v: v_m, a: 0.0 },
            f1: sensed(d_m + 5.0 + gb, v_f1, a_f1),
            f2: sensed(d_m + 150.0, 29.06, 0.0),
        }
    }

    #[test]
    fn midway_ratio_is_zero_centred_and_one_touching() {
        assert_eq!(midway_ratio(20.0, 20.0), 0.0);
        assert_eq!(midway_ratio(30.0, 10.0), 0.5);
        assert!((midway_ratio(1e-9, 40.0) - 1.0).abs() < 1e-9);
        assert_eq!(midway_ratio(0.0, 40.0), 1.0);
        assert_eq!(midway_ratio(-1.0, 40.0), 1.0);
    }

    #[test]
    fn merge_term_by_hand() {
        let cfg = EnvConfig::default();
        // d_m = -20, gaps 30 / 10 -> w = 0.5; speeds (24 + 26)/2 = 25 vs 23 -> 2/5.
        let o = obs(-20.0, 23.0, 30.0, 10.0, 24.0, 26.0, 0.0);
        assert!((merge_term(&cfg, &o) - -0.015 * 0.9).abs() < 1e-15);
        // Centred and at the mean speed: 0.
        assert_eq!(merge_term(&cfg, &obs(-20.0, 25.0, 20.0, 20.0, 24.0, 26.0, 0.0)), 0.0);
        // Before the merge point or past the zone: not applied.
        assert_eq!(merge_term(&cfg, &obs(0.5, 23.0, 30.0, 10.0, 24.0, 26.0, 0.0)), 0.0);
        assert_eq!(merge_term(&cfg, &obs(-100.5, 23.0, 30.0, 10.0, 24.0, 26.0, 0.0)), 0.0);
        assert!(merge_term(&cfg, &obs(0.0, 23.0, 30.0, 10.0, 24.0, 26.0, 0.0)) < 0.0);
        assert!(merge_term(&cfg, &obs(-100.0, 23.0, 30.0, 10.0, 24.0, 26.0, 0.0)) < 0.0);
    }

    #[test]
    fn braking_term_only_when_f1_brakes_inside_the_zone() {
        let cfg = EnvConfig::default();
        // -0.015 * 3 / 4.5 = -0.01.
        let o = obs(50.0, 25.0, 30.0, 10.0, 24.0, 26.0, -3.0);
        assert!((braking_term(&cfg, &o) - -0.01).abs() < 1e-15);
        assert_eq!(braking_term(&cfg, &obs(50.0, 25.0, 30.0, 10.0, 24.0, 26.0, 1.0)), 0.0);
        assert_eq!(braking_term(&cfg, &obs(-100.5, 25.0, 30.0, 10.0, 24.0, 26.0, -3.0)), 0.0);
        assert_eq!(braking_term(&cfg, &obs(100.5, 25.0, 30.0, 10.0, 24.0, 26.0, -3.0)), 0.0);
    }

    #[test]
    fn jerk_and_terminal_rewards() {
        let mut cfg = EnvConfig::default();
        cfg.reward.w_j = 0.006;
        // j = (1.0 - (-0.5)) / 0.1 = 15 m/s^3 -> -0.006 * 15 / 3 = -0.03.
        assert!((jerk_term(&cfg, -15.0) - -0.03).abs() < 1e-15);
        assert_eq!(terminal_reward(&cfg, Some(Outcome::Success)), 1.0);
        assert_eq!(terminal_reward(&cfg, Some(Outcome::Collision)), -1.0);
        assert_eq!(terminal_reward(&cfg, Some(Outcome::Stop)), -0.5);
        assert_eq!(terminal_reward(&cfg, Some(Outcome::Timeout)), 0.0);
        assert_eq!(terminal_reward(&cfg, None), 0.0);
        assert!(!Outcome::Timeout.is_terminal() && Outcome::Stop.is_terminal());
        let parts = RewardParts { merge: -0.1, braking: -0.2, jerk: -0.3, terminal: 1.0 };
        assert!((parts.total() - 0.4).abs() < 1e-15);
    }

    #[test]
    fn outcomes_and_their_priority() {
        let cfg = EnvConfig::default();
        // Gap 2.4 m behind, on the main road: collision.
        assert_eq!(outcome_of(&cfg, &obs(-5.0, 20.0, 30.0, 2.4, 20.0, 20.0, 0.0)), Some(Outcome::Collision));
        // Inside the junction area counts too, on the ramp before it does not.
        assert_eq!(outcome_of(&cfg, &obs(8.0, 20.0, 2.0, 30.0, 20.0, 20.0, 0.0)), Some(Outcome::Collision));
        assert_eq!(outcome_of(&cfg, &obs(12.0, 20.0, 2.0, 30.0, 20.0, 20.0, 0.0)), None);
        assert_eq!(outcome_of(&cfg, &obs(-5.0, 20.0, 2.5, 2.5, 20.0, 20.0, 0.0)), None);
        // Stop beats success, collision beats stop.
        assert_eq!(outcome_of(&cfg, &obs(-100.0, 0.0, 30.0, 30.0, 20.0, 20.0, 0.0)), Some(Outcome::Stop));
        assert_eq!(outcome_of(&cfg, &obs(-5.0, 0.0, 30.0, 1.0, 20.0, 20.0, 0.0)), Some(Outcome::Collision));
        assert_eq!(outcome_of(&cfg, &obs(-100.0, 20.0, 30.0, 30.0, 20.0, 20.0, 0.0)), Some(Outcome::Success));
        assert_eq!(outcome_of(&cfg, &obs(-99.9, 20.0, 30.0, 30.0, 20.0, 20.0, 0.0)), None);
    }
}
