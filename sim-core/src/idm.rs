//! The Intelligent Driver Model as SUMO steps it (spec section 2).
//!
//! This is a pure function of one vehicle's state and its leader's, so that
//! it can be checked against SUMO itself (`tests/sumo_oracle.rs`) and so
//! that the traffic module can update every vehicle in parallel from the
//! state at the start of the step.

use crate::config::IdmConfig;

/// SUMO floors the gap at this value to avoid the singularity at zero.
const MIN_GAP_FLOOR: f64 = 1e-7;
/// The gap SUMO uses for "no leader" in its free-road speed.
const FREE_ROAD_GAP: f64 = 1e6;

/// Precomputed IDM constants shared by all main-road vehicles.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Idm {
    a_max: f64,
    b: f64,
    emergency_decel: f64,
    delta: f64,
    s0: f64,
    /// `2 * sqrt(a_max * b)`, the denominator of the interaction term.
    two_sqrt_ab: f64,
    dt: f64,
}

/// The vehicle directly ahead, as the follower sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leader {
    /// Bumper-to-bumper gap, m.
    pub gap: f64,
    /// The leader's speed at the start of the step, m/s.
    pub speed: f64,
}

impl Idm {
    /// Builds the stepper from validated IDM parameters and the time step.
    pub fn new(cfg: &IdmConfig, dt: f64) -> Self {
        Self {
            a_max: cfg.a_max,
            b: cfg.b,
            emergency_decel: cfg.emergency_decel,
            delta: cfg.delta,
            s0: cfg.s0,
            two_sqrt_ab: 2.0 * (cfg.a_max * cfg.b).sqrt(),
            dt,
        }
    }

    /// `(v / v0)^delta`, with the common delta = 4 done by multiplication.
    #[inline]
    fn speed_term(&self, v: f64, v0: f64) -> f64 {
        let r = v / v0;
        if self.delta == 4.0 {
            let r2 = r * r;
            r2 * r2
        } else {
            r.powf(self.delta)
        }
    }

    /// One IDM speed update `max(0, v + dt * a_idm)` for gap `gap`, leader
    /// speed `v_l` and minimum gap `s0` (SUMO's `_v` with one iteration).
    #[inline]
    fn idm_speed(&self, v: f64, v0: f64, headway: f64, gap: f64, v_l: f64, s0: f64) -> f64 {
        let s_star = s0 + (v * headway + v * (v - v_l) / self.two_sqrt_ab).max(0.0);
        let s = gap.max(MIN_GAP_FLOOR);
        let ratio = s_star / s;
        let acc = self.a_max * (1.0 - self.speed_term(v, v0) - ratio * ratio);
        (v + self.dt * acc).max(0.0)
    }

    /// The IDM acceleration of the continuous model (not the SUMO step).
    /// Neither the step nor insertion uses it: it is here for equilibrium
    /// checks, as in this module's tests.
    pub fn acceleration(&self, v: f64, v0: f64, headway: f64, leader: Option<Leader>) -> f64 {
        let interaction = leader.map_or(0.0, |l| {
            let s_star = self.s0 + (v * headway + v * (v - l.speed) / self.two_sqrt_ab).max(0.0);
            let r = s_star / l.gap.max(MIN_GAP_FLOOR);
            r * r
        });
        self.a_max * (1.0 - self.speed_term(v, v0) - interaction)
    }

    /// The speed after one step, exactly SUMO's IDM step (spec 2): the safe
    /// speed from following and the free road, bounded above by `v0` and the
    /// maximum acceleration, and below by normal braking unless the safe
    /// speed demands emergency braking, which is capped too.
    #[inline]
    pub fn next_speed(&self, v: f64, v0: f64, headway: f64, leader: Option<Leader>) -> f64 {
        let v_follow = leader.map(|l| self.idm_speed(v, v0, headway, l.gap, l.speed, self.s0));
        let v_safe = if v <= v0 {
            let v_free = self.idm_speed(v, v0, headway, FREE_ROAD_GAP, v0, 0.0);
            v_follow.map_or(v_free, |f| f.min(v_free))
        } else {
            v_follow.unwrap_or(f64::INFINITY)
        };
        let v_hi = v0.min(v + self.a_max * self.dt).min(v_safe);
        let v_lo = (v - self.b * self.dt).max(0.0).min(v_safe.max(v - self.emergency_decel * self.dt));
        v_lo.max(v_hi)
    }

    /// The highest speed at which a vehicle can be placed `gap` behind a
    /// leader driving at `v_l` without the IDM wanting to brake for it: the
    /// root of `s_star(v) = gap`, capped at `v0`. `None` when even standing
    /// still is closer than `s0` (spec 2, "our choice" for insertion).
    pub fn insertion_speed(&self, v0: f64, headway: f64, leader: Option<Leader>) -> Option<f64> {
        let Some(l) = leader else { return Some(v0) };
        let room = l.gap - self.s0;
        if room < 0.0 {
            return None;
        }
        // k v^2 + (T - k v_l) v - room = 0 with k = 1 / (2 sqrt(ab)); the
        // positive root. Its s_star is exactly `gap` when the max(0, .) is
        // inactive, which holds at the root since room >= 0.
        let k = 1.0 / self.two_sqrt_ab;
        let lin = headway - k * l.speed;
        let v = (-lin + (lin * lin + 4.0 * k * room).sqrt()) / (2.0 * k);
        Some(v.clamp(0.0, v0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn idm() -> Idm {
        Idm::new(&IdmConfig::default(), 0.1)
    }

    #[test]
    fn from_rest_on_a_free_road_accelerates_at_a_max() {
        let v = idm().next_speed(0.0, 29.06, 1.0, None);
        // (v - 0) / dt = a_max * (1 - 0 - 0) = 2.6 exactly.
        assert!((v / 0.1 - 2.6).abs() < 1e-12, "{v}");
        assert_eq!(idm().acceleration(0.0, 29.06, 1.0, None), 2.6);
    }

    #[test]
    fn first_step_matches_hand_computation() {
        // v = 29, gap 35, leader 29, v0 = 29.06, T = 1:
        // s* = 2.5 + 29 = 31.5; a = 2.6 (1 - (29/29.06)^4 - (31.5/35)^2).
        let a = 2.6 * (1.0 - (29.0f64 / 29.06).powi(4) - 0.81);
        let v = idm().next_speed(29.0, 29.06, 1.0, Some(Leader { gap: 35.0, speed: 29.0 }));
        assert!((v - (29.0 + 0.1 * a)).abs() < 1e-12);
        // SUMO 1.28 printed -2.084593595823243 for this step.
        assert!(((v - 29.0) / 0.1 + 2.084593595823243).abs() < 1e-9);
    }

    /// 2.6 (1 - (25/29.06)^4 - ((2.5 + 25 + 25 * 3 / (2 sqrt(2.6 * 4.5))) / 50)^2).
    const A_MILD: f64 = -0.362730771829;

    #[test]
    fn braking_is_normal_unless_the_gap_forces_more_and_never_past_emergency() {
        let m = idm();
        // A comfortable situation never brakes harder than b.
        // s* = 2.5 + 25 + 25 * 1 / 6.841 = 31.15; a = 2.6 (1 - 0.547 - 0.270) = +0.47.
        let v = m.next_speed(25.0, 29.06, 1.0, Some(Leader { gap: 60.0, speed: 24.0 }));
        assert!(((v - 25.0) / 0.1 - 0.474878871588).abs() < 1e-9, "{v}");
        // Mild braking for a slower leader, well inside [-4.5, 0].
        let v = m.next_speed(25.0, 29.06, 1.0, Some(Leader { gap: 50.0, speed: 22.0 }));
        assert!(((v - 25.0) / 0.1 - A_MILD).abs() < 1e-9, "{v}");
        // A stopped car 3 m ahead at 25 m/s: IDM wants far more than -9.
        let v = m.next_speed(25.0, 29.06, 1.0, Some(Leader { gap: 3.0, speed: 0.0 }));
        assert!(((v - 25.0) / 0.1 + 9.0).abs() < 1e-9, "{v}");
        // A moderately close leader: between -4.5 and -9, exactly v_safe.
        let l = Leader { gap: 20.0, speed: 18.0 };
        let v = m.next_speed(22.0, 29.06, 1.0, Some(l));
        let a = (v - 22.0) / 0.1;
        assert!(a < -4.5 && a > -9.0, "{a}");
        let s_star: f64 = 2.5 + 22.0 + 22.0 * 4.0 / (2.0 * (2.6f64 * 4.5).sqrt());
        let want = 22.0 + 0.1 * 2.6 * (1.0 - (22.0f64 / 29.06).powi(4) - (s_star / 20.0).powi(2));
        assert!((v - want).abs() < 1e-12);
    }

    #[test]
    fn insertion_speed_puts_the_desired_gap_exactly_at_the_gap() {
        let m = idm();
        let l = Leader { gap: 30.0, speed: 15.0 };
        let v = m.insertion_speed(29.06, 1.0, Some(l)).unwrap();
        let s_star = 2.5 + v * 1.0 + v * (v - 15.0) / (2.0 * (2.6f64 * 4.5).sqrt());
        assert!((s_star - 30.0).abs() < 1e-9, "{v} {s_star}");
        assert_eq!(m.insertion_speed(29.06, 1.0, Some(Leader { gap: 2.0, speed: 0.0 })), None);
        assert_eq!(m.insertion_speed(25.0, 1.0, Some(Leader { gap: 500.0, speed: 25.0 })), Some(25.0));
        assert_eq!(m.insertion_speed(25.0, 1.0, None), Some(25.0));
    }
}
