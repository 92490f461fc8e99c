//! Interactive SVG charts for the web pages, drawn by hand rather than by
//! plotters because each mark must carry what a browser needs: a `<title>`
//! (the tooltip that names a point's `w_j`, seed and values) and a link to
//! its run. Styling is by presentation attributes and classes, never an
//! inline `style`, so the pages' Content-Security-Policy holds.

use std::fmt::Write;

use super::esc;

/// One axis: the data range shown, its label (with unit) and its ticks.
#[derive(Debug, Clone)]
pub struct Axis {
    lo: f64,
    hi: f64,
    label: String,
    ticks: Vec<(f64, String)>,
}

impl Axis {
    /// A linear axis over the finite values of `data`, padded by 5% and
    /// widened to include `always` (e.g. 0), with "nice" ticks.
    pub fn linear(label: &str, data: impl IntoIterator<Item = f64>, always: &[f64]) -> Self {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in data.into_iter().chain(always.iter().copied()).filter(|v| v.is_finite()) {
            lo = lo.min(v);
            hi = hi.max(v);
        }
        if !lo.is_finite() {
            (lo, hi) = (0.0, 1.0);
        }
        if hi - lo < 1e-12 {
            // One value: around it, or 0 to 1 for a rate that stayed 0.
            (lo, hi) = if lo == 0.0 { (0.0, 1.0) } else { (lo - 0.5 * lo.abs(), hi + 0.5 * hi.abs()) };
        }
        let pad = 0.05 * (hi - lo);
        let (lo, hi) = (lo - pad, hi + pad);
        let step = nice_step((hi - lo) / 5.0);
        let mut ticks = Vec::new();
        let mut t = (lo / step).ceil() * step;
        while t <= hi + step * 1e-9 && ticks.len() < 12 {
            // `+ 0.0` turns -0 into 0.
            ticks.push((t, format_tick(t + 0.0, step)));
            t += step;
        }
        Self { lo, hi, label: label.to_owned(), ticks }
    }

    /// Evenly spaced categories `0..n`, labelled, for the `w_j` grid (whose
    /// first weight is often 0, so no log scale fits it).
    pub fn categories(label: &str, names: &[String]) -> Self {
        let ticks = names.iter().enumerate().map(|(i, n)| (i as f64, n.clone())).collect();
        Self { lo: -0.5, hi: names.len().max(1) as f64 - 0.5, label: label.to_owned(), ticks }
    }
}

/// A step of 1, 2 or 5 times a power of ten near `raw`.
fn nice_step(raw: f64) -> f64 {
    let p = 10f64.powf(raw.abs().max(1e-12).log10().floor());
    let m = raw / p;
    p * if m < 1.5 {
        1.0
    } else if m < 3.5 {
        2.0
    } else if m < 7.5 {
        5.0
    } else {
        10.0
    }
}

fn format_tick(v: f64, step: f64) -> String {
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    format!("{v:.decimals$}")
}

/// A mark's tooltip and link.
#[derive(Debug, Clone, Default)]
pub struct Mark {
    /// Tooltip text.
    pub title: String,
    /// Where a click goes.
    pub href: Option<String>,
}

/// An SVG chart being drawn.
pub struct Chart {
    width: f64,
    height: f64,
    x: Axis,
    y: Axis,
    body: String,
}

/// Margins: left for the y ticks and label, bottom for the x ones.
const LEFT: f64 = 62.0;
const RIGHT: f64 = 12.0;
const TOP: f64 = 12.0;
const BOTTOM: f64 = 44.0;

impl Chart {
    /// A `width × height` chart (pixels) over these axes.
    pub fn new(width: f64, height: f64, x: Axis, y: Axis) -> Self {
        Self { width, height, x, y, body: String::new() }
    }

    /// Pixel column of data `x`.
    pub fn px(&self, x: f64) -> f64 {
        LEFT + (x - self.x.lo) / (self.x.hi - self.x.lo) * (self.width - LEFT - RIGHT)
    }

    /// Pixel row of data `y`.
    pub fn py(&self, y: f64) -> f64 {
        self.height - BOTTOM - (y - self.y.lo) / (self.y.hi - self.y.lo) * (self.height - TOP - BOTTOM)
    }

    /// The data values at the frame's left and bottom edges.
    pub fn bottom_left(&self) -> (f64, f64) {
        (self.x.lo, self.y.lo)
    }

    /// The data values at the frame's right and top edges.
    pub fn top_right(&self) -> (f64, f64) {
        (self.x.hi, self.y.hi)
    }

    fn path(&self, points: &[(f64, f64)]) -> String {
        let mut d = String::new();
        let mut lifted = true;
        for &(x, y) in points {
            if !(x.is_finite() && y.is_finite()) {
                lifted = true;
                continue;
            }
            let _ = write!(d, "{}{:.1},{:.1}", if lifted { "M" } else { "L" }, self.px(x), self.py(y));
            lifted = false;
        }
        d
    }

    /// A polyline through `points`; a non-finite one leaves a gap.
    pub fn line(&mut self, points: &[(f64, f64)], class: &str, colour: &str) {
        let d = self.path(points);
        if !d.is_empty() {
            let _ = write!(self.body, r#"<path class="{class}" d="{d}" fill="none" stroke="{colour}"/>"#);
        }
    }

    /// [`Chart::line`] with a tooltip and a link, as a run's curve has.
    pub fn titled_line(&mut self, points: &[(f64, f64)], class: &str, colour: &str, mark: &Mark) {
        let d = self.path(points);
        if d.is_empty() {
            return;
        }
        let path = format!(
            r#"<path class="{class}" d="{d}" fill="none" stroke="{colour}"><title>{}</title></path>"#,
            esc(&mark.title)
        );
        match &mark.href {
            Some(h) => {
                let _ = write!(self.body, r#"<a href="{}">{path}</a>"#, esc(h));
            }
            None => self.body.push_str(&path),
        }
    }

    /// A closed area through `points`.
    pub fn area(&mut self, points: &[(f64, f64)], class: &str, colour: &str) {
        let d = self.path(points);
        if !d.is_empty() {
            let _ = write!(self.body, r#"<path class="{class}" d="{d}Z" fill="{colour}" stroke="none"/>"#);
        }
    }

    /// A rectangle between data corners `a` and `b`, clipped to the frame
    /// (an infinite corner reaches its edge), filled at `opacity`.
    pub fn rect(&mut self, a: (f64, f64), b: (f64, f64), class: &str, colour: &str, opacity: f64) {
        let clip = |v: f64, lo: f64, hi: f64| v.clamp(lo, hi);
        let (x0, x1) = (clip(a.0, self.x.lo, self.x.hi), clip(b.0, self.x.lo, self.x.hi));
        let (y0, y1) = (clip(a.1, self.y.lo, self.y.hi), clip(b.1, self.y.lo, self.y.hi));
        if !([x0, x1, y0, y1].iter().all(|v| v.is_finite()) && x1 > x0 && y1 > y0) {
            return;
        }
        let (px, py) = (self.px(x0), self.py(y1));
        let (w, h) = (self.px(x1) - px, self.py(y0) - py);
        let _ = write!(
            self.body,
            r#"<rect class="{class}" x="{px:.1}" y="{py:.1}" width="{w:.1}" height="{h:.1}" fill="{colour}" fill-opacity="{opacity:.2}"/>"#
        );
    }

    /// A line segment in data coordinates.
    pub fn segment(&mut self, a: (f64, f64), b: (f64, f64), class: &str, colour: &str) {
        if [a.0, a.1, b.0, b.1].iter().all(|v| v.is_finite()) {
            let (x1, y1, x2, y2) = (self.px(a.0), self.py(a.1), self.px(b.0), self.py(b.1));
            let _ = write!(
                self.body,
                r#"<line class="{class}" x1="{x1:.1}" y1="{y1:.1}" x2="{x2:.1}" y2="{y2:.1}" stroke="{colour}"/>"#
            );
        }
    }

    /// A whisker from `a` to `b` (a CI on one axis), clipped to the frame:
    /// an end cut off by it is marked with an arrowhead pointing on.
    pub fn whisker(&mut self, a: (f64, f64), b: (f64, f64), class: &str, colour: &str) {
        let clip = |(x, y): (f64, f64)| (x.clamp(self.x.lo, self.x.hi), y.clamp(self.y.lo, self.y.hi));
        let (ca, cb) = (clip(a), clip(b));
        self.segment(ca, cb, class, colour);
        for (end, cut, other) in [(a, ca, cb), (b, cb, ca)] {
            if end == cut || !(cut.0.is_finite() && cut.1.is_finite()) {
                continue;
            }
            // A unit vector from the other end on, in pixels.
            let (x, y, ox, oy) = (self.px(cut.0), self.py(cut.1), self.px(other.0), self.py(other.1));
            let len = (x - ox).hypot(y - oy).max(1e-9);
            let (ux, uy) = ((x - ox) / len, (y - oy) / len);
            let (bx, by) = (x - 6.0 * ux, y - 6.0 * uy);
            let _ = write!(
                self.body,
                r#"<path class="cut" d="M{:.1},{:.1}L{x:.1},{y:.1}L{:.1},{:.1}" fill="none" stroke="{colour}"/>"#,
                bx - 4.0 * uy,
                by + 4.0 * ux,
                bx + 4.0 * uy,
                by - 4.0 * ux,
            );
        }
    }

    /// Whether data point `(x, y)` lies inside the frame.
    pub fn shows(&self, (x, y): (f64, f64)) -> bool {
        (self.x.lo..=self.x.hi).contains(&x) && (self.y.lo..=self.y.hi).contains(&y)
    }

    /// `(x, y)` moved onto the frame's nearest edge if it lies beyond it.
    pub fn onto_frame(&self, (x, y): (f64, f64)) -> (f64, f64) {
        (x.clamp(self.x.lo, self.x.hi), y.clamp(self.y.lo, self.y.hi))
    }

    /// A text label just right of and above data point `(x, y)`.
    pub fn label(&mut self, (x, y): (f64, f64), text: &str, class: &str) {
        if x.is_finite() && y.is_finite() {
            let (px, py) = (self.px(x) + 7.0, self.py(y) - 7.0);
            let _ = write!(self.body, r#"<text class="{class}" x="{px:.1}" y="{py:.1}">{}</text>"#, esc(text));
        }
    }

    /// A dot of radius `r` at `(x, y)` with its tooltip and link.
    pub fn dot(&mut self, (x, y): (f64, f64), r: f64, class: &str, colour: &str, mark: &Mark) {
        if !(x.is_finite() && y.is_finite()) {
            return;
        }
        let (cx, cy) = (self.px(x), self.py(y));
        let circle = format!(
            r#"<circle class="{class}" cx="{cx:.1}" cy="{cy:.1}" r="{r}" fill="{colour}"><title>{}</title></circle>"#,
            esc(&mark.title)
        );
        match &mark.href {
            Some(h) => {
                let _ = write!(self.body, r#"<a href="{}">{circle}</a>"#, esc(h));
            }
            None => self.body.push_str(&circle),
        }
    }

    /// The finished `<svg>`, axes and labels drawn over the marks' frame.
    pub fn finish(self, aria_label: &str) -> String {
        let (w, h) = (self.width, self.height);
        let (x0, x1, y0, y1) = (LEFT, w - RIGHT, TOP, h - BOTTOM);
        let mut s = format!(
            r#"<svg class="chart" viewBox="0 0 {w} {h}" width="{w}" height="{h}" role="img" aria-label="{}">"#,
            esc(aria_label)
        );
        let _ = write!(s, r#"<rect class="frame" x="{x0}" y="{y0}" width="{}" height="{}"/>"#, x1 - x0, y1 - y0);
        for (v, label) in &self.y.ticks {
            let y = self.py(*v);
            let _ = write!(
                s,
                r#"<line class="grid" x1="{x0}" x2="{x1}" y1="{y:.1}" y2="{y:.1}"/><text class="tick" x="{}" y="{:.1}" text-anchor="end">{}</text>"#,
                x0 - 5.0,
                y + 4.0,
                esc(label)
            );
        }
        for (v, label) in &self.x.ticks {
            let x = self.px(*v);
            let _ = write!(
                s,
                r#"<line class="grid" x1="{x:.1}" x2="{x:.1}" y1="{y0}" y2="{y1}"/><text class="tick" x="{x:.1}" y="{}" text-anchor="middle">{}</text>"#,
                y1 + 15.0,
                esc(label)
            );
        }
        s.push_str(&self.body);
        let _ = write!(
            s,
            r#"<text class="axis" x="{:.1}" y="{}" text-anchor="middle">{}</text>"#,
            (x0 + x1) / 2.0,
            h - 6.0,
            esc(&self.x.label)
        );
        let _ = write!(
            s,
            r#"<text class="axis" transform="translate(14 {:.1}) rotate(-90)" text-anchor="middle">{}</text>"#,
            (y0 + y1) / 2.0,
            esc(&self.y.label)
        );
        s.push_str("</svg>");
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_steps_and_ticks_by_hand() {
        assert_eq!(nice_step(0.23), 0.2);
        assert_eq!(nice_step(4.0), 5.0);
        assert_eq!(nice_step(0.012), 0.01);
        assert_eq!(nice_step(80.0), 100.0);
        // 0..1 padded to -0.05..1.05, step 0.2: ticks 0, 0.2, ..., 1.
        let a = Axis::linear("rate", [0.0, 1.0], &[]);
        let labels: Vec<&str> = a.ticks.iter().map(|(_, l)| l.as_str()).collect();
        assert_eq!(labels, ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]);
    }

    #[test]
    fn pixels_map_the_padded_range_onto_the_frame_and_text_is_escaped() {
        // x: 0..10 padded by 0.5 each side; frame 62..388 px wide.
        let c = Chart::new(400.0, 300.0, Axis::linear("x", [0.0, 10.0], &[]), Axis::linear("y", [0.0, 1.0], &[]));
        assert!((c.px(-0.5) - 62.0).abs() < 1e-9 && (c.px(10.5) - 388.0).abs() < 1e-9);
        assert!((c.py(-0.05) - 256.0).abs() < 1e-9 && (c.py(1.05) - 12.0).abs() < 1e-9);
        let mut c = c;
        c.dot((1.0, 0.5), 3.0, "seed", "#000", &Mark { title: "<b>".into(), href: Some("/runs/a?b&c".into()) });
        c.dot((f64::NAN, 0.5), 3.0, "seed", "#000", &Mark::default());
        let svg = c.finish("t");
        assert!(svg.contains("<title>&lt;b&gt;</title>") && svg.contains(r#"href="/runs/a?b&amp;c""#), "{svg}");
        assert_eq!(svg.matches("<circle").count(), 1, "the NaN point is skipped");
    }

    #[test]
    fn a_whisker_past_the_frame_is_cut_there_and_marked() {
        // y: 0..10 padded to -0.5..10.5.
        let mut c = Chart::new(400.0, 300.0, Axis::linear("x", [0.0, 1.0], &[]), Axis::linear("y", [0.0, 10.0], &[]));
        c.whisker((0.5, 2.0), (0.5, 70.0), "whisker", "#000");
        c.whisker((0.2, 1.0), (0.8, 1.0), "whisker", "#000");
        let svg = c.finish("t");
        let top = c_py_of(&svg);
        assert_eq!(top, ["12.0"], "the cut end is the frame's top: {svg}");
        assert_eq!(svg.matches(r#"class="cut""#).count(), 1, "one end was cut: {svg}");
    }

    /// The `y2` of each vertical whisker in `svg`.
    fn c_py_of(svg: &str) -> Vec<&str> {
        svg.split(r#"<line class="whisker""#)
            .skip(1)
            .filter(|l| {
                l.split(r#"x1=""#).nth(1).map(|r| r.split('"').next())
                    == l.split(r#"x2=""#).nth(1).map(|r| r.split('"').next())
            })
            .filter_map(|l| l.split(r#"y2=""#).nth(1)?.split('"').next())
            .collect()
    }

    #[test]
    fn a_non_finite_point_breaks_a_line() {
        let mut c = Chart::new(400.0, 300.0, Axis::linear("x", [0.0, 10.0], &[]), Axis::linear("y", [0.0, 1.0], &[]));
        c.line(&[(0.0, 0.0), (1.0, 0.5), (2.0, f64::NAN), (3.0, 1.0), (4.0, 0.0)], "l", "#000");
        let svg = c.finish("t");
        let d = svg.split(r#"class="l" d=""#).nth(1).unwrap().split('"').next().unwrap();
        assert_eq!((d.matches('M').count(), d.matches('L').count()), (2, 2), "{d}");
    }
}
