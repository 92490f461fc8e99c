//! The empirical attainment function (EAF) of a set of fronts, and the
//! difference of two, as moocore's `eafdiff` defines it: at a point `z`
//! of the objective plane (both objectives minimised), `EAF(z)` is the
//! share of the fronts with a point weakly dominating `z`, and the
//! difference `EAF_A(z) - EAF_B(z)` says where on the plane group A
//! attains more often than group B (positive) or less (negative).
//!
//! Both EAFs are step functions whose steps lie on the points'
//! coordinates, so the difference is constant on each cell of the grid
//! those coordinates make. It is computed column by column: between two
//! consecutive x coordinates each front attains exactly the y's above the
//! smallest y it reaches at that x, so each column is a step function of y
//! with one step per front at most, returned as rectangles. moocore
//! (`rectangles=True`) is the oracle (`tests/oracle.rs`): with as many
//! fronts on each side, its values are these times the count.

use serde::{Deserialize, Serialize};

use super::pareto::Point;

/// A rectangle `[x_lo, x_hi) x [y_lo, y_hi)` (a bound may be infinite)
/// on which the difference is `diff`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DiffRect {
    /// Left edge.
    pub x_lo: f64,
    /// Bottom edge.
    pub y_lo: f64,
    /// Right edge (`inf` for the last column).
    #[serde(with = "infinite")]
    pub x_hi: f64,
    /// Top edge (`inf` for the last step).
    #[serde(with = "infinite")]
    pub y_hi: f64,
    /// `EAF_A - EAF_B` on it, in [-1, 1].
    pub diff: f64,
}

/// JSON has no infinity: an open edge is written `null`.
mod infinite {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }
}

/// How many of `fronts` weakly dominate `z`.
pub fn attained(fronts: &[Vec<Point>], z: Point) -> usize {
    fronts.iter().filter(|f| f.iter().any(|p| p.x <= z.x && p.y <= z.y)).count()
}

/// `EAF_A(z) - EAF_B(z)` at one point; 0 where a side has no front.
pub fn difference_at(a: &[Vec<Point>], b: &[Vec<Point>], z: Point) -> f64 {
    share(attained(a, z), a.len()) - share(attained(b, z), b.len())
}

fn share(k: usize, n: usize) -> f64 {
    if n == 0 {
        0.0
    } else {
        k as f64 / n as f64
    }
}

/// The smallest y each front reaches with x at most `x` (`inf` if none).
fn reach(fronts: &[Vec<Point>], x: f64) -> Vec<f64> {
    fronts.iter().map(|f| f.iter().filter(|p| p.x <= x).map(|p| p.y).fold(f64::INFINITY, f64::min)).collect()
}

/// One step of a column: `(y_lo, y_hi, diff)`.
type Step = (f64, f64, f64);

/// The difference of `a`'s and `b`'s EAFs as rectangles with a nonzero
/// difference, column by column (ascending x), each column bottom to top;
/// adjacent columns whose steps are the same are merged.
pub fn difference(a: &[Vec<Point>], b: &[Vec<Point>]) -> Vec<DiffRect> {
    let finite = |p: &&Point| p.x.is_finite() && p.y.is_finite();
    let mut xs: Vec<f64> = a.iter().chain(b).flatten().filter(finite).map(|p| p.x).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    let mut out: Vec<DiffRect> = Vec::new();
    // Where the previous column's rectangles start in `out`, and its steps.
    let mut previous: Option<(usize, Vec<Step>)> = None;
    for (i, &x) in xs.iter().enumerate() {
        let (ra, rb) = (reach(a, x), reach(b, x));
        let mut ys: Vec<f64> = ra.iter().chain(&rb).copied().filter(|y| y.is_finite()).collect();
        ys.sort_by(f64::total_cmp);
        ys.dedup();
        let steps: Vec<Step> = ys
            .iter()
            .enumerate()
            .map(|(j, &y)| {
                let count = |r: &[f64]| r.iter().filter(|&&m| m <= y).count();
                let diff = share(count(&ra), a.len()) - share(count(&rb), b.len());
                (y, ys.get(j + 1).copied().unwrap_or(f64::INFINITY), diff)
            })
            .filter(|s| s.2 != 0.0)
            .collect();
        let x_hi = xs.get(i + 1).copied().unwrap_or(f64::INFINITY);
        match &previous {
            // The same steps as the column before: widen its rectangles.
            Some((start, prev)) if *prev == steps => {
                for r in &mut out[*start..] {
                    r.x_hi = x_hi;
                }
            }
            _ => {
                let start = out.len();
                out.extend(steps.iter().map(|&(y_lo, y_hi, diff)| DiffRect { x_lo: x, y_lo, x_hi, y_hi, diff }));
                previous = Some((start, steps));
            }
        }
    }
    out
}

/// The shares of the box `[0, reference.x] x [0, reference.y]` where A
/// attains more often than B, and where B does than A.
pub fn areas(rects: &[DiffRect], reference: Point) -> (f64, f64) {
    let total = reference.x * reference.y;
    let clip = |lo: f64, hi: f64, top: f64| (hi.min(top) - lo.max(0.0)).max(0.0);
    let (mut a, mut b) = (0.0, 0.0);
    for r in rects {
        let area = clip(r.x_lo, r.x_hi, reference.x) * clip(r.y_lo, r.y_hi, reference.y);
        if r.diff > 0.0 {
            a += area;
        } else {
            b += area;
        }
    }
    if total > 0.0 {
        (a / total, b / total)
    } else {
        (0.0, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pts(v: &[(f64, f64)]) -> Vec<Point> {
        v.iter().map(|&(x, y)| Point { x, y }).collect()
    }

    /// moocore's own `eafdiff` example (its docstring): A1 and A2 of three
    /// sets each.
    fn example() -> (Vec<Vec<Point>>, Vec<Vec<Point>>) {
        let a = vec![pts(&[(3.0, 2.0), (2.0, 3.0)]), pts(&[(2.5, 1.0), (1.0, 2.0)]), pts(&[(1.0, 2.0)])];
        let b = vec![pts(&[(4.0, 2.5), (3.0, 3.0), (2.5, 3.5)]), pts(&[(3.0, 3.0), (2.5, 3.5)]), pts(&[(2.0, 1.0)])];
        (a, b)
    }

    #[test]
    fn the_difference_by_hand_on_moocores_example() {
        let (a, b) = example();
        // By hand at a few points (counts of three sets each side):
        // (1, 2): A's 2nd and 3rd sets, no B set: +2/3.
        // (2, 1): no A set, B's 3rd: -1/3. (2.5, 1): one each: 0.
        // (2, 3): all of A, B's 3rd: +2/3.
        for (z, want) in
            [((1.0, 2.0), 2.0), ((2.0, 1.0), -1.0), ((2.5, 1.0), 0.0), ((2.0, 3.0), 2.0), ((4.0, 3.5), 0.0)]
        {
            let got = difference_at(&a, &b, Point { x: z.0, y: z.1 });
            assert!((got - want / 3.0).abs() < 1e-12, "{z:?}: {got}");
        }
        // The rectangles agree with the point values at every cell centre.
        let rects = difference(&a, &b);
        let coords = |f: fn(&Point) -> f64| {
            let mut v: Vec<f64> = a.iter().chain(&b).flatten().map(f).collect();
            v.sort_by(f64::total_cmp);
            v.dedup();
            let mut mids: Vec<f64> = v.windows(2).map(|w| (w[0] + w[1]) / 2.0).collect();
            mids.push(v[v.len() - 1] + 1.0);
            mids
        };
        for x in coords(|p| p.x) {
            for y in coords(|p| p.y) {
                let inside = rects.iter().find(|r| r.x_lo <= x && x < r.x_hi && r.y_lo <= y && y < r.y_hi);
                let got = inside.map_or(0.0, |r| r.diff);
                assert_eq!(got, difference_at(&a, &b, Point { x, y }), "({x}, {y})");
            }
        }
        // Against itself: nothing.
        assert!(difference(&a, &a).is_empty());
    }

    #[test]
    fn areas_split_the_reference_box() {
        // A attains (0, 0) up; B attains nothing: A more everywhere.
        let a = vec![pts(&[(0.0, 0.0)])];
        let (more, less) = areas(&difference(&a, &[vec![]]), Point { x: 1.0, y: 71.0 });
        assert!((more - 1.0).abs() < 1e-12 && less == 0.0, "{more} {less}");
        // B at (0.5, 35.5): a quarter of the box is where both attain.
        let b = vec![pts(&[(0.5, 35.5)])];
        let (more, less) = areas(&difference(&a, &b), Point { x: 1.0, y: 71.0 });
        assert!((more - 0.75).abs() < 1e-12 && less == 0.0, "{more} {less}");
        let (more, less) = areas(&difference(&b, &a), Point { x: 1.0, y: 71.0 });
        assert!(more == 0.0 && (less - 0.75).abs() < 1e-12);
    }
}
