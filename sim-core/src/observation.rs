//! Sensing and the state vector (spec section 5).
//!
//! The merging vehicle sees the two nearest main-road vehicles ahead of its
//! projection (`p1`, `p2`) and behind it (`f1`, `f2`) within the sensing
//! radius. Missing ones are virtual vehicles at the edge of the range,
//! driving at the speed limit.

use serde::{Deserialize, Serialize};

use crate::config::EnvConfig;
use crate::traffic::Vehicle;

/// Number of values in the state vector.
pub const STATE_DIM: usize = 11;

/// One vehicle as the merging vehicle senses it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sensed {
    /// Distance to the merge point, m.
    pub d: f64,
    /// Speed, m/s.
    pub v: f64,
    /// Acceleration in the last step, m/s² (0 for a virtual vehicle). Not
    /// part of the state; kept for the braking reward and traces.
    pub a: f64,
    /// The main-road vehicle's id, or `None` for a virtual vehicle.
    pub id: Option<u64>,
}

impl Sensed {
    fn real(v: &Vehicle) -> Self {
        Self { d: v.d, v: v.v, a: v.a, id: Some(v.id) }
    }

    fn virtual_at(d: f64, v: f64) -> Self {
        Self { d, v, a: 0.0, id: None }
    }

    /// True when this is a real main-road vehicle.
    pub fn is_real(&self) -> bool {
        self.id.is_some()
    }
}

/// Kinematic state of the merging vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Kinematics {
    /// Distance to the merge point, m (the projection's, on the ramp).
    pub d: f64,
    /// Speed, m/s.
    pub v: f64,
    /// Acceleration applied in the last step, m/s².
    pub a: f64,
}

/// What the merging vehicle senses after a reset or a step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Second vehicle ahead.
    pub p2: Sensed,
    /// Nearest vehicle ahead.
    pub p1: Sensed,
    /// The merging vehicle.
    pub m: Kinematics,
    /// Nearest vehicle behind.
    pub f1: Sensed,
    /// Second vehicle behind.
    pub f2: Sensed,
}

impl Observation {
    /// Senses `vehicles` (sorted front-most first) around the merging
    /// vehicle `m`. `behind` is the index of the first vehicle with
    /// `d >= m.d`: those are followers, the rest are preceding vehicles.
    pub(crate) fn sense(cfg: &EnvConfig, vehicles: &[Vehicle], behind: usize, m: Kinematics) -> Self {
        let r = cfg.sensing.radius;
        let v_virtual = cfg.traffic.v_limit;
        let in_range = |v: &Vehicle| (v.d - m.d).abs() <= r;
        let ahead = |k: usize| {
            behind
                .checked_sub(k)
                .map(|i| &vehicles[i])
                .filter(|v| in_range(v))
                .map_or(Sensed::virtual_at(m.d - r, v_virtual), Sensed::real)
        };
        let after = |k: usize| {
            vehicles
                .get(behind + k)
                .filter(|v| in_range(v))
                .map_or(Sensed::virtual_at(m.d + r, v_virtual), Sensed::real)
        };
        Self { p2: ahead(2), p1: ahead(1), m, f1: after(0), f2: after(1) }
    }

    /// The raw state `[d_p2, v_p2, d_p1, v_p1, d_m, v_m, a_m, d_f1, v_f1, d_f2, v_f2]`.
    pub fn to_array(&self) -> [f64; STATE_DIM] {
        [
            self.p2.d, self.p2.v, self.p1.d, self.p1.v, self.m.d, self.m.v, self.m.a, self.f1.d, self.f1.v, self.f2.d,
            self.f2.v,
        ]
    }

    /// The state the network sees (spec 5, our choice): the same 11 values
    /// in the same order, through an invertible affine map, so nothing is
    /// lost. The neighbours' positions are taken relative to the merging
    /// vehicle and divided by the sensing radius, so they lie in [-1, 1]
    /// and the net need not learn to subtract; `d_m` is divided by
    /// `sensing.d_scale`, each speed by `sensing.v_scale` and `a_m` by
    /// `sensing.a_scale`.
    pub fn normalized(&self, cfg: &EnvConfig) -> [f32; STATE_DIM] {
        let s = &cfg.sensing;
        let rel = |d: f64| ((d - self.m.d) / s.radius) as f32;
        let v = |v: f64| (v / s.v_scale) as f32;
        [
            rel(self.p2.d),
            v(self.p2.v),
            rel(self.p1.d),
            v(self.p1.v),
            (self.m.d / s.d_scale) as f32,
            v(self.m.v),
            (self.m.a / s.a_scale) as f32,
            rel(self.f1.d),
            v(self.f1.v),
            rel(self.f2.d),
            v(self.f2.v),
        ]
    }

    /// Bumper-to-bumper gap from the merging vehicle to `p1`, m.
    pub fn gap_front(&self, vehicle_length: f64) -> f64 {
        self.m.d - self.p1.d - vehicle_length
    }

    /// Bumper-to-bumper gap from `f1` to the merging vehicle, m.
    pub fn gap_back(&self, vehicle_length: f64) -> f64 {
        self.f1.d - self.m.d - vehicle_length
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn veh(id: u64, d: f64, v: f64) -> Vehicle {
        Vehicle { id, d, v, a: 0.0, v0: 29.06, headway: 1.0 }
    }

    fn sense(vehicles: &[Vehicle], m_d: f64) -> Observation {
        let behind = vehicles.partition_point(|v| v.d < m_d);
        let m = Kinematics { d: m_d, v: 25.0, a: 0.5 };
        Observation::sense(&EnvConfig::default(), vehicles, behind, m)
    }

    #[test]
    fn order_and_nearest_first() {
        let road = [
            veh(0, -150.0, 20.0),
            veh(1, -60.0, 21.0),
            veh(2, 10.0, 22.0),
            veh(3, 60.0, 23.0),
            veh(4, 90.0, 24.0),
            veh(5, 140.0, 25.0),
        ];
        let o = sense(&road, 40.0);
        assert_eq!((o.p1.id, o.p2.id, o.f1.id, o.f2.id), (Some(2), Some(1), Some(3), Some(4)));
        assert_eq!(o.to_array(), [-60.0, 21.0, 10.0, 22.0, 40.0, 25.0, 0.5, 60.0, 23.0, 90.0, 24.0]);
        let n = o.normalized(&EnvConfig::default());
        // p2 is 100 m ahead: (-60 - 40) / 200; f1 is 20 m behind: 20 / 200.
        assert_eq!((n[0], n[2], n[7], n[9]), (-0.5, -0.15, 0.1, 0.25));
        assert_eq!((n[4], n[6]), (0.4, (0.5 / 4.5) as f32));
        assert_eq!(n[1], (21.0 / 29.06) as f32);
    }

    #[test]
    fn virtual_vehicles_fill_in_beyond_the_sensing_radius() {
        // p2 is 201 m ahead: out of range. Nothing behind at all.
        let road = [veh(0, -161.0, 20.0), veh(1, 10.0, 22.0)];
        let o = sense(&road, 40.0);
        assert_eq!(o.p1.id, Some(1));
        assert_eq!((o.p2.id, o.p2.d, o.p2.v), (None, -160.0, 29.06));
        assert_eq!((o.f1.id, o.f1.d, o.f1.v), (None, 240.0, 29.06));
        assert_eq!((o.f2.id, o.f2.d, o.f2.v), (None, 240.0, 29.06));
        // Exactly 200 m away is still sensed.
        let o = sense(&[veh(7, 240.0, 20.0)], 40.0);
        assert_eq!(o.f1.id, Some(7));
    }

    #[test]
    fn a_follower_becomes_a_leader_when_the_merger_falls_behind_it() {
        let road = [veh(0, -20.0, 25.0), veh(1, 12.0, 25.0)];
        let o = sense(&road, 10.0);
        assert_eq!((o.p1.id, o.f1.id), (Some(0), Some(1)));
        // The merging vehicle slowed down: its projection is now behind 1.
        let o = sense(&road, 12.5);
        assert_eq!((o.p1.id, o.p2.id, o.f1.id), (Some(1), Some(0), None));
        assert_eq!(o.gap_front(5.0), -4.5);
    }
}
