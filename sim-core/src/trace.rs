//! The opt-in per-step trace of an episode, for plots of representative
//! episodes: time, then `d`, `v` and `a` of the merging vehicle and its four
//! neighbours (virtual ones included), then the merging vehicle's jerk.

use serde::{Deserialize, Serialize};

use crate::observation::{Observation, Sensed};

/// Position, speed and acceleration of one vehicle at one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TracePoint {
    /// Distance to the merge point, m.
    pub d: f64,
    /// Speed, m/s.
    pub v: f64,
    /// Acceleration, m/s².
    pub a: f64,
}

/// One row of a trace.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TraceRow {
    /// Time since the episode started, s.
    pub t: f64,
    /// The merging vehicle.
    pub m: TracePoint,
    /// Nearest vehicle ahead.
    pub p1: TracePoint,
    /// Second vehicle ahead.
    pub p2: TracePoint,
    /// Nearest vehicle behind.
    pub f1: TracePoint,
    /// Second vehicle behind.
    pub f2: TracePoint,
    /// The merging vehicle's jerk in the step, m/s³.
    pub jerk: f64,
}

/// Column names of [`TraceRow::to_array`], for CSV headers.
pub const TRACE_COLUMNS: [&str; 17] = [
    "t", "m_d", "m_v", "m_a", "p1_d", "p1_v", "p1_a", "p2_d", "p2_v", "p2_a", "f1_d", "f1_v", "f1_a", "f2_d", "f2_v",
    "f2_a", "jerk",
];

impl TraceRow {
    /// The row for `obs` at time `t`.
    pub fn new(t: f64, obs: &Observation, jerk: f64) -> Self {
        let p = |s: &Sensed| TracePoint { d: s.d, v: s.v, a: s.a };
        Self {
            t,
            m: TracePoint { d: obs.m.d, v: obs.m.v, a: obs.m.a },
            p1: p(&obs.p1),
            p2: p(&obs.p2),
            f1: p(&obs.f1),
            f2: p(&obs.f2),
            jerk,
        }
    }

    /// The row's values in the order of [`TRACE_COLUMNS`].
    pub fn to_array(&self) -> [f64; 17] {
        let mut out = [0.0; 17];
        out[0] = self.t;
        for (k, p) in [self.m, self.p1, self.p2, self.f1, self.f2].iter().enumerate() {
            out[1 + 3 * k..4 + 3 * k].copy_from_slice(&[p.d, p.v, p.a]);
        }
        out[16] = self.jerk;
        out
    }
}
