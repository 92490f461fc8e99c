//! `pareto` of a sweep with a `[grid]`: each setting group's report, then
//! the section "hypervolume difference", each group against the first,
//! as a table, CSV or JSON.

use serde::Serialize;

use super::{csv_text, pareto_rows, pareto_table, targets_text, Format, OutputError, TableView, PARETO_COLUMNS};
use crate::analysis::compare::Comparison;
use crate::query::groups::GroupReport;

/// Version tag of the JSON of a sweep with a grid.
pub const GROUP_SCHEMA: &str = "mergesweep.pareto-groups/1";

#[derive(Serialize)]
struct Grouped<'a> {
    schema: &'static str,
    sweep_id: &'a str,
    name: &'a str,
    setting_groups: &'a [GroupReport],
    hypervolume_difference: &'a [Comparison],
}

/// The reports of a sweep's setting groups and their comparisons.
pub fn pareto_groups(
    reports: &[GroupReport],
    comparisons: &[Comparison],
    format: Format,
    table: &TableView,
) -> Result<String, OutputError> {
    let (sweep_id, name) = reports.first().map_or(("", ""), |g| (g.report.sweep_id.as_str(), g.report.name.as_str()));
    match format {
        Format::Json => {
            let doc = Grouped {
                schema: GROUP_SCHEMA,
                sweep_id,
                name,
                setting_groups: reports,
                hypervolume_difference: comparisons,
            };
            Ok(serde_json::to_string_pretty(&doc).unwrap_or_default() + "\n")
        }
        Format::Table => {
            let mut out = String::new();
            for g in reports {
                out += &format!("setting group {}: {}\n", g.group, g.label);
                out += &pareto_table(&g.report, table);
                out += &g.adaptive.as_ref().map(targets_text).unwrap_or_default();
                out += "\n";
            }
            Ok(out + &comparison_text(comparisons))
        }
        Format::Csv => {
            let mut header = vec!["group"];
            header.extend(PARETO_COLUMNS);
            header.extend(EXTRA);
            let mut rows = Vec::new();
            for g in reports {
                for mut row in pareto_rows(&g.report) {
                    row.insert(0, g.label.clone());
                    row.extend(EXTRA.map(|_| String::new()));
                    rows.push(row);
                }
            }
            for c in comparisons {
                rows.extend(comparison_rows(c, header.len()));
            }
            csv_text(&header, rows)
        }
    }
}

/// The columns a sweep with a grid adds after [`PARETO_COLUMNS`].
const EXTRA: [&str; 4] = ["p_a_better", "eaf_diff", "x_hi", "y_hi"];

/// A comparison's CSV rows: `hypervolume_difference` (the IQM difference
/// and its CI in the iqm columns, P(HV_A > HV_B) in `p_a_better`), one
/// `p_a_better` row per weight and objective, then one
/// `attainment_difference` row per rectangle (`x`, `y` to `x_hi`, `y_hi`,
/// empty for an open edge, its `eaf_diff`).
fn comparison_rows(c: &Comparison, width: usize) -> Vec<Vec<String>> {
    let pair = format!("{} vs {}", c.a_label, c.b_label);
    let row = |section: &str, w_j: String, metric: &str, p: Option<f64>| {
        let mut r = vec![String::new(); width];
        (r[0], r[1], r[2], r[3]) = (pair.clone(), section.into(), w_j, metric.into());
        r[width - 4] = p.map(|p| p.to_string()).unwrap_or_default();
        r
    };
    let edge = |v: f64| if v.is_finite() { v.to_string() } else { String::new() };
    let mut hv = row("hypervolume_difference", String::new(), "hypervolume", Some(c.p_a_greater));
    hv[4] = format!("{}/{}", c.seeds.0, c.seeds.1);
    (hv[9], hv[10], hv[11]) = (c.difference.to_string(), c.ci.lo.to_string(), c.ci.hi.to_string());
    let mut rows = vec![hv];
    for w in &c.per_weight {
        rows.push(row("p_a_better", w.w_j.to_string(), "collision_rate", w.collision_rate));
        rows.push(row("p_a_better", w.w_j.to_string(), "avg_jerk", w.avg_jerk));
    }
    for d in &c.attainment_difference {
        let mut r = row("attainment_difference", String::new(), "", None);
        (r[width - 6], r[width - 5]) = (d.x_lo.to_string(), d.y_lo.to_string());
        (r[width - 3], r[width - 2], r[width - 1]) = (d.diff.to_string(), edge(d.x_hi), edge(d.y_hi));
        rows.push(r);
    }
    rows
}

/// The section "hypervolume difference": one line per comparison, then
/// each weight's P(A better).
pub fn comparison_text(comparisons: &[Comparison]) -> String {
    let mut out = String::from(
        "hypervolume difference (IQM of per-seed hypervolumes, A - B, 95% bootstrap CI, paired where both ran \
         the same seeds; P(A>B) = P(HV_A > HV_B) + P(=)/2 over seed pairs)\n",
    );
    if comparisons.is_empty() {
        return out + "  none yet: each group needs a seed with a finished front\n";
    }
    for c in comparisons {
        out += &format!(
            "  A: {}\n  B: {}\n    HV A {:.3}, HV B {:.3}, A - B {:+.3} [{:+.3}, {:+.3}], P(A>B) {:.2}, seeds {}/{}{}\n",
            c.a_label,
            c.b_label,
            c.hv_iqm_a,
            c.hv_iqm_b,
            c.difference,
            c.ci.lo,
            c.ci.hi,
            c.p_a_greater,
            c.seeds.0,
            c.seeds.1,
            if c.paired { " (paired)" } else { "" }
        );
        out += &format!(
            "    attains more often (EAF difference of the seeds' fronts): A over {:.1}% of the reference box, \
             B over {:.1}%\n",
            100.0 * c.area_a_more,
            100.0 * c.area_b_more
        );
        let show = |p: Option<f64>| p.map_or("-".into(), |p| format!("{p:.2}"));
        for w in &c.per_weight {
            out += &format!(
                "    w_j {:<10} P(A lower): collision rate {}, jerk {}\n",
                w.w_j,
                show(w.collision_rate),
                show(w.avg_jerk)
            );
        }
    }
    out
}
