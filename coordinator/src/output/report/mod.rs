//! The query outputs: the `pareto` report ([`Report`]) as a table, CSV or
//! JSON, and `export`'s one row per run. Column layouts are documented in
//! the README and kept stable.

use std::collections::{BTreeMap, BTreeSet};

use worker::EpisodeRecord;

mod columns;
mod groups;
use crate::analysis::adaptive::Targets;
use crate::analysis::aggregate::{Report, RunState, METRICS};
use crate::analysis::stats::Summary;
use crate::query::runs::{RunData, SweepData};
pub use columns::{pareto_table, TableView, UnknownMetric};
pub use groups::{comparison_text, pareto_groups, GROUP_SCHEMA};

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

/// The leading columns of `export --format csv`: one column per metric of
/// [`sim_core::METRICS`] follows, in that order ([`export_columns`]), then
/// one per setting that some run changed from its default
/// ([`crate::query::run_info::RunInfo::settings`]), by path.
const EXPORT_KEYS: [&str; 12] = [
    "sweep_id",
    "job_id",
    "w_j",
    "seed",
    "state",
    "train_steps",
    "test_steps",
    "attempts",
    "worker",
    "host",
    "wall_seconds",
    "episodes",
];

/// The fixed columns of `export --format csv`: every run's, before any
/// changed setting's.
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

/// The JSON report: the [`Report`], with an adaptive sweep's targets
/// under `adaptive`.
#[derive(serde::Serialize)]
struct WithTargets<'a> {
    #[serde(flatten)]
    report: &'a Report,
    #[serde(skip_serializing_if = "Option::is_none")]
    adaptive: Option<&'a Targets>,
}

/// Seeds named in [`partial_seeds_note`] before the rest are counted.
const NAMED_SEEDS: usize = 10;

/// Which seeds the per-seed fronts leave out, in words, if any: "seeds 6 (1
/// of 11 weights) and 7 (3 of 11) ran only some weights: ...".
pub fn partial_seeds_note(r: &Report) -> Option<String> {
    let (first, rest) = r.partial_seeds.split_at(r.partial_seeds.len().min(NAMED_SEEDS));
    let one = first.first()?;
    let mut named: Vec<String> = first.iter().map(|p| format!("{} ({} of {})", p.seed, p.weights, p.of)).collect();
    named[0] = format!("{} ({} of {} weights)", one.seed, one.weights, one.of);
    if !rest.is_empty() {
        named.push(format!("{} more", rest.len()));
    }
    let list = match named.split_last() {
        Some((last, init)) if !init.is_empty() => format!("seeds {} and {last}", init.join(", ")),
        _ => format!("seed {}", named.join("")),
    };
    let verb = if r.partial_seeds.len() == 1 { "has runs" } else { "have runs" };
    Some(format!(
        "{list} {verb} at only some weights: left out of the per-seed fronts, attainment surfaces and hypervolume"
    ))
}

/// Where an adaptive sweep's targets stand, for the table: one line per
/// weight.
pub fn targets_text(t: &Targets) -> String {
    let met = t.targets.iter().filter(|x| x.met).count();
    let mut out = format!("adaptive targets (IQM 95% CI width <= target): {met} of {} met\n", t.targets.len());
    let mut weights: Vec<f64> = t.targets.iter().map(|x| x.w_j).collect();
    weights.dedup();
    for w in weights {
        let parts: Vec<String> = t
            .targets
            .iter()
            .filter(|x| x.w_j == w)
            .map(|x| match (x.width, x.met) {
                (None, _) => format!("{} no seed yet", x.metric),
                (Some(v), true) => format!("{} {v:.4} <= {} met", x.metric, x.target),
                (Some(v), false) => format!("{} {v:.4} > {} not met", x.metric, x.target),
            })
            .collect();
        out += &format!("  w_j {w:<10} {}\n", parts.join("; "));
    }
    out
}

/// The report in `format`, with an adaptive sweep's `targets`; `table`
/// shapes the table alone (CSV and JSON always carry every metric; CSV
/// leaves the targets out).
pub fn pareto(r: &Report, targets: Option<&Targets>, format: Format, table: &TableView) -> Result<String, OutputError> {
    match format {
        Format::Json => {
            let with = WithTargets { report: r, adaptive: targets };
            Ok(serde_json::to_string_pretty(&with).unwrap_or_default() + "\n")
        }
        Format::Table => Ok(pareto_table(r, table) + &targets.map(targets_text).unwrap_or_default()),
        Format::Csv => csv_text(&PARETO_COLUMNS, pareto_rows(r)),
    }
}

/// The rows of `pareto --format csv` of one report, as [`PARETO_COLUMNS`].
fn pareto_rows(r: &Report) -> Vec<Vec<String>> {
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
    rows
}

/// Every run's metrics and how it ran, one row per `(w_j, seed)`,
/// unfinished runs included with empty metrics.
pub fn export(data: &SweepData, format: Format) -> Result<String, OutputError> {
    let state = |s: RunState| s.as_str().to_owned();
    match format {
        Format::Json => Ok(serde_json::Value::Array(
            data.runs
                .iter()
                .map(|r| {
                    let i = &r.info;
                    let mut row = serde_json::json!({"sweep_id": data.id.0, "job_id": r.job_id.0, "w_j": r.run.w_j,
                        "seed": r.run.seed, "state": state(r.run.state), "train_steps": i.train_steps,
                        "test_steps": i.test_steps, "attempts": i.attempts, "worker": i.worker, "host": i.host,
                        "wall_seconds": i.wall_seconds, "settings": settings_of(data, r), "metrics": r.run.metrics});
                    if !data.settings.is_empty() {
                        row["group"] = i.group.into();
                    }
                    row
                })
                .collect(),
        )
        .to_string()
            + "\n"),
        Format::Table => Err(OutputError::Format("export writes csv or json, not a table")),
        Format::Csv => {
            let all: Vec<BTreeMap<String, serde_json::Value>> =
                data.runs.iter().map(|r| settings_of(data, r)).collect();
            let settings: BTreeSet<&String> = all.iter().flat_map(|s| s.keys()).collect();
            let rows = data
                .runs
                .iter()
                .zip(&all)
                .map(|(r, own)| {
                    let i = &r.info;
                    let mut row = vec![
                        data.id.0.clone(),
                        r.job_id.0.clone(),
                        r.run.w_j.to_string(),
                        r.run.seed.to_string(),
                        state(r.run.state),
                        i.train_steps.to_string(),
                        i.test_steps.to_string(),
                        i.attempts.to_string(),
                        i.worker.as_ref().map(|w| w.0.clone()).unwrap_or_default(),
                        i.host.clone(),
                        opt(i.wall_seconds),
                    ];
                    match &r.run.metrics {
                        Some(m) => {
                            row.push(m.episodes.to_string());
                            row.extend(sim_core::METRICS.iter().map(|metric| (metric.read)(m).to_string()));
                        }
                        None => row.resize(EXPORT_KEYS.len() + sim_core::METRICS.len(), String::new()),
                    }
                    row.extend(settings.iter().map(|k| own.get(*k).map(setting_text).unwrap_or_default()));
                    row
                })
                .collect();
            let mut header = export_columns();
            header.extend(settings.iter().map(|k| k.as_str()));
            csv_text(&header, rows)
        }
    }
}

/// A run's settings that differ from the defaults, and, in a sweep with a
/// [grid], every gridded key's value for its group, default or not.
fn settings_of(data: &SweepData, r: &RunData) -> BTreeMap<String, serde_json::Value> {
    let mut out = r.info.settings.clone();
    // Without a grid, a group's setting is empty.
    out.extend(data.settings.setting(r.info.group as usize));
    out
}

/// Columns of a run's `records.csv`: one row per training episode.
pub const RECORD_COLUMNS: [&str; 4] = ["end_step", "episode_return", "length", "outcome"];

/// A run's training records as CSV, one row per episode.
pub fn records_csv(records: &[EpisodeRecord]) -> Result<String, OutputError> {
    let rows = records
        .iter()
        .map(|r| {
            let outcome = serde_json::to_value(r.outcome).ok().and_then(|v| v.as_str().map(str::to_owned));
            vec![
                r.end_step.to_string(),
                r.episode_return.to_string(),
                r.length.to_string(),
                outcome.unwrap_or_default(),
            ]
        })
        .collect();
    csv_text(&RECORD_COLUMNS, rows)
}

/// A setting's value in a CSV cell: strings bare, the rest as JSON.
fn setting_text(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}
