//! The query outputs: the `pareto` report ([`Report`]) as a table, CSV or
//! JSON, and `export`'s one row per run. Column layouts are documented in
//! the README and kept stable.

use crate::analysis::aggregate::{Group, Improvement, Report, RunState, METRICS};
use crate::analysis::stats::Summary;
use crate::sched::runs::SweepData;

/// Why an output could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The format does not apply to this output.
    #[error("invalid `format`: {0}")]
    Format(&'static str),
    /// CSV writing failed.
    #[error("invalid `csv`: {0}")]
    Csv(String),
}

/// Output formats of the queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// Aligned text for people.
    Table,
    /// Comma-separated values with a header row.
    Csv,
    /// One JSON document.
    Json,
}

/// Columns of `pareto --format csv`.
pub const PARETO_COLUMNS: [&str; 21] = [
    "section", "w_j", "metric", "n", "mean", "mean_lo", "mean_hi", "median", "iqm", "iqm_lo", "iqm_hi", "std", "min",
    "max", "on_front", "diverged", "failed", "pending", "surface", "x", "y",
];

/// The leading columns of `export --format csv`; one column per metric of
/// [`sim_core::METRICS`] follows, in that order ([`export_columns`]).
const EXPORT_KEYS: [&str; 6] = ["sweep_id", "job_id", "w_j", "seed", "state", "episodes"];

/// Columns of `export --format csv`.
pub fn export_columns() -> Vec<&'static str> {
    EXPORT_KEYS.iter().copied().chain(sim_core::METRICS.iter().map(|m| m.name)).collect()
}

fn csv_text(header: &[&str], rows: Vec<Vec<String>>) -> Result<String, OutputError> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let bad = |e: csv::Error| OutputError::Csv(e.to_string());
    w.write_record(header).map_err(bad)?;
    for r in rows {
        w.write_record(&r).map_err(bad)?;
    }
    let bytes = w.into_inner().map_err(|e| OutputError::Csv(e.to_string()))?;
    String::from_utf8(bytes).map_err(|e| OutputError::Csv(e.to_string()))
}

fn opt(v: Option<f64>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

/// The report in `format`.
pub fn pareto(r: &Report, format: Format) -> Result<String, OutputError> {
    match format {
        Format::Json => Ok(serde_json::to_string_pretty(r).unwrap_or_default() + "\n"),
        Format::Table => Ok(pareto_table(r)),
        Format::Csv => {
            let mut rows = Vec::new();
            for g in &r.groups {
                for name in METRICS.iter().map(|m| m.name) {
                    let s = g.metric(name);
                    let f = |get: fn(&Summary) -> f64| s.map(|s| get(s).to_string()).unwrap_or_default();
                    rows.push(vec![
                        "summary".into(),
                        g.w_j.to_string(),
                        name.into(),
                        g.succeeded.to_string(),
                        f(|s| s.mean),
                        f(|s| s.mean_ci.lo),
                        f(|s| s.mean_ci.hi),
                        f(|s| s.median),
                        f(|s| s.iqm),
                        f(|s| s.iqm_ci.lo),
                        f(|s| s.iqm_ci.hi),
                        opt(s.and_then(|s| s.std)),
                        f(|s| s.min),
                        f(|s| s.max),
                        g.on_front.to_string(),
                        g.diverged.to_string(),
                        g.failed.to_string(),
                        g.pending.to_string(),
                        String::new(),
                        String::new(),
                        String::new(),
                    ]);
                }
            }
            for s in &r.attainment {
                for p in &s.points {
                    let mut row = vec![String::new(); PARETO_COLUMNS.len()];
                    row[0] = "attainment".into();
                    row[18] = s.name.clone();
                    (row[19], row[20]) = (p.x.to_string(), p.y.to_string());
                    rows.push(row);
                }
            }
            csv_text(&PARETO_COLUMNS, rows)
        }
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

/// The human-readable report.
pub fn pareto_table(r: &Report) -> String {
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
        "IQM over seeds [{:.0}% bootstrap CI, {} resamples]; * = on the front of the IQM points; \
         P(coll), P(jerk) = P(X < Y) + P(X = Y)/2 over seed pairs, Y at w_j {}\n",
        100.0 * r.bootstrap.level,
        r.bootstrap.reps,
        r.groups.first().map_or("-".into(), |g| g.w_j.to_string()),
    );
    let cols = [("collision_rate", 3), ("avg_jerk", 2), ("success_rate", 3), ("avg_accel", 2), ("avg_velocity", 2)];
    out += &format!("{:>9} {:>5} {:>1} ", "w_j", "seeds", "");
    for (name, _) in cols {
        out += &format!("{name:<24} ");
    }
    out += &format!("{:>7} {:>7} notes\n", "P(coll)", "P(jerk)");
    for g in &r.groups {
        out += &format!(
            "{:>9} {:>5} {:>1} ",
            g.w_j,
            format!("{}/{}", g.succeeded, g.seeds),
            if g.on_front { "*" } else { "" }
        );
        for (name, d) in cols {
            out += &format!("{:<24} ", cell(g.metric(name), d));
        }
        let p = |f: fn(&Improvement) -> f64| match &g.p_improve {
            Some(i) if i.baseline == g.w_j => "base".to_owned(),
            Some(i) => format!("{:.2}", f(i)),
            None => "-".to_owned(),
        };
        out += &format!("{:>7} {:>7} {}\n", p(|i| i.collision_rate), p(|i| i.avg_jerk), notes(g));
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

/// Every run's metrics, one row per `(w_j, seed)`, unfinished runs
/// included with empty metrics.
pub fn export(data: &SweepData, format: Format) -> Result<String, OutputError> {
    let state = |s: RunState| s.as_str().to_owned();
    match format {
        Format::Json => Ok(serde_json::Value::Array(
            data.runs
                .iter()
                .map(|r| {
                    serde_json::json!({"sweep_id": data.id.0, "job_id": r.job_id.0, "w_j": r.run.w_j, "seed": r.run.seed,
                        "state": state(r.run.state), "metrics": r.run.metrics})
                })
                .collect(),
        )
        .to_string()
            + "\n"),
        Format::Table => Err(OutputError::Format("export writes csv or json, not a table")),
        Format::Csv => {
            let rows = data
                .runs
                .iter()
                .map(|r| {
                    let mut row =
                        vec![data.id.0.clone(), r.job_id.0.clone(), r.run.w_j.to_string(), r.run.seed.to_string(), state(r.run.state)];
                    match &r.run.metrics {
                        Some(m) => {
                            row.push(m.episodes.to_string());
                            row.extend(sim_core::METRICS.iter().map(|metric| (metric.read)(m).to_string()));
                        }
                        None => row.resize(EXPORT_KEYS.len() + sim_core::METRICS.len(), String::new()),
                    }
                    row
                })
                .collect();
            csv_text(&export_columns(), rows)
        }
    }
}
