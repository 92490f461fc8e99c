//! Two-objective Pareto geometry, both objectives minimised: fronts,
//! empirical attainment surfaces and hypervolume.
//!
//! Points are `(x, y)` = (collision rate, average jerk) in the sweep, but
//! nothing here knows that.

use serde::{Deserialize, Serialize};

/// A point in objective space.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Point {
    /// First objective (collision rate).
    pub x: f64,
    /// Second objective (average jerk).
    pub y: f64,
}

impl Point {
    /// `self` is at least as good in both objectives and better in one.
    pub fn dominates(&self, o: &Point) -> bool {
        self.x <= o.x && self.y <= o.y && (self.x < o.x || self.y < o.y)
    }
}

/// For each point, whether no other point dominates it. Equal points are
/// both non-dominated.
pub fn nondominated(points: &[Point]) -> Vec<bool> {
    points.iter().map(|p| !points.iter().any(|q| q.dominates(p))).collect()
}

/// The Pareto front as a staircase: non-dominated points without
/// duplicates, by ascending `x` (and so descending `y`).
pub fn front(points: &[Point]) -> Vec<Point> {
    let mut s: Vec<Point> = points.iter().copied().filter(|p| p.x.is_finite() && p.y.is_finite()).collect();
    s.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    let mut out: Vec<Point> = Vec::new();
    for p in s {
        if out.last().is_none_or(|l| p.y < l.y) {
            out.push(p);
        }
    }
    out
}

/// The `k`-th empirical attainment surface of `fronts` (1-based): the
/// minimal points of the region of objective space weakly dominated by at
/// least `k` of the fronts. `k = 1` is the front of their union and
/// `k = fronts.len()` the worst surface. Empty when `k` is 0 or exceeds the
/// number of fronts.
///
/// In two dimensions, the best `y` that front `i` attains at `x` is the
/// step function `y_i(x) = min { p.y : p in F_i, p.x <= x }`; the surface is
/// the `k`-th smallest of those, evaluated where any front has a point.
pub fn attainment(fronts: &[Vec<Point>], k: usize) -> Vec<Point> {
    if k == 0 || k > fronts.len() {
        return Vec::new();
    }
    let mut xs: Vec<f64> = fronts.iter().flatten().map(|p| p.x).filter(|x| x.is_finite()).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    let mut out: Vec<Point> = Vec::new();
    let mut ys = vec![f64::INFINITY; fronts.len()];
    for &x in &xs {
        for (y, f) in ys.iter_mut().zip(fronts) {
            *y = f.iter().filter(|p| p.x <= x).map(|p| p.y).fold(f64::INFINITY, f64::min);
        }
        let mut sorted = ys.clone();
        sorted.sort_by(f64::total_cmp);
        let y = sorted[k - 1];
        if y.is_finite() && out.last().is_none_or(|l| y < l.y) {
            out.push(Point { x, y });
        }
    }
    out
}

/// The surface level reached by a share `p` of `n` runs: `max(1, ceil(p n))`,
/// so 0 is the best surface and 1 the worst.
pub fn level(p: f64, n: usize) -> usize {
    ((p * n as f64).ceil() as usize).clamp(1, n.max(1))
}

/// The area dominated by `points` and bounded by `reference`. Points not
/// strictly better than the reference in both objectives add nothing.
pub fn hypervolume(points: &[Point], reference: Point) -> f64 {
    let inside: Vec<Point> = points.iter().copied().filter(|p| p.x < reference.x && p.y < reference.y).collect();
    let f = front(&inside);
    f.iter().enumerate().map(|(i, p)| (f.get(i + 1).map_or(reference.x, |n| n.x) - p.x) * (reference.y - p.y)).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pts(v: &[(f64, f64)]) -> Vec<Point> {
        v.iter().map(|&(x, y)| Point { x, y }).collect()
    }

    #[test]
    fn front_drops_dominated_points() {
        let p = pts(&[(0.1, 5.0), (0.2, 4.0), (0.15, 6.0), (0.3, 4.0), (0.0, 9.0), (0.2, 4.0)]);
        assert_eq!(nondominated(&p), vec![true, true, false, false, true, true]);
        assert_eq!(front(&p), pts(&[(0.0, 9.0), (0.1, 5.0), (0.2, 4.0)]));
    }

    #[test]
    fn hypervolume_of_a_staircase() {
        // Columns of width 1 and heights 1, 2, 3 under the reference (4, 4).
        let f = pts(&[(1.0, 3.0), (2.0, 2.0), (3.0, 1.0)]);
        assert_eq!(hypervolume(&f, Point { x: 4.0, y: 4.0 }), 6.0);
        // A dominated point and one outside the box change nothing.
        let more = pts(&[(1.0, 3.0), (2.0, 2.0), (3.0, 1.0), (2.5, 2.5), (5.0, 0.0)]);
        assert_eq!(hypervolume(&more, Point { x: 4.0, y: 4.0 }), 6.0);
        assert_eq!(hypervolume(&[], Point { x: 4.0, y: 4.0 }), 0.0);
    }

    #[test]
    fn attainment_surfaces_of_three_runs_by_hand() {
        let fronts =
            vec![pts(&[(0.0, 3.0), (1.0, 1.0)]), pts(&[(0.5, 2.0), (2.0, 0.5)]), pts(&[(1.0, 2.5), (3.0, 0.0)])];
        // Level 1: the front of the union.
        let union: Vec<Point> = fronts.iter().flatten().copied().collect();
        assert_eq!(attainment(&fronts, 1), front(&union));
        assert_eq!(attainment(&fronts, 1), pts(&[(0.0, 3.0), (0.5, 2.0), (1.0, 1.0), (2.0, 0.5), (3.0, 0.0)]));
        // Level 2: at x = 0.5 the attained ys are {3, 2, inf}, the second
        // smallest 3; at 1: {1, 2, 2.5} → 2; at 2: {1, 0.5, 2.5} → 1; at 3: → 0.5.
        assert_eq!(attainment(&fronts, 2), pts(&[(0.5, 3.0), (1.0, 2.0), (2.0, 1.0), (3.0, 0.5)]));
        // Level 3, the worst: the largest of the three.
        assert_eq!(attainment(&fronts, 3), pts(&[(1.0, 2.5), (3.0, 1.0)]));
        assert!(attainment(&fronts, 4).is_empty());
        assert!(attainment(&fronts, 0).is_empty());
    }

    #[test]
    fn levels_of_shares() {
        assert_eq!([0.0, 0.25, 0.5, 0.75, 1.0].map(|p| level(p, 3)), [1, 1, 2, 3, 3]);
        assert_eq!([0.0, 0.25, 0.5, 0.75, 1.0].map(|p| level(p, 10)), [1, 3, 5, 8, 10]);
    }
}
