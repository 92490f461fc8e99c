//! Where a sweep stands on its page: when it started and how long it has
//! run, the ETA with its range, and an adaptive sweep's runs against its
//! cap, each weight's seeds and each CI-width target against its width.

use std::fmt::Write;

use super::{esc, num, weight};
use crate::analysis::adaptive::Targets;
use crate::model::ids::Millis;
use crate::output::clock::iso;
use crate::output::status::hms;
use crate::query::runs::SweepData;
use crate::query::snapshot::{Snapshot, SweepStatus};

/// The ETA in words: the point, and the range when adaptive sweeps may
/// still add runs (the open runs alone to every run they may add).
pub fn eta(s: &Snapshot) -> String {
    match (s.workers_alive, s.eta_seconds, s.eta_range) {
        (_, _, _) if !s.any_open() => "done".to_owned(),
        (0, _, _) => "no workers alive".to_owned(),
        (_, Some(e), Some((lo, hi))) => format!("{} (range {} to {})", hms(e), hms(lo), hms(hi)),
        (_, Some(e), None) => hms(e),
        (_, None, _) => "after the first run ends".to_owned(),
    }
}

/// "started T · elapsed D", or "took D" once it ended; empty before its
/// first lease.
pub fn timing(sw: &SweepStatus, now: Millis) -> String {
    let Some(started) = sw.started else { return String::new() };
    match sw.ended {
        Some(end) => format!("started {} · took {}", iso(started), hms(end.saturating_sub(started) as f64 / 1000.0)),
        None => format!("started {} · elapsed {}", iso(started), hms(now.saturating_sub(started) as f64 / 1000.0)),
    }
}

/// The runs of a sweep in words: "12 runs", or for an adaptive sweep
/// "12 runs, likely 14, at most 16: the rule may add runs".
pub fn runs(sw: &SweepStatus, n: usize) -> String {
    match sw.outlook {
        Some(o) if o.most > 0 => format!(
            "{n} runs so far, likely {}, at most {}: the adaptive rule may add runs",
            n as u64 + o.likely,
            n as u64 + o.most
        ),
        Some(_) => format!("{n} runs (adaptive: no more to add)"),
        None => format!("{n} runs"),
    }
}

/// An adaptive sweep's section: the rule's standing, each weight's
/// seeds, and each target's CI width against it. Empty for other sweeps.
pub fn adaptive(sw: &SweepStatus, targets: Option<&Targets>, data: &SweepData) -> String {
    let Some(t) = targets else { return String::new() };
    let metrics: Vec<&String> = t.config.ci_width.keys().collect();
    let mut weights: Vec<f64> = t.targets.iter().map(|x| x.w_j).collect();
    weights.dedup();
    let mut rows = String::new();
    for w in &weights {
        let seeds = data.runs.iter().filter(|r| r.run.w_j == *w).count();
        let _ = write!(rows, "<tr><td>{}</td><td>{seeds}</td>", weight(*w));
        for m in &metrics {
            let cell = t.targets.iter().find(|x| x.w_j == *w && &x.metric == *m).map(|x| {
                let (class, word) = if x.met { ("met", "met") } else { ("open", "wider") };
                format!(r#"<td class="{class}">{} of {} · {word}</td>"#, num(x.width, 4), num(Some(x.target), 4))
            });
            rows += &cell.unwrap_or_else(|| "<td>—</td>".to_owned());
        }
        rows += "</tr>";
    }
    let met = t.targets.iter().filter(|x| x.met).count();
    let heads: String = metrics.iter().map(|m| format!("<th>{} CI width</th>", esc(m))).collect();
    format!(
        r#"<section id="adaptive"><h2>Adaptive standing</h2><p class="note">{} · {met} of {} targets met · seeds {}–{} per w<sub>j</sub>, at most {} runs</p><table class="standing"><thead><tr><th>w<sub>j</sub></th><th>Seeds</th>{heads}</tr></thead><tbody>{rows}</tbody></table></section>"#,
        esc(&sw.note),
        t.targets.len(),
        t.config.min_seeds,
        t.config.max_seeds,
        t.config.max_runs,
    )
}
