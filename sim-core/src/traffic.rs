//! Main-road traffic (spec section 2): a single lane of IDM vehicles that
//! enter upstream at random and leave downstream.
//!
//! Vehicles are kept in one `Vec` sorted by `d`, front-most first. There is
//! no overtaking on one lane, so the order never changes: insertion is a
//! push at the back, leaving is a drain at the front, and the storage is
//! reused, so a step allocates nothing once the road has filled. Ids grow in
//! order of entry, so a smaller id is always further ahead; the env uses
//! that to count order changes without tracking individual vehicles.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::config::EnvConfig;
use crate::idm::{Idm, Leader};

/// Room for this many vehicles is reserved up front; the road holds about a
/// tenth of it in free flow, and about 130 bumper to bumper.
const RESERVED_VEHICLES: usize = 256;

/// One main-road vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Vehicle {
    /// Unique, increasing in order of entry.
    pub id: u64,
    /// Front bumper's distance to the merge point, m.
    pub d: f64,
    /// Speed, m/s.
    pub v: f64,
    /// Acceleration in the last step, m/s².
    pub a: f64,
    /// Desired speed `v_limit * g`, m/s.
    pub v0: f64,
    /// Desired time headway `T`, s.
    pub headway: f64,
}

/// The merging vehicle as main-road vehicles behind it see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Intruder {
    pub d: f64,
    pub v: f64,
}

/// Counters over the whole run, for statistics and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TrafficStats {
    /// Traffic steps simulated since the env was created.
    pub steps: u64,
    /// Insertion tries that drew "a vehicle enters".
    pub arrivals: u64,
    /// Arrivals skipped because not even standing still was safe.
    pub skipped: u64,
}

/// The main road's vehicles and the counters that drive generation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Traffic {
    vehicles: Vec<Vehicle>,
    next_id: u64,
    stats: TrafficStats,
    /// Steps between two insertion tries.
    spawn_every: u64,
}

impl Traffic {
    /// An empty road.
    pub(crate) fn new(cfg: &EnvConfig) -> Self {
        Self {
            vehicles: Vec::with_capacity(RESERVED_VEHICLES),
            next_id: 0,
            stats: TrafficStats::default(),
            spawn_every: cfg.steps(cfg.traffic.spawn_period).max(1),
        }
    }

    /// The vehicles, front-most (smallest `d`) first.
    pub fn vehicles(&self) -> &[Vehicle] {
        &self.vehicles
    }

    /// The id the next vehicle to enter will get.
    pub fn next_id(&self) -> u64 {
        self.next_id
    }

    /// Run-long counters.
    pub fn stats(&self) -> TrafficStats {
        self.stats
    }

    /// Index of the first vehicle at or behind `d` (`d_i >= d`).
    #[inline]
    pub(crate) fn first_behind(&self, d: f64) -> usize {
        self.vehicles.partition_point(|v| v.d < d)
    }

    /// One step of every vehicle, in parallel from the state at the start of
    /// the step, then departures and possibly one arrival. `intruder` is the
    /// merging vehicle when it is close enough to be a leader (spec 1).
    pub(crate) fn step(&mut self, cfg: &EnvConfig, idm: &Idm, rng: &mut ChaCha8Rng, intruder: Option<Intruder>) {
        let len = cfg.road.vehicle_length;
        let dt = cfg.dt;
        let n = self.vehicles.len();
        let intruded = intruder.map(|m| (self.first_behind(m.d), m));
        // Back to front: vehicle i reads vehicle i-1 before i-1 is updated,
        // which is the parallel update without a scratch copy.
        for i in (0..n).rev() {
            let me = self.vehicles[i];
            let leader = match intruded {
                Some((j, m)) if j == i => Some(Leader { gap: me.d - m.d - len, speed: m.v }),
                _ if i > 0 => {
                    let l = self.vehicles[i - 1];
                    Some(Leader { gap: me.d - l.d - len, speed: l.v })
                }
                _ => None,
            };
            let v = idm.next_speed(me.v, me.v0, me.headway, leader);
            let veh = &mut self.vehicles[i];
            veh.a = (v - me.v) / dt;
            veh.v = v;
            // Semi-implicit Euler, as SUMO's default update.
            veh.d = me.d - v * dt;
        }

        let gone = self.vehicles.partition_point(|v| v.d <= cfg.road.exit_d);
        if gone > 0 {
            self.vehicles.drain(..gone);
        }

        self.stats.steps += 1;
        if self.stats.steps.is_multiple_of(self.spawn_every) {
            self.try_spawn(cfg, idm, rng);
        }
    }

    /// One insertion try (spec 2): with the spawn probability a vehicle
    /// enters at the upstream end, at its desired speed or the largest speed
    /// that is safe behind the last vehicle; skipped if none is safe.
    fn try_spawn(&mut self, cfg: &EnvConfig, idm: &Idm, rng: &mut ChaCha8Rng) {
        let t = &cfg.traffic;
        if rng.random::<f64>() >= t.spawn_probability {
            return;
        }
        self.stats.arrivals += 1;
        let z: f64 = rng.sample(StandardNormal);
        let [g_lo, g_hi] = t.speed_factor_range;
        let g = (t.speed_factor_mean + t.speed_factor_std * z).clamp(g_lo, g_hi);
        let [h_lo, h_hi] = cfg.idm.headway_range;
        let headway = rng.random_range(h_lo..=h_hi);
        let v0 = t.v_limit * g;
        let d = cfg.road.entry_d;
        let leader = self.vehicles.last().map(|l| Leader { gap: d - l.d - cfg.road.vehicle_length, speed: l.v });
        let Some(v) = idm.insertion_speed(v0, headway, leader) else {
            self.stats.skipped += 1;
            return;
        };
        self.vehicles.push(Vehicle { id: self.next_id, d, v, a: 0.0, v0, headway });
        self.next_id += 1;
    }

    /// Replaces the road's contents; for tests that need an exact platoon.
    #[cfg(test)]
    pub(crate) fn set_vehicles(&mut self, vehicles: Vec<Vehicle>) {
        self.next_id = vehicles.iter().map(|v| v.id + 1).max().unwrap_or(0);
        self.vehicles = vehicles;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn setup() -> (EnvConfig, Idm, ChaCha8Rng) {
        let cfg = EnvConfig::default();
        let idm = Idm::new(&cfg.idm, cfg.dt);
        (cfg, idm, ChaCha8Rng::seed_from_u64(7))
    }

    #[test]
    fn a_long_platoon_holds_the_equilibrium_gap() {
        let (mut cfg, idm, mut rng) = setup();
        cfg.traffic.spawn_probability = 0.0;
        cfg.road.exit_d = -1e9;
        let (v, v0, t): (f64, f64, f64) = (20.0, 29.06, 1.0);
        // s_e = (s0 + vT) / sqrt(1 - (v/v0)^4) = 22.5 / sqrt(1 - 0.22434) = 25.548...
        let s_e = (2.5 + v * t) / (1.0 - (v / v0).powi(4)).sqrt();
        assert!((s_e - 25.5485).abs() < 1e-3, "{s_e}");
        // The head drives at its own desired speed, so it is in equilibrium too.
        let mut vehicles = vec![Vehicle { id: 0, d: 0.0, v, a: 0.0, v0: v, headway: t }];
        for i in 1..40 {
            let d = vehicles[i - 1].d + 5.0 + s_e;
            vehicles.push(Vehicle { id: i as u64, d, v, a: 0.0, v0, headway: t });
        }
        let mut traffic = Traffic::new(&cfg);
        traffic.set_vehicles(vehicles);
        for _ in 0..3000 {
            traffic.step(&cfg, &idm, &mut rng, None);
        }
        for w in traffic.vehicles().windows(2) {
            let gap = w[1].d - w[0].d - 5.0;
            assert!((gap - s_e).abs() < 1e-6, "gap {gap} vs {s_e}");
            assert!((w[1].v - v).abs() < 1e-6);
        }
    }

    #[test]
    fn long_run_generation_speeds_and_no_collisions() {
        let (cfg, idm, mut rng) = setup();
        let mut traffic = Traffic::new(&cfg);
        let steps = 1_000_000u64;
        let (mut n, mut sum, mut sum_sq) = (0u64, 0.0f64, 0.0f64);
        let mut min_gap = f64::INFINITY;
        let mut min_accel = f64::INFINITY;
        for _ in 0..steps {
            let before = traffic.next_id();
            traffic.step(&cfg, &idm, &mut rng, None);
            if traffic.next_id() > before {
                let g = traffic.vehicles().last().unwrap().v0 / cfg.traffic.v_limit;
                assert!((0.8..=1.2).contains(&g), "speed factor {g}");
                n += 1;
                sum += g;
                sum_sq += g * g;
            }
            for w in traffic.vehicles().windows(2) {
                min_gap = min_gap.min(w[1].d - w[0].d - 5.0);
            }
            for v in traffic.vehicles() {
                min_accel = min_accel.min(v.a);
            }
        }
        let seconds = steps as f64 * cfg.dt;
        let stats = traffic.stats();
        let rate = stats.arrivals as f64 / seconds;
        // 100,000 Bernoulli(0.5) tries: the std of the rate is 0.0016.
        assert!((rate - 0.5).abs() < 0.008, "arrival rate {rate}");
        let inserted = n as f64 / seconds;
        assert!(inserted > 0.49 && inserted <= rate, "insertion rate {inserted}");
        let mean = sum / n as f64;
        let std = (sum_sq / n as f64 - mean * mean).sqrt();
        assert!((mean - 1.0).abs() < 0.003, "mean factor {mean}");
        // N(1, 0.1) clipped at 2 sigma: std = 0.1 * sqrt(0.7385 + 4 * 0.0455) = 0.0959.
        assert!((std - 0.0959).abs() < 0.003, "std factor {std}");
        // IDM keeps the main road collision-free: no gap below zero, and in
        // free traffic nobody comes near the minimum gap.
        assert!(min_gap > 2.5, "minimum gap {min_gap}");
        assert!(min_accel >= -9.0 - 1e-9, "minimum acceleration {min_accel}");
    }
}
