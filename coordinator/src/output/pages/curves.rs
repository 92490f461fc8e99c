//! A sweep page's training curves, overlaid as TensorBoard and W&B show
//! them: one panel per `w_j`, each seed's smoothed training return as a
//! thin line in its colour, and the weight's mean over its seeds with the
//! band from their lowest to their highest; smoothing and the x axis
//! (training step, or wall time) are part of the page's query string
//! (`?smooth=0.9&axis=wall`). A run that collapses and recovers stands out
//! from its seeds in its weight's panel.

use std::collections::HashMap;
use std::fmt::Write;
use std::sync::Arc;

use super::chart::{Axis, Chart, Mark};
use super::{colour_of, esc, option, weight, GREY, IQM, MAX_SEED_LINES};
use crate::model::ids::JobId;
use crate::query::curves::{smooth, Binned, BINS};

/// The smoothings offered (TensorBoard's weight), the first the default.
pub const SMOOTHINGS: [f64; 6] = [0.6, 0.0, 0.8, 0.9, 0.95, 0.99];
/// Most runs whose curves a page draws (our choice): each costs a read of
/// its records once, and some 2 KB of the page; past it the section says
/// so, and each run's page still draws its own.
pub const MAX_CURVES: usize = 600;
/// Most weights given a panel (our choice).
const MAX_PANELS: usize = 24;

/// The x axis of the curves.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum XAxis {
    /// Training steps.
    #[default]
    Step,
    /// Wall time: each run's steps spread evenly over its wall time so far.
    Wall,
}

/// How the curves are shown.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CurvesView {
    /// TensorBoard's smoothing weight, one of [`SMOOTHINGS`].
    pub smooth: f64,
    pub axis: XAxis,
}

impl Default for CurvesView {
    fn default() -> Self {
        Self { smooth: SMOOTHINGS[0], axis: XAxis::Step }
    }
}

impl CurvesView {
    /// The view the query's `smooth` and `axis` name (absent: the
    /// default); a bad value is its field and why.
    pub fn parse(smooth: Option<&str>, axis: Option<&str>) -> Result<Self, (&'static str, String)> {
        let smooth = match smooth {
            None => SMOOTHINGS[0],
            Some(s) => s.parse::<f64>().ok().filter(|v| SMOOTHINGS.contains(v)).ok_or_else(|| {
                let offered: Vec<String> = SMOOTHINGS.iter().map(|v| v.to_string()).collect();
                ("smooth", format!("{s:?} is none of {}", offered.join(", ")))
            })?,
        };
        let axis = match axis {
            None | Some("step") => XAxis::Step,
            Some("wall") => XAxis::Wall,
            Some(a) => return Err(("axis", format!("{a:?} is neither step nor wall"))),
        };
        Ok(Self { smooth, axis })
    }

    /// Its query-string parts, those that differ from the default.
    pub fn query(&self) -> Vec<String> {
        let mut parts = vec![];
        if self.smooth != SMOOTHINGS[0] {
            parts.push(format!("smooth={}", self.smooth));
        }
        if self.axis == XAxis::Wall {
            parts.push("axis=wall".to_owned());
        }
        parts
    }
}

/// One run's curve and where it stands.
pub struct RunCurve<'a> {
    pub id: &'a JobId,
    pub w_j: f64,
    pub seed: u64,
    /// Steps done, and its wall time so far (or in all), for the wall axis.
    pub step: u64,
    pub seconds: Option<f64>,
}

/// A run's smoothed line: per bin it reached, `(bin, x, return)`.
type Line = Vec<(usize, f64, f64)>;

/// One run's smoothed line.
fn line(r: &RunCurve<'_>, b: &Binned, view: &CurvesView) -> Line {
    let ys = smooth(&b.bins.iter().map(|(_, v)| *v).collect::<Vec<_>>(), view.smooth);
    // Thousands of steps, minutes: ticks a panel's width can hold.
    let x = |i: usize| match view.axis {
        XAxis::Step => Some(b.end_step(i) as f64 / 1000.0),
        XAxis::Wall => r.seconds.map(|s| s / 60.0 * b.end_step(i).min(r.step) as f64 / r.step.max(1) as f64),
    };
    b.bins.iter().zip(ys).filter_map(|(&(i, _), y)| Some((i, x(i)?, y))).collect()
}

/// The mean over `lines` at each bin that two or more reached, with the
/// lowest and highest: `(x, mean, lo, hi)`, `x` the mean of the lines'
/// own x there. A line that skipped a bin holds its last value there.
fn mean_band(lines: &[Line]) -> Vec<(f64, f64, f64, f64)> {
    let mut out = vec![];
    let mut at = vec![0usize; lines.len()];
    for i in 0..BINS {
        let mut now = vec![];
        for (l, k) in lines.iter().zip(at.iter_mut()) {
            while *k + 1 < l.len() && l[*k + 1].0 <= i {
                *k += 1;
            }
            // Reached bin i: a bin at or past it exists.
            if l.first().is_some_and(|p| p.0 <= i) && l.last().is_some_and(|p| p.0 >= i) {
                now.push((l[*k].1, l[*k].2, l[*k].0 == i));
            }
        }
        if now.len() >= 2 {
            let n = now.len() as f64;
            // Where the lines that have this bin put it (a held value's own
            // x is an earlier bin's).
            let here: Vec<f64> = now.iter().filter(|p| p.2).map(|p| p.0).collect();
            let x = if here.is_empty() {
                now.iter().map(|p| p.0).sum::<f64>() / n
            } else {
                here.iter().sum::<f64>() / here.len() as f64
            };
            let (lo, hi) = now.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
            out.push((x, now.iter().map(|p| p.1).sum::<f64>() / n, lo, hi));
        }
    }
    out
}

/// The form that changes the smoothing and the x axis.
fn controls(view: &CurvesView, hidden: &str) -> String {
    let smooths: String =
        SMOOTHINGS.iter().map(|&s| option(&s.to_string(), &s.to_string(), view.smooth == s)).collect();
    let axes = option("step", "training step", view.axis == XAxis::Step)
        + &option("wall", "wall time", view.axis == XAxis::Wall);
    format!(
        r#"<form method="get" class="filter curves-filter">{hidden}<label for="c-smooth">Smoothing</label> <select id="c-smooth" name="smooth">{smooths}</select> <label for="c-axis">x axis</label> <select id="c-axis" name="axis">{axes}</select> <button>Draw</button></form>"#
    )
}

/// The section of a sweep of `runs` runs, past [`MAX_CURVES`]: its
/// controls and a note, no curves (nothing of them is read).
pub fn left_out(runs: usize, view: &CurvesView, hidden: &str) -> String {
    controls(view, hidden)
        + &format!(
            r#"<p class="note">{runs} runs: the curves are left out past {MAX_CURVES}; each run's page draws its own.</p>"#
        )
}

/// The section: its controls (`hidden` holds the rest of the page's view
/// as hidden inputs), then a panel per weight of `grid`.
pub fn section(
    runs: &[RunCurve<'_>],
    binned: &HashMap<JobId, Arc<Binned>>,
    (grid, seeds): (&[f64], &[u64]),
    view: &CurvesView,
    hidden: &str,
) -> String {
    if runs.len() > MAX_CURVES {
        return left_out(runs.len(), view, hidden);
    }
    let mut out = controls(view, hidden);
    let mut figures = String::new();
    let x_label = match view.axis {
        XAxis::Step => "training steps (thousands)",
        XAxis::Wall => "wall time (minutes)",
    };
    let mut panels = 0;
    for &w in grid.iter().take(MAX_PANELS) {
        let these: Vec<(&RunCurve, Line)> = runs
            .iter()
            .filter(|r| r.w_j == w)
            .filter_map(|r| Some((r, line(r, binned.get(r.id)?, view))))
            .filter(|(_, l)| !l.is_empty())
            .take(MAX_SEED_LINES)
            .collect();
        if these.is_empty() {
            continue;
        }
        panels += 1;
        let lines: Vec<Line> = these.iter().map(|(_, l)| l.clone()).collect();
        let band = mean_band(&lines);
        let xs = lines.iter().flatten().map(|p| p.1);
        let ys = lines.iter().flatten().map(|p| p.2);
        let mut c = Chart::new(320.0, 220.0, Axis::linear(x_label, xs, &[0.0]), Axis::linear("return", ys, &[]));
        let area: Vec<(f64, f64)> =
            band.iter().map(|p| (p.0, p.2)).chain(band.iter().rev().map(|p| (p.0, p.3))).collect();
        c.area(&area, "band", GREY);
        for (r, l) in &these {
            let pts: Vec<(f64, f64)> = l.iter().map(|p| (p.1, p.2)).collect();
            let mark = Mark {
                title: format!("run {} · w_j {} · seed {}", r.id, r.w_j, r.seed),
                href: Some(format!("/runs/{}", r.id)),
            };
            c.titled_line(&pts, "curve", colour_of(seeds, r.seed), &mark);
        }
        c.line(&band.iter().map(|p| (p.0, p.1)).collect::<Vec<_>>(), "iqm-line", IQM);
        let caption = format!("w_j = {} · {} seeds", weight(w), these.len());
        let _ = write!(figures, r#"<figure><figcaption>{}</figcaption>{}</figure>"#, esc(&caption), c.finish(&caption));
    }
    let _ = write!(out, r#"<div class="panels curves">{figures}</div>"#);
    if panels == 0 {
        out += r#"<p class="empty">The curves appear once a run has reported its first episodes.</p>"#;
    } else if grid.len() > MAX_PANELS {
        let _ = write!(out, r#"<p class="note">The first {MAX_PANELS} of {} weights are drawn.</p>"#, grid.len());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::query::curves::bin;

    #[test]
    fn the_view_is_its_query_and_a_bad_value_names_its_field() {
        assert_eq!(CurvesView::parse(None, None), Ok(CurvesView::default()));
        let v = CurvesView::parse(Some("0.9"), Some("wall")).unwrap();
        assert_eq!((v.smooth, v.axis, v.query()), (0.9, XAxis::Wall, vec!["smooth=0.9".into(), "axis=wall".into()]));
        assert_eq!(CurvesView::default().query(), Vec::<String>::new());
        assert_eq!(CurvesView::parse(Some("0.5"), None).unwrap_err().0, "smooth");
        assert_eq!(CurvesView::parse(Some("nan"), None).unwrap_err().0, "smooth");
        assert_eq!(CurvesView::parse(None, Some("time")).unwrap_err().0, "axis");
    }

    #[test]
    fn the_mean_and_band_hold_where_two_lines_reach_by_hand() {
        // Line a reaches bins 0..=2, b bins 0 and 2 (holding 1.0 at bin 1),
        // c only bin 0.
        let a = vec![(0, 0.0, 1.0), (1, 1.0, 3.0), (2, 2.0, 5.0)];
        let b = vec![(0, 0.0, -1.0), (2, 2.0, 1.0)];
        let c = vec![(0, 0.0, 3.0)];
        let m = mean_band(&[a, b, c]);
        assert_eq!(m, [(0.0, 1.0, -1.0, 3.0), (1.0, 1.0, -1.0, 3.0), (2.0, 3.0, 1.0, 5.0)]);
    }

    #[test]
    fn a_panel_per_weight_draws_each_seed_and_the_mean_and_a_collapse_shows() {
        let (a, b, c) = (JobId("a".into()), JobId("b".into()), JobId("c".into()));
        let steady: Vec<(u64, f64, u64)> = (1..=100).map(|i| (i * 10, 0.5, 1)).collect();
        // Seed 2 falls from 0.5 to -1 at 60% of its budget and comes back.
        let collapse: Vec<(u64, f64, u64)> =
            (1..=100).map(|i| (i * 10, if (60..70).contains(&i) { -1.0 } else { 0.5 }, 1)).collect();
        let binned = HashMap::from([
            (a.clone(), Arc::new(bin(steady.clone(), 1000))),
            (b.clone(), Arc::new(bin(collapse, 1000))),
            (c.clone(), Arc::new(bin(steady, 1000))),
        ]);
        let run = |id, w_j, seed| RunCurve { id, w_j, seed, step: 1000, seconds: Some(120.0) };
        let runs = [run(&a, 0.0, 1), run(&b, 0.0, 2), run(&c, 0.01, 1)];
        let view = CurvesView { smooth: 0.0, axis: XAxis::Step };
        let html = section(&runs, &binned, (&[0.0, 0.01], &[1, 2]), &view, "<input name=x>");
        assert!(html.contains("<input name=x>") && html.contains(r#"<option value="0" selected>"#), "{html}");
        assert_eq!(html.matches("<figure>").count(), 2, "{html}");
        assert!(html.contains("w_j = 0 · 2 seeds") && html.contains("w_j = 0.01 · 1 seeds"), "{html}");
        assert_eq!(html.matches(r#"class="curve""#).count(), 3);
        // Two seeds at w_j 0: a mean line and a band; one at 0.01: neither.
        assert_eq!(html.matches(r#"class="iqm-line""#).count(), 1);
        assert!(html.contains("run b · w_j 0 · seed 2") && html.contains(r#"href="/runs/b""#));
        // The collapse reaches -1 on the y axis: a tick at -1.0 or below.
        assert!(html.contains(">-1.0<") || html.contains(">-1<"), "{html}");
        let wall = section(&runs, &binned, (&[0.0, 0.01], &[1, 2]), &CurvesView { axis: XAxis::Wall, ..view }, "");
        assert!(wall.contains("wall time (minutes)") && wall.contains(">2.0<"), "120 s is 2 minutes: {wall}");
        let none = section(&[], &HashMap::new(), (&[0.0], &[]), &view, "");
        assert!(none.contains("appear once a run has reported"), "{none}");
    }
}
