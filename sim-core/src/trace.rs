//! The opt-in per-step trace of an episode, for plots of representative
//! episodes: time, then `d`, `v` and `a` of the merging vehicle and its four
//! neighbours (virtual ones included), then the merging vehicle's jerk.
//!
//! The neighbours are the vehicles that were `p1`, `p2`, `f1` and `f2` at
//! the moment of the merge (the first step at or past the merge point; the
//! last step if the episode ended before it), followed through the whole
//! episode: not whoever is nearest at each step. A neighbour that was
//! virtual at that moment keeps each step's sensed (virtual) value; a step
//! where the followed vehicle is not on the road yet or any more keeps the
//! sensed value too, and says so in [`TraceRow::absent`].

use serde::{Deserialize, Serialize};

use crate::observation::{Observation, Sensed};
use crate::traffic::Vehicle;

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
    /// Which followed neighbours were not on the road at this row (bits
    /// [`P1`], [`P2`], [`F1`], [`F2`]): their values are the row's sensed
    /// ones, and plots leave a gap.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub absent: u8,
}

/// [`TraceRow::absent`]'s bit for `p1`.
pub const P1: u8 = 1;
/// [`TraceRow::absent`]'s bit for `p2`.
pub const P2: u8 = 2;
/// [`TraceRow::absent`]'s bit for `f1`.
pub const F1: u8 = 4;
/// [`TraceRow::absent`]'s bit for `f2`.
pub const F2: u8 = 8;

fn is_zero(b: &u8) -> bool {
    *b == 0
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
            absent: 0,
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

/// A trace being recorded: its rows, and every main-road vehicle at each
/// row, so that the neighbours at the merge can be followed once known.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Tracer {
    rows: Vec<TraceRow>,
    /// Every row's vehicles, flat: row `i`'s are `cars[starts[i]..starts[i + 1]]`.
    cars: Vec<(u64, TracePoint)>,
    starts: Vec<usize>,
    /// The row of the merge, and the ids of `p1`, `p2`, `f1`, `f2` there.
    merge: Option<(usize, [Option<u64>; 4])>,
}

fn ids(obs: &Observation) -> [Option<u64>; 4] {
    [obs.p1.id, obs.p2.id, obs.f1.id, obs.f2.id]
}

impl Tracer {
    /// Starts a new episode's trace with its first row.
    pub fn start(&mut self, obs: &Observation, vehicles: &[Vehicle]) {
        self.rows.clear();
        self.cars.clear();
        self.starts.clear();
        self.merge = None;
        self.push(0.0, obs, 0.0, vehicles, false);
    }

    /// Adds a row at time `t`; `merged` marks the step of the merge.
    pub fn push(&mut self, t: f64, obs: &Observation, jerk: f64, vehicles: &[Vehicle], merged: bool) {
        if merged {
            self.merge = Some((self.rows.len(), ids(obs)));
        }
        self.rows.push(TraceRow::new(t, obs, jerk));
        self.starts.push(self.cars.len());
        self.cars.extend(vehicles.iter().map(|v| (v.id, TracePoint { d: v.d, v: v.v, a: v.a })));
    }

    /// Ends the episode, whose last observation is `last`: every row's
    /// neighbours become the vehicles of the merge (else of `last`).
    pub fn finish(&mut self, last: &Observation) {
        let anchor = self.merge.map_or_else(|| ids(last), |(_, ids)| ids);
        self.starts.push(self.cars.len());
        for (i, row) in self.rows.iter_mut().enumerate() {
            let here = &self.cars[self.starts[i]..self.starts[i + 1]];
            let find = |id: Option<u64>| id.and_then(|id| here.iter().find(|(k, _)| *k == id).map(|c| c.1));
            let mut absent = 0;
            let slots = [(&mut row.p1, P1), (&mut row.p2, P2), (&mut row.f1, F1), (&mut row.f2, F2)];
            for ((slot, bit), id) in slots.into_iter().zip(anchor) {
                match find(id) {
                    Some(p) => *slot = p,
                    None if id.is_some() => absent |= bit,
                    None => {}
                }
            }
            row.absent = absent;
        }
        self.cars.clear();
        self.starts.clear();
    }

    /// The rows so far (followed once the episode has ended).
    pub fn rows(&self) -> &[TraceRow] {
        &self.rows
    }

    /// The row of the merge, once the merging vehicle reached the merge point.
    pub fn merge_row(&self) -> Option<usize> {
        self.merge.map(|(row, _)| row)
    }
}
