//! The `pareto` report as a table for people: the metrics asked for, one
//! column each, each as wide as its widest cell, and as many of them as
//! fit the terminal; the front, the attainment surfaces and the
//! hypervolume below.

use sim_core::Metric;

use crate::analysis::aggregate::{Group, Improvement, Report};
use crate::analysis::stats::Summary;

/// The metrics the table shows when none are asked for: the two
/// objectives, then the outcome and the driving a reader checks next.
pub const DEFAULT_METRICS: [&str; 5] = ["collision_rate", "avg_jerk", "success_rate", "avg_accel", "avg_velocity"];

/// A metric name that is no metric.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown metric `{0}`; one of: {names}", names = metric_names().join(", "))]
pub struct UnknownMetric(pub String);

/// Every metric's name, in the table's order.
pub fn metric_names() -> Vec<&'static str> {
    sim_core::METRICS.iter().map(|m| m.name).collect()
}

/// What the table shows.
#[derive(Debug, Clone)]
pub struct TableView {
    /// Metric columns, in this order.
    pub metrics: Vec<&'static Metric>,
    /// Most characters a line may take; metric columns that would pass it
    /// are left out (the first always stays), and a line says which.
    pub width: Option<usize>,
}

impl Default for TableView {
    fn default() -> Self {
        Self { metrics: DEFAULT_METRICS.iter().filter_map(|n| sim_core::metric(n)).collect(), width: None }
    }
}

impl TableView {
    /// The metrics `names` (the default set when empty), within `width`.
    pub fn new(names: &[impl AsRef<str>], width: Option<usize>) -> Result<Self, UnknownMetric> {
        let mut view = Self { width, ..Self::default() };
        if !names.is_empty() {
            view.metrics = names
                .iter()
                .map(|n| sim_core::metric(n.as_ref()).ok_or_else(|| UnknownMetric(n.as_ref().to_owned())))
                .collect::<Result<_, _>>()?;
        }
        Ok(view)
    }
}

fn cell(s: Option<&Summary>, digits: usize) -> String {
    match s {
        Some(s) => format!("{:.*} [{:.*}, {:.*}]", digits, s.iqm, digits, s.iqm_ci.lo, digits, s.iqm_ci.hi),
        None => "-".into(),
    }
}

fn notes(g: &Group) -> String {
    let parts: Vec<String> = [(g.diverged, "diverged"), (g.failed, "failed"), (g.pending, "pending")]
        .iter()
        .filter(|(n, _)| *n > 0)
        .map(|(n, what)| format!("{n} {what}"))
        .collect();
    parts.join(", ")
}

fn points(p: impl Iterator<Item = (f64, f64)>) -> String {
    let v: Vec<String> = p.map(|(x, y)| format!("({x:.4}, {y:.3})")).collect();
    if v.is_empty() {
        "-".into()
    } else {
        v.join(" ")
    }
}

/// `words`, comma-separated, in lines of at most `width` characters (or
/// one word a line where a word is wider), each after `indent`.
fn wrap(words: &[&str], indent: &str, width: usize) -> String {
    let mut out = String::new();
    let mut line = String::from(indent);
    for (i, w) in words.iter().enumerate() {
        let word = if i + 1 < words.len() { format!("{w},") } else { (*w).to_owned() };
        if line.len() > indent.len() && line.len() + 1 + word.len() > width {
            out += line.trim_end();
            out += "\n";
            line = String::from(indent);
        }
        if line.len() > indent.len() {
            line.push(' ');
        }
        line += &word;
    }
    out + &line + "\n"
}

/// One metric column: its name and a cell per group.
struct Column {
    name: &'static str,
    cells: Vec<String>,
    width: usize,
}

fn columns(r: &Report, view: &TableView) -> Vec<Column> {
    view.metrics
        .iter()
        .map(|m| {
            // Rates read to three places; quantities with units to two.
            let digits = if m.unit.is_empty() { 3 } else { 2 };
            let cells: Vec<String> = r.groups.iter().map(|g| cell(g.metric(m.name), digits)).collect();
            let width = cells.iter().map(|c| c.chars().count()).max().unwrap_or(0).max(m.name.len());
            Column { name: m.name, cells, width }
        })
        .collect()
}

/// The human-readable report.
pub fn pareto_table(r: &Report, view: &TableView) -> String {
    let count = |f: fn(&Group) -> usize| r.groups.iter().map(f).sum::<usize>();
    let mut out = format!(
        "sweep {} ({}): {} runs, {} succeeded, {} diverged, {} failed, {} pending{}\n",
        r.sweep_id,
        r.name,
        count(|g| g.seeds),
        count(|g| g.succeeded),
        count(|g| g.diverged),
        count(|g| g.failed),
        count(|g| g.pending),
        if r.complete { "" } else { " (partial: figures cover finished runs only)" }
    );
    out += &format!(
        "IQM over seeds [{:.0}% bootstrap CI, {} resamples]; * = on the front of the IQM points\n\
         P(coll), P(jerk) = P(X < Y) + P(X = Y)/2 over seed pairs, Y at w_j {}\n",
        100.0 * r.bootstrap.level,
        r.bootstrap.reps,
        r.groups.first().map_or("-".into(), |g| g.w_j.to_string()),
    );
    let notes: Vec<String> = r.groups.iter().map(notes).collect();
    // "      w_j seeds * " before, " P(coll) P(jerk) notes" after.
    let fixed = 18 + 16 + notes.iter().map(|n| n.len()).max().unwrap_or(0).max(5);
    let mut shown = columns(r, view);
    let mut used = fixed + shown.iter().map(|c| c.width + 1).sum::<usize>();
    let mut hidden = Vec::new();
    while let (Some(limit), true) = (view.width, shown.len() > 1) {
        if used <= limit {
            break;
        }
        let c = shown.pop().expect("more than one column");
        used -= c.width + 1;
        hidden.push(c.name);
    }
    out += &format!("{:>9} {:>5} {:>1} ", "w_j", "seeds", "");
    for c in &shown {
        out += &format!("{:<w$} ", c.name, w = c.width);
    }
    out += &format!("{:>7} {:>7} notes\n", "P(coll)", "P(jerk)");
    for (i, g) in r.groups.iter().enumerate() {
        out += &format!(
            "{:>9} {:>5} {:>1} ",
            g.w_j,
            format!("{}/{}", g.succeeded, g.seeds),
            if g.on_front { "*" } else { "" }
        );
        for c in &shown {
            out += &format!("{:<w$} ", c.cells[i], w = c.width);
        }
        let p = |f: fn(&Improvement) -> f64| match &g.p_improve {
            Some(i) if i.baseline == g.w_j => "base".to_owned(),
            Some(i) => format!("{:.2}", f(i)),
            None => "-".to_owned(),
        };
        out += format!("{:>7} {:>7} {}", p(|i| i.collision_rate), p(|i| i.avg_jerk), notes[i]).trim_end();
        out += "\n";
    }
    if !hidden.is_empty() {
        hidden.reverse();
        let limit = view.width.unwrap_or_default();
        out +=
            &format!("{} more metrics left out to fit {limit} columns (pass --metrics, or --width):\n", hidden.len());
        out += &wrap(&hidden, "  ", limit);
    }
    out += &format!(
        "front of the IQM points (collision_rate, avg_jerk): {}\n",
        points(r.iqm_front.iter().map(|p| (p.x, p.y)))
    );
    if !r.attainment.is_empty() {
        out += &format!("attainment surfaces over {} seed fronts:\n", r.seed_fronts.len());
        for s in &r.attainment {
            out += &format!("  {:<6} (k={}): {}\n", s.name, s.k, points(s.points.iter().map(|p| (p.x, p.y))));
        }
    }
    if let Some(note) = super::partial_seeds_note(r) {
        out += &format!("{note}\n");
    }
    if let Some(hv) = &r.hypervolume {
        out += &format!(
            "hypervolume vs ({}, {}): IQM {:.3} [{:.3}, {:.3}]; per seed: {}\n",
            r.reference.x,
            r.reference.y,
            hv.iqm,
            hv.iqm_ci.lo,
            hv.iqm_ci.hi,
            r.seed_fronts.iter().map(|s| format!("{}: {:.3}", s.seed, s.hypervolume)).collect::<Vec<_>>().join(", ")
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::aggregate::{report, Run, RunState};
    use crate::analysis::bootstrap::Bootstrap;

    fn sample() -> Report {
        let run = |w_j, seed, c: f64| Run {
            w_j,
            seed,
            state: RunState::Succeeded,
            metrics: Some(sim_core::RunMetrics {
                episodes: 4,
                collision_rate: c,
                success_rate: 1.0 - c,
                avg_jerk: 1.0 - c,
                ..Default::default()
            }),
        };
        let runs = [run(0.0, 1, 0.5), run(0.0, 2, 0.25), run(0.5, 1, 0.0), run(0.5, 2, 0.25)];
        report("abc", "t", &[0.0, 0.5], &runs, Bootstrap { reps: 200, ..Default::default() })
    }

    fn header(table: &str) -> &str {
        table.lines().find(|l| l.trim_start().starts_with("w_j")).unwrap()
    }

    #[test]
    fn the_metrics_asked_for_in_their_order_each_as_wide_as_its_widest_cell() {
        let view = TableView::new(&["avg_jerk", "stop_rate"], None).unwrap();
        let table = pareto_table(&sample(), &view);
        assert_eq!(
            header(&table),
            "      w_j seeds   avg_jerk          stop_rate            P(coll) P(jerk) notes",
            "{table}"
        );
        // IQM of two seeds is their mean: jerk (0.5 + 0.75) / 2 at w_j 0.
        let row = table.lines().find(|l| l.trim_start().starts_with("0 ")).unwrap();
        assert!(row.starts_with("        0   2/2 * 0.62 [0.50, 0.75] 0.000 ["), "{row}");
        assert!(!table.contains("left out"), "{table}");
    }

    #[test]
    fn columns_that_would_pass_the_width_are_left_out_and_named() {
        let all = TableView::new(&metric_names(), None).unwrap();
        let wide = pareto_table(&sample(), &all);
        assert!(header(&wide).len() > 200, "all 11 metrics: {}", header(&wide).len());
        let fit = pareto_table(&sample(), &TableView { width: Some(100), ..all });
        for line in fit.lines().skip(1).take_while(|l| !l.starts_with("front")) {
            assert!(line.chars().count() <= 100, "{} > 100: {line}", line.chars().count());
        }
        // Two fit: 39 characters of w_j, seeds, P and notes, and 21 each.
        let note = fit.lines().find(|l| l.contains("left out")).unwrap();
        assert_eq!(note, "9 more metrics left out to fit 100 columns (pass --metrics, or --width):");
        assert!(fit.contains(":\n  stop_rate, timeout_rate, avg_jerk, "), "{fit}");
        // The first metric stays however narrow the terminal.
        let narrow = pareto_table(&sample(), &TableView { width: Some(10), ..TableView::default() });
        assert!(header(&narrow).contains("collision_rate") && !header(&narrow).contains("avg_jerk"), "{narrow}");
    }

    #[test]
    fn the_seeds_left_out_of_the_fronts_are_named() {
        use crate::analysis::aggregate::PartialSeed;
        let mut r = sample();
        assert_eq!(super::super::partial_seeds_note(&r), None);
        r.partial_seeds = vec![PartialSeed { seed: 6, weights: 1, of: 11 }];
        let table = pareto_table(&r, &TableView::default());
        assert!(
            table.contains(
                "\nseed 6 (1 of 11 weights) has runs at only some weights: left out of the per-seed fronts, \
                 attainment surfaces and hypervolume\nhypervolume"
            ),
            "{table}"
        );
        r.partial_seeds = (6..18).map(|seed| PartialSeed { seed, weights: 3, of: 11 }).collect();
        let note = super::super::partial_seeds_note(&r).unwrap();
        assert!(note.starts_with("seeds 6 (3 of 11 weights), 7 (3 of 11), "), "{note}");
        assert!(note.contains(", 15 (3 of 11) and 2 more have runs at only some weights"), "{note}");
    }

    #[test]
    fn an_unknown_metric_is_named_with_the_choices() {
        let e = TableView::new(&["collision_rate", "jerk"], None).unwrap_err();
        assert_eq!(e, UnknownMetric("jerk".into()));
        assert!(e.to_string().starts_with("unknown metric `jerk`; one of: collision_rate, success_rate,"), "{e}");
    }
}
