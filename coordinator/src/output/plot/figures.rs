//! The four figures, drawn on any plotters backend.

use plotters::coord::Shift;
use plotters::prelude::*;
use sim_core::trace::{TracePoint, TraceRow, F1, P1};

use super::{Drawn, Figure, FONT};
use crate::analysis::aggregate::{Group, Report, RunState};
use crate::analysis::pareto::Point;
use crate::analysis::stats::Summary;
use crate::query::runs::SweepData;

/// Episodes in the moving average of the training curves: the same as
/// in a running job's recent return.
pub const SMOOTHING: usize = crate::sched::live::RECENT;
/// Most points drawn per training curve.
const CURVE_POINTS: usize = 400;

/// The study's panels, by metric name (labels and units come from
/// [`sim_core::METRICS`]).
const PANELS: [&str; 9] = [
    "collision_rate",
    "avg_jerk",
    "avg_accel",
    "avg_velocity",
    "merge_behind_rate",
    "merge_ahead_rate",
    "stop_rate",
    "multi_order_change_rate",
    "success_rate",
];

fn color(i: usize) -> RGBColor {
    let (r, g, b) = Palette99::pick(i).rgb();
    RGBColor(r, g, b)
}

/// A padded axis range covering `values`.
fn span(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) =
        values.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| (l.min(v), h.max(v)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = if hi > lo { 0.08 * (hi - lo) } else { 0.5 * lo.abs().max(0.01) };
    (lo - pad, hi + pad)
}

/// A trailing moving average over `window` values.
pub fn smooth(values: &[f64], window: usize) -> Vec<f64> {
    let w = window.max(1);
    let mut sum = 0.0;
    values
        .iter()
        .enumerate()
        .map(|(i, v)| {
            sum += v;
            if i >= w {
                sum -= values[i - w];
            }
            sum / (i + 1).min(w) as f64
        })
        .collect()
}

/// The representative episode of `w_j`: from the finished seed whose
/// average jerk is nearest the median of that weight's seeds, its first
/// merge-ahead trace (else merge-behind, else collision). Returns the seed,
/// the trace's name and its rows.
pub fn representative(data: &SweepData, w_j: f64) -> Option<(u64, String, &[TraceRow])> {
    let mut runs: Vec<_> = data
        .runs
        .iter()
        .filter(|r| r.run.w_j == w_j && r.run.state == RunState::Succeeded && !r.traces.is_empty())
        .filter_map(|r| r.run.metrics.as_ref().map(|m| (m.avg_jerk, r)))
        .collect();
    runs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.run.seed.cmp(&b.1.run.seed)));
    let (_, run) = runs.get(runs.len().checked_sub(1)? / 2)?;
    ["merge_ahead", "merge_behind", "collision"]
        .iter()
        .find_map(|want| run.traces.iter().find(|(n, rows)| n == want && !rows.is_empty()))
        .map(|(n, rows)| (run.run.seed, n.clone(), rows.as_slice()))
}

/// Metric-vs-`w_j` panels.
pub(super) struct Metrics<'a> {
    pub data: &'a SweepData,
    pub report: &'a Report,
}

impl Figure for Metrics<'_> {
    fn size(&self) -> (u32, u32) {
        (1500, 1200)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let title = format!(
            "{}: metrics vs w_j (IQM with {:.0}% bootstrap band; dots are seeds)",
            self.report.name,
            100.0 * self.report.bootstrap.level
        );
        let body = root.titled(&title, (FONT, 24))?;
        let grid = &self.data.grid;
        let n = grid.len();
        let seeds: Vec<u64> = self.report.seed_fronts.iter().map(|s| s.seed).collect();
        let (panels, key) = body.split_vertically(body.dim_in_pixel().1.saturating_sub(LEGEND_HEIGHT));
        seed_legend(&key, &seeds)?;
        for (area, key) in panels.split_evenly((3, 3)).iter().zip(PANELS) {
            let Some(metric) = sim_core::metric(key) else { continue };
            let (read, label) = (metric.read, metric.axis_label());
            let dots: Vec<(f64, f64, usize)> = self
                .data
                .runs
                .iter()
                .filter_map(|r| {
                    let i = grid.iter().position(|w| *w == r.run.w_j)?;
                    let k = seeds.iter().position(|s| *s == r.run.seed).unwrap_or(0);
                    let jitter = (k as f64 - (seeds.len() as f64 - 1.0) / 2.0) * 0.06;
                    r.run.metrics.as_ref().map(|m| (i as f64 + jitter, read(m), k))
                })
                .collect();
            let band: Vec<(f64, f64, f64, f64)> = (0..n)
                .filter_map(|i| {
                    let s = self.report.groups.get(i)?.metric(key)?;
                    Some((i as f64, s.iqm_ci.lo, s.iqm_ci.hi, s.iqm))
                })
                .collect();
            let (y0, y1) = span(dots.iter().map(|d| d.1).chain(band.iter().flat_map(|b| [b.1, b.2])));
            let mut chart = ChartBuilder::on(area)
                .caption(&label, (FONT, 18))
                .margin(10)
                .x_label_area_size(32)
                .y_label_area_size(56)
                .build_cartesian_2d(-0.5..(n as f64 - 0.5), y0..y1)?;
            let tick = |x: &f64| {
                let i = x.round();
                match grid.get(i as usize) {
                    Some(w) if (x - i).abs() < 1e-6 && i >= 0.0 => format!("{w}"),
                    _ => String::new(),
                }
            };
            chart.configure_mesh().x_labels(n.max(2)).x_label_formatter(&tick).x_desc("w_j").draw()?;
            if band.len() > 1 {
                let poly: Vec<(f64, f64)> =
                    band.iter().map(|b| (b.0, b.2)).chain(band.iter().rev().map(|b| (b.0, b.1))).collect();
                chart.draw_series(std::iter::once(Polygon::new(poly, BLUE.mix(0.18).filled())))?;
            }
            chart.draw_series(dots.iter().map(|&(x, y, k)| Circle::new((x, y), 3, color(k).mix(0.7).filled())))?;
            chart.draw_series(LineSeries::new(band.iter().map(|b| (b.0, b.3)), BLUE.stroke_width(2)))?;
            chart.draw_series(band.iter().map(|b| Circle::new((b.0, b.3), 4, BLUE.filled())))?;
        }
        Ok(())
    }
}

/// Height of a figure's legend strip, px.
const LEGEND_HEIGHT: u32 = 36;

/// A legend strip: one coloured dot per seed, in the panels' colours, then
/// the IQM line and its band.
fn seed_legend<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, seeds: &[u64]) -> Drawn
where
    DB::ErrorType: 'static,
{
    let y = (LEGEND_HEIGHT / 2) as i32;
    let mut x = 60;
    for (k, seed) in seeds.iter().enumerate() {
        area.draw(&Circle::new((x, y), 5, color(k).mix(0.7).filled()))?;
        area.draw(&Text::new(format!("seed {seed}"), (x + 10, y - 8), (FONT, 16)))?;
        x += 100;
    }
    area.draw(&PathElement::new(vec![(x, y), (x + 24, y)], BLUE.stroke_width(2)))?;
    area.draw(&Text::new("IQM over seeds", (x + 30, y - 8), (FONT, 16)))?;
    x += 170;
    area.draw(&Rectangle::new([(x, y - 6), (x + 24, y + 6)], BLUE.mix(0.18).filled()))?;
    area.draw(&Text::new("its 95% bootstrap band", (x + 30, y - 8), (FONT, 16)))?;
    Ok(())
}

/// A minimisation staircase through `points` (ascending `x`), closed at
/// the plot's top and right edges.
pub fn staircase(points: &[Point], xmax: f64, ymax: f64) -> Vec<(f64, f64)> {
    let mut v = Vec::with_capacity(2 * points.len() + 1);
    if let Some(first) = points.first() {
        v.push((first.x, ymax));
    }
    for (i, p) in points.iter().enumerate() {
        v.push((p.x, p.y));
        v.push((points.get(i + 1).map_or(xmax, |n| n.x), p.y));
    }
    v
}

/// The Pareto plot's axis ranges: every seed's front and every IQM point,
/// and collision rate 0, where the trade-off lies. A CI reaching past
/// them (w_j = 0's jerk) is cut at the edge ([`clip`]) rather than
/// stretching the view until the front is a corner.
fn pareto_extent(r: &Report) -> ((f64, f64), (f64, f64)) {
    let all: Vec<Point> = r
        .seed_fronts
        .iter()
        .flat_map(|s| s.front.iter().map(|p| Point { x: p.x, y: p.y }))
        .chain(r.groups.iter().filter_map(Group::objectives).map(|(x, y)| Point { x: x.iqm, y: y.iqm }))
        .collect();
    (span(all.iter().map(|p| p.x).chain([0.0])), span(all.iter().map(|p| p.y)))
}

/// Segment `a`–`b` clipped to the box `x` × `y`, and whether each end was
/// cut.
fn clip(a: (f64, f64), b: (f64, f64), x: (f64, f64), y: (f64, f64)) -> ([(f64, f64); 2], [bool; 2]) {
    let c = |p: (f64, f64)| (p.0.clamp(x.0, x.1), p.1.clamp(y.0, y.1));
    ([c(a), c(b)], [c(a) != a, c(b) != b])
}

/// An arrowhead at a cut whisker's end, pointing on along it: `dir` is
/// the whisker's direction in pixels (y down), one of the four axes'.
fn arrow(dir: (i32, i32)) -> Vec<(i32, i32)> {
    let (dx, dy) = dir;
    // Tip at the end, base 7 px back, 4 px either side.
    vec![(0, 0), (-7 * dx - 4 * dy, -7 * dy - 4 * dx), (-7 * dx + 4 * dy, -7 * dy + 4 * dx)]
}

/// The first row at or past the merge point: its time.
fn merge_time(rows: &[TraceRow]) -> Option<f64> {
    rows.iter().find(|r| r.m.d <= 0.0).map(|r| r.t)
}

/// The jerk panel's range, set by every step but the first (the jump from
/// standing acceleration to the first action), and that first step's jerk
/// when it falls outside.
fn jerk_scale(rows: &[TraceRow]) -> ((f64, f64), Option<f64>) {
    let rest = if rows.len() > 2 { &rows[2..] } else { rows };
    let (y0, y1) = span(rest.iter().map(|r| r.jerk));
    let off = rows.get(1).map(|r| r.jerk).filter(|j| !(y0..=y1).contains(j));
    ((y0, y1), off)
}

/// Per-seed fronts and attainment surfaces.
pub(super) struct Pareto<'a> {
    pub report: &'a Report,
}

impl Figure for Pareto<'_> {
    fn size(&self) -> (u32, u32) {
        (1100, 850)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let r = self.report;
        // Every weight's IQM point with its CI on both axes: (x, y, on the front).
        let iqm: Vec<(&Summary, &Summary, &Group)> =
            r.groups.iter().filter_map(|g| g.objectives().map(|(x, y)| (x, y, g))).collect();
        let ((x0, x1), (y0, y1)) = pareto_extent(r);
        let title = format!("{}: collision rate vs average jerk over {} seeds", r.name, r.seed_fronts.len());
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 24))
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(x0.max(-0.01)..x1, y0..y1)?;
        chart.configure_mesh().x_desc("collision rate").y_desc("average |jerk| (m/s³)").draw()?;
        let surface = |name: &str| r.attainment.iter().find(|s| s.name == name).map(|s| s.points.as_slice());
        if let (Some(q25), Some(q75)) = (surface("q25"), surface("q75")) {
            let mut poly = staircase(q25, x1, y1);
            poly.extend(staircase(q75, x1, y1).into_iter().rev());
            chart
                .draw_series(std::iter::once(Polygon::new(poly, BLACK.mix(0.12).filled())))?
                .label("25–75% attainment band")
                .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 16, y + 5)], BLACK.mix(0.12).filled()));
        }
        for (k, s) in r.seed_fronts.iter().enumerate() {
            let pts: Vec<Point> = s.front.iter().map(|p| Point { x: p.x, y: p.y }).collect();
            let c = color(k);
            chart
                .draw_series(LineSeries::new(staircase(&pts, x1, y1), c.mix(0.8).stroke_width(1)))?
                .label(format!("seed {}", s.seed))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2)));
            chart.draw_series(pts.iter().map(|p| Circle::new((p.x, p.y), 3, c.filled())))?;
        }
        if let Some(median) = surface("median") {
            chart
                .draw_series(LineSeries::new(staircase(median, x1, y1), BLACK.stroke_width(3)))?
                .label("median attainment surface")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.stroke_width(3)));
        }
        let style = |front: bool| if front { RED.stroke_width(2) } else { RGBColor(154, 160, 166).stroke_width(2) };
        let view = ((x0.max(-0.01), x1), (y0, y1));
        for (x, y, g) in &iqm {
            let c = style(g.on_front);
            let across = clip((x.iqm_ci.lo, y.iqm), (x.iqm_ci.hi, y.iqm), view.0, view.1);
            let up = clip((x.iqm, y.iqm_ci.lo), (x.iqm, y.iqm_ci.hi), view.0, view.1);
            chart.draw_series([PathElement::new(across.0.to_vec(), c), PathElement::new(up.0.to_vec(), c)])?;
            // Left, right, down and up in pixels, y growing downwards.
            let ends = [(across, [(-1, 0), (1, 0)]), (up, [(0, 1), (0, -1)])];
            for ((at, cut), dirs) in ends {
                for i in (0..2).filter(|&i| cut[i]) {
                    chart.draw_series([EmptyElement::at(at[i]) + Polygon::new(arrow(dirs[i]), c.color.filled())])?;
                }
            }
        }
        for front in [true, false] {
            let these = iqm.iter().filter(|(_, _, g)| g.on_front == front);
            let drawn = chart.draw_series(these.map(|(x, y, _)| Cross::new((x.iqm, y.iqm), 6, style(front))))?;
            let label =
                if front { "IQM over seeds, 95% CI (on the front)" } else { "IQM over seeds, 95% CI (dominated)" };
            drawn.label(label).legend(move |(x, y)| Cross::new((x + 8, y), 5, style(front)));
        }
        chart.draw_series(
            iqm.iter().map(|(x, y, g)| Text::new(format!(" w_j={}", g.w_j), (x.iqm, y.iqm), (FONT, 14))),
        )?;
        chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
        Ok(())
    }
}

/// Smoothed training return per seed, one panel per `w_j`.
pub(super) struct Training<'a> {
    pub data: &'a SweepData,
}

impl Figure for Training<'_> {
    fn size(&self) -> (u32, u32) {
        let cols = (self.data.grid.len() as f64).sqrt().ceil().max(1.0) as u32;
        (500 * cols, 380 * self.data.grid.len().div_ceil(cols as usize).max(1) as u32 + 40)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let title = format!("{}: training return per episode ({SMOOTHING}-episode moving average)", self.data.name);
        let body = root.titled(&title, (FONT, 22))?;
        let n = self.data.grid.len();
        let cols = (n as f64).sqrt().ceil().max(1.0) as usize;
        let areas = body.split_evenly((n.div_ceil(cols).max(1), cols));
        let mut seeds: Vec<u64> = self.data.runs.iter().map(|r| r.run.seed).collect();
        seeds.sort_unstable();
        seeds.dedup();
        for (area, &w_j) in areas.iter().zip(&self.data.grid) {
            let curves: Vec<(usize, Vec<(f64, f64)>)> = self
                .data
                .runs
                .iter()
                .filter(|r| r.run.w_j == w_j && !r.records.is_empty())
                .map(|r| {
                    let ret: Vec<f64> = r.records.iter().map(|e| e.episode_return).collect();
                    let sm = smooth(&ret, SMOOTHING);
                    let every = r.records.len().div_ceil(CURVE_POINTS).max(1);
                    let pts = r.records.iter().zip(sm).step_by(every).map(|(e, y)| (e.end_step as f64, y)).collect();
                    (seeds.iter().position(|s| *s == r.run.seed).unwrap_or(0), pts)
                })
                .collect();
            let (x0, x1) = span(curves.iter().flat_map(|c| c.1.iter().map(|p| p.0)).chain([0.0]));
            let (y0, y1) = span(curves.iter().flat_map(|c| c.1.iter().map(|p| p.1)));
            let mut chart = ChartBuilder::on(area)
                .caption(format!("w_j = {w_j}"), (FONT, 18))
                .margin(10)
                .x_label_area_size(32)
                .y_label_area_size(56)
                .build_cartesian_2d(x0.max(0.0)..x1, y0..y1)?;
            let steps = |x: &f64| if *x >= 1000.0 { format!("{:.0}k", x / 1000.0) } else { format!("{x:.0}") };
            chart
                .configure_mesh()
                .x_desc("training step")
                .y_desc("return")
                .x_labels(5)
                .x_label_formatter(&steps)
                .draw()?;
            for (k, pts) in curves {
                let c = color(k);
                chart
                    .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
                    .label(format!("seed {}", seeds.get(k).copied().unwrap_or_default()))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2)));
            }
            chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
        }
        Ok(())
    }
}

/// One representative episode.
pub(super) struct Episode<'a> {
    pub w_j: f64,
    pub seed: u64,
    pub name: String,
    pub rows: &'a [TraceRow],
}

impl Figure for Episode<'_> {
    fn size(&self) -> (u32, u32) {
        (1200, 900)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let title = format!("representative episode ({}) of w_j = {}, seed {}", self.name, self.w_j, self.seed);
        let body = root.titled(&title, (FONT, 22))?;
        type Read = fn(&TracePoint) -> f64;
        let panels: [(&str, Read); 3] =
            [("d: distance to merge point (m)", |p| p.d), ("v (m/s)", |p| p.v), ("a (m/s²)", |p| p.a)];
        let areas = body.split_evenly((2, 2));
        let t: Vec<f64> = self.rows.iter().map(|r| r.t).collect();
        let (t0, t1) = span(t.iter().copied());
        type Vehicle = fn(&TraceRow) -> TracePoint;
        // p1 and f1 are the vehicles ahead and behind at the merge,
        // followed through the episode (`sim_core::trace`).
        // A gap where the followed vehicle is off the road (its bit).
        let vehicles: [(&str, Vehicle, RGBColor, u8); 3] = [
            ("m", |r| r.m, RED, 0),
            ("p1 (ahead at the merge)", |r| r.p1, BLUE, P1),
            ("f1 (behind at the merge)", |r| r.f1, RGBColor(0, 140, 0), F1),
        ];
        let merge = merge_time(self.rows);
        for (area, (label, read)) in areas.iter().zip(panels) {
            let (y0, y1) = span(self.rows.iter().flat_map(|r| vehicles.map(|v| read(&(v.1)(r)))));
            let mut chart = ChartBuilder::on(area)
                .caption(label, (FONT, 18))
                .margin(10)
                .x_label_area_size(32)
                .y_label_area_size(56)
                .build_cartesian_2d(t0..t1, y0..y1)?;
            chart.configure_mesh().x_desc("t (s)").draw()?;
            for (name, get, c, bit) in vehicles {
                let runs = self.rows.split(|r| r.absent & bit != 0).filter(|run| !run.is_empty());
                let paths = runs.map(|run| {
                    PathElement::new(run.iter().map(|r| (r.t, read(&get(r)))).collect::<Vec<_>>(), c.stroke_width(2))
                });
                chart
                    .draw_series(paths)?
                    .label(name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2)));
            }
            if let Some(t) = merge {
                chart
                    .draw_series(DashedLineSeries::new([(t, y0), (t, y1)], 6, 4, BLACK.stroke_width(1)))?
                    .label("merge")
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.stroke_width(1)));
            }
            chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
        }
        if let Some(area) = areas.get(3) {
            // The first step's jerk is drawn (clamped), not setting the scale.
            let ((y0, y1), off) = jerk_scale(self.rows);
            let caption = match off {
                Some(j) => format!("jerk of m (m/s³); the first step's {j:.1} is off the scale"),
                None => "jerk of m (m/s³)".to_owned(),
            };
            let mut chart = ChartBuilder::on(area)
                .caption(caption, (FONT, 18))
                .margin(10)
                .x_label_area_size(32)
                .y_label_area_size(56)
                .build_cartesian_2d(t0..t1, y0..y1)?;
            chart.configure_mesh().x_desc("t (s)").draw()?;
            let line = self.rows.iter().map(|r| (r.t, r.jerk.clamp(y0, y1)));
            chart.draw_series(LineSeries::new(line, RED.stroke_width(2)))?;
            if let Some(t) = merge {
                chart.draw_series(DashedLineSeries::new([(t, y0), (t, y1)], 6, 4, BLACK.stroke_width(1)))?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_average_by_hand() {
        assert_eq!(smooth(&[1.0, 3.0, 5.0, 7.0], 2), vec![1.0, 2.0, 4.0, 6.0]);
        assert_eq!(smooth(&[2.0, 4.0], 10), vec![2.0, 3.0]);
    }

    fn row(t: f64, d: f64, jerk: f64) -> TraceRow {
        let p = TracePoint { d, v: 20.0, a: 0.0 };
        TraceRow { t, m: p, p1: p, p2: p, f1: p, f2: p, jerk, absent: 0 }
    }

    #[test]
    fn the_jerk_scale_leaves_out_the_first_step_and_the_merge_is_the_first_row_past_the_point() {
        let rows =
            [row(0.0, 5.0, 0.0), row(0.1, 3.0, 20.0), row(0.2, 1.0, 1.0), row(0.3, -1.0, -1.0), row(0.4, -3.0, 0.5)];
        let ((lo, hi), off) = jerk_scale(&rows);
        // span pads [-1, 1] by 8% of its width.
        assert!((lo - -1.16).abs() < 1e-12 && (hi - 1.16).abs() < 1e-12, "{lo} {hi}");
        assert_eq!(off, Some(20.0));
        assert_eq!(jerk_scale(&rows[..2]).1, None, "no other step: the first one sets the scale");
        assert_eq!(merge_time(&rows), Some(0.3));
        assert_eq!(merge_time(&rows[..3]), None);
    }

    #[test]
    fn a_whisker_is_cut_at_the_view_and_its_arrow_points_on() {
        let (ends, cut) = clip((0.5, 2.0), (0.5, 70.0), (0.0, 1.0), (0.0, 10.0));
        assert_eq!((ends, cut), ([(0.5, 2.0), (0.5, 10.0)], [false, true]));
        // Upwards (pixel y -1): the base lies 7 px below the tip.
        assert_eq!(arrow((0, -1)), vec![(0, 0), (4, 7), (-4, 7)]);
        assert_eq!(arrow((1, 0)), vec![(0, 0), (-7, -4), (-7, 4)]);
    }

    #[test]
    fn every_iqm_point_lies_inside_the_pareto_axes_whose_y_its_ci_does_not_stretch() {
        use crate::analysis::aggregate::{report, Run};
        use crate::analysis::bootstrap::Bootstrap;
        // w_j = 0: collisions everywhere, and jerk far above the rest.
        let runs: Vec<Run> = [(0.0, 0.9, 40.0), (0.0, 0.2, 90.0), (0.0, 0.6, 10.0), (0.5, 0.1, 1.0), (0.5, 0.12, 1.1)]
            .iter()
            .enumerate()
            .map(|(i, &(w_j, x, y))| Run {
                w_j,
                seed: i as u64 % 3,
                state: RunState::Succeeded,
                metrics: Some(sim_core::RunMetrics { collision_rate: x, avg_jerk: y, ..Default::default() }),
            })
            .collect();
        let r = report("s", "t", &[0.0, 0.5], &runs, Bootstrap::default());
        let ((x0, x1), (y0, y1)) = pareto_extent(&r);
        let mut seen = 0;
        for (x, y) in r.groups.iter().filter_map(Group::objectives) {
            seen += 1;
            assert!(x0 <= x.iqm && x.iqm <= x1, "x [{x0}, {x1}] against {}", x.iqm);
            assert!(y0 <= y.iqm && y.iqm <= y1, "y [{y0}, {y1}] against {}", y.iqm);
        }
        assert_eq!(seen, 2);
        // w_j 0's jerk CI reaches toward 90; every seed's front lies at
        // 10 or below, so the view ends near w_j 0's IQM point.
        let ci_top = r.groups[0].objectives().unwrap().1.iqm_ci.hi;
        assert!(y1 < ci_top, "the view ends at {y1}, below the CI's {ci_top}");
        assert!(x0 <= 0.0, "collision rate 0 is in view");
    }

    #[test]
    fn staircase_closes_at_the_edges() {
        let p = [Point { x: 0.1, y: 5.0 }, Point { x: 0.3, y: 2.0 }];
        assert_eq!(staircase(&p, 1.0, 9.0), vec![(0.1, 9.0), (0.1, 5.0), (0.3, 5.0), (0.3, 2.0), (1.0, 2.0)]);
    }
}
