//! A sweep with a `[grid]` on its page: per comparison of two setting
//! groups, both groups' median attainment surfaces and IQM points
//! overlaid, the EAF difference shaded where each attains more often, and
//! a table of the hypervolume differences.

use std::fmt::Write;

use super::chart::{Axis, Chart, Mark};
use super::{esc, num};
use crate::analysis::aggregate::{Group, OBJECTIVES};
use crate::analysis::compare::Comparison;
use crate::analysis::pareto::Point;
use crate::output::plot::staircase;
use crate::query::groups::GroupReport;

/// A's colour and B's (Okabe–Ito blue and vermilion).
const A: &str = "#0072b2";
const B: &str = "#d55e00";

/// The section of the setting groups, empty for a sweep without a grid.
pub fn groups_section(groups: &[GroupReport], comparisons: &[Comparison]) -> String {
    if groups.len() < 2 {
        return String::new();
    }
    let mut rows = String::new();
    for c in comparisons {
        let _ = write!(
            rows,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{} [{}, {}]</td><td>{}</td><td>{}% / {}%</td><td>{}/{}{}</td></tr>",
            esc(&c.a_label),
            esc(&c.b_label),
            num(Some(c.hv_iqm_a), 3),
            num(Some(c.hv_iqm_b), 3),
            num(Some(c.difference), 3),
            num(Some(c.ci.lo), 3),
            num(Some(c.ci.hi), 3),
            num(Some(c.p_a_greater), 2),
            num(Some(100.0 * c.area_a_more), 1),
            num(Some(100.0 * c.area_b_more), 1),
            c.seeds.0,
            c.seeds.1,
            if c.paired { " paired" } else { "" },
        );
    }
    let table = if comparisons.is_empty() {
        r#"<p class="empty">The comparison appears once each group has a seed with a finished front.</p>"#.to_owned()
    } else {
        format!(
            "<table><thead><tr><th>A</th><th>B</th><th>HV A</th><th>HV B</th><th>A − B [95% CI]</th><th>P(HV<sub>A</sub> &gt; HV<sub>B</sub>)</th><th>A / B attain more</th><th>seeds</th></tr></thead><tbody>{rows}</tbody></table>"
        )
    };
    let plots: String = comparisons.iter().filter_map(|c| Some(plot(groups.get(c.a)?, groups.get(c.b)?, c))).collect();
    let list: String =
        groups.iter().map(|g| format!("<li>group {}: <code>{}</code></li>", g.group, esc(&g.label))).collect();
    format!(
        r#"<section id="setting-groups"><h2>Setting groups</h2><ul class="groups">{list}</ul><p class="note">Hypervolume: IQM over each group's seeds' fronts, the difference with a 95% bootstrap CI (paired where both ran the same seeds). Shaded: where A's seeds attain more often than B's (blue) or less (orange), deeper for a larger EAF difference.</p>{table}<div class="panels">{plots}</div></section>"#
    )
}

/// One comparison's figure.
fn plot(a: &GroupReport, b: &GroupReport, c: &Comparison) -> String {
    let metric = |name| sim_core::metric(name).map(|m| m.axis_label()).unwrap_or_default();
    let iqm_points = |g: &GroupReport| -> Vec<(f64, f64, f64, bool)> {
        g.report
            .groups
            .iter()
            .filter_map(|w: &Group| Some((w.w_j, w.objectives()?, w.on_front)))
            .map(|(w, (x, y), on)| (w, x.iqm, y.iqm, on))
            .collect()
    };
    let median = |g: &GroupReport| -> Vec<Point> {
        g.report.attainment.iter().find(|s| s.name == "median").map(|s| s.points.clone()).unwrap_or_default()
    };
    let (pa, pb) = (iqm_points(a), iqm_points(b));
    let xs: Vec<f64> =
        pa.iter().chain(&pb).map(|p| p.1).chain(median(a).iter().chain(&median(b)).map(|p| p.x)).collect();
    let ys: Vec<f64> =
        pa.iter().chain(&pb).map(|p| p.2).chain(median(a).iter().chain(&median(b)).map(|p| p.y)).collect();
    let mut chart = Chart::new(
        480.0,
        340.0,
        Axis::linear(&metric(OBJECTIVES[0]), xs, &[0.0]),
        Axis::linear(&metric(OBJECTIVES[1]), ys, &[]),
    );
    let (xe, ye) = chart.top_right();
    for r in &c.attainment_difference {
        let colour = if r.diff > 0.0 { A } else { B };
        chart.rect((r.x_lo, r.y_lo), (r.x_hi, r.y_hi), "eafdiff", colour, 0.6 * r.diff.abs());
    }
    for (g, colour) in [(a, A), (b, B)] {
        chart.line(&staircase(&median(g), xe, ye), "median", colour);
        for (w_j, x, y, on) in iqm_points(g) {
            let title = format!(
                "{} · w_j {w_j} · IQM\ncollision rate {x:.4} · avg jerk {y:.3} m/s³{}",
                g.label,
                if on { "" } else { " · dominated" }
            );
            chart.dot((x, y), 5.0, "iqm", colour, &Mark { title, href: None });
        }
    }
    let aria = format!(
        "{} (blue) against {} (orange): median attainment surfaces, IQM points and where each attains more often",
        a.label, b.label
    );
    format!(
        r#"<figure class="comparison">{}<figcaption><span style="color:{A}">A: {}</span> · <span style="color:{B}">B: {}</span></figcaption></figure>"#,
        chart.finish(&aria),
        esc(&a.label),
        esc(&b.label)
    )
}
