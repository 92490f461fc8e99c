//! The files of a finished local job: `metrics.json`, `training.csv` (one
//! row per training episode) and `traces/<kind>.csv`.

use std::fs;
use std::path::Path;

use anyhow::Context;
use sim_core::TRACE_COLUMNS;

use crate::runner::JobOutput;

/// Writes `out`'s files into `dir`.
pub fn write(dir: &Path, out: &JobOutput) -> anyhow::Result<()> {
    fs::create_dir_all(dir.join("traces")).with_context(|| format!("creating {}", dir.display()))?;
    let metrics = dir.join("metrics.json");
    fs::write(&metrics, serde_json::to_vec_pretty(&out.metrics)?)
        .with_context(|| format!("writing {}", metrics.display()))?;

    let path = dir.join("training.csv");
    let mut w = csv::Writer::from_path(&path).with_context(|| format!("writing {}", path.display()))?;
    w.write_record(["episode", "end_step", "return", "length", "outcome"])?;
    for (i, r) in out.records.iter().enumerate() {
        let outcome = serde_json::to_value(r.outcome)?;
        let outcome = outcome.as_str().unwrap_or("unknown").to_owned();
        w.write_record([
            (i + 1).to_string(),
            r.end_step.to_string(),
            r.episode_return.to_string(),
            r.length.to_string(),
            outcome,
        ])?;
    }
    w.flush()?;

    for (name, rows) in &out.traces {
        let path = dir.join("traces").join(format!("{name}.csv"));
        let mut w = csv::Writer::from_path(&path).with_context(|| format!("writing {}", path.display()))?;
        w.write_record(TRACE_COLUMNS)?;
        for row in rows {
            w.write_record(row.to_array().iter().map(f64::to_string))?;
        }
        w.flush()?;
    }
    Ok(())
}
