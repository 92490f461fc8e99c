//! `coordinator plot`: the sweep's figures, each written as SVG and PNG with
//! plotters. Text is drawn with a font shipped inside a crate
//! (`epaint_default_fonts`), so no system font or fontconfig is needed.
//!
//! - `metrics`: the study's metric-vs-`w_j` panels, IQM with its bootstrap
//!   band and every seed's point;
//! - `pareto`: per-seed fronts, the median attainment surface and the band
//!   between the 25% and 75% surfaces;
//! - `training`: per-episode training return, smoothed, per seed, one panel
//!   per `w_j`;
//! - `episode-<i>`: the representative episode of the `i`-th `w_j`: `d`, `v`,
//!   `a` of m, p1 and f1, and m's jerk, over time.

mod figures;

use std::error::Error;
use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::analysis::aggregate::Report;
use crate::query::runs::SweepData;

pub use figures::{representative, smooth, staircase, SMOOTHING};

/// Why a figure could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The output directory could not be made.
    #[error("cannot create {path}: {reason}")]
    Dir {
        /// The directory.
        path: String,
        /// Why.
        reason: String,
    },
    /// Drawing or encoding failed.
    #[error("drawing {path}: {reason}")]
    Draw {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// The font family every figure uses.
const FONT: &str = "sans-serif";

/// Result of drawing onto one backend.
type Drawn = Result<(), Box<dyn Error>>;

/// A figure that can be drawn on any plotters backend.
trait Figure {
    /// Pixel size.
    fn size(&self) -> (u32, u32);
    /// Draws onto `root`.
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn
    where
        DB::ErrorType: 'static;
}

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TrueType font compiled into the crate.
        if plotters::style::register_font(FONT, FontStyle::Normal, epaint_default_fonts::UBUNTU_LIGHT).is_err() {
            tracing::warn!("the bundled font did not load; figures will lack text");
        }
    });
}

/// Writes `name.svg` and `name.png` in `dir`.
fn write<F: Figure>(dir: &Path, name: &str, fig: &F) -> Result<Vec<PathBuf>, PlotError> {
    let draw_err =
        |path: &Path, e: Box<dyn Error>| PlotError::Draw { path: path.display().to_string(), reason: e.to_string() };
    let svg = dir.join(format!("{name}.svg"));
    {
        let root = SVGBackend::new(&svg, fig.size()).into_drawing_area();
        fig.draw(&root).and_then(|()| root.present().map_err(Into::into)).map_err(|e| draw_err(&svg, e))?;
    }
    let png = dir.join(format!("{name}.png"));
    {
        let root = BitMapBackend::new(&png, fig.size()).into_drawing_area();
        fig.draw(&root).and_then(|()| root.present().map_err(Into::into)).map_err(|e| draw_err(&png, e))?;
    }
    Ok(vec![svg, png])
}

/// Draws every figure of `data` (aggregated as `report`) into `dir` and
/// returns the files written. Figures whose data is missing (no finished
/// run yet, no training records) are skipped.
pub fn plot_all(data: &SweepData, report: &Report, dir: &Path) -> Result<Vec<PathBuf>, PlotError> {
    register_font();
    std::fs::create_dir_all(dir)
        .map_err(|e| PlotError::Dir { path: dir.display().to_string(), reason: e.to_string() })?;
    let mut files = Vec::new();
    if report.groups.iter().any(|g| g.succeeded > 0) {
        files.extend(write(dir, "metrics", &figures::Metrics { data, report })?);
        files.extend(write(dir, "pareto", &figures::Pareto { report })?);
    }
    if data.runs.iter().any(|r| !r.records.is_empty()) {
        files.extend(write(dir, "training", &figures::Training { data })?);
    }
    for (i, &w_j) in data.grid.iter().enumerate() {
        if let Some((seed, name, rows)) = representative(data, w_j) {
            files.extend(write(dir, &format!("episode-{i}"), &figures::Episode { w_j, seed, name, rows })?);
        }
    }
    Ok(files)
}
