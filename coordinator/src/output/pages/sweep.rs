//! The sweeps page and one sweep's page: progress, the Pareto plot (IQM
//! points with CI whiskers on both axes, dominated ones grey, per-seed
//! fronts, the median attainment surface and its 25–75% band), the
//! hypervolume, the metric-vs-`w_j` panels and the run table.

use std::collections::HashMap;
use std::fmt::Write;

use super::chart::{Axis, Chart, Mark};
use super::runs::{controls, sparkline, RunsView};
use super::{
    anchor, colour_of, esc, num, page, pareto, progress, seed_colour, weight, Frame, GREY, IQM, MAX_DOTS,
    MAX_SEED_LINES,
};
use crate::analysis::adaptive::Targets;
use crate::analysis::aggregate::{Report, METRICS};
use crate::analysis::compare::Comparison;
use crate::model::ids::JobId;
use crate::model::ids::Millis;
use crate::model::jobs::Phase;
use crate::query::groups::GroupReport;
use crate::query::runs::SweepData;
use crate::query::snapshot::{JobStatus, Snapshot, SweepStatus};
use sim_core::RunMetrics;

use super::standing::{self, eta};

fn counts(jobs: &[&JobStatus]) -> String {
    Phase::ALL
        .iter()
        .map(|&p| {
            let n = jobs.iter().filter(|j| j.phase == p).count();
            format!(r#"<span class="state {p}">{n} {p}</span>"#, p = p.as_str())
        })
        .collect::<Vec<_>>()
        .join(" ")
}

fn done(jobs: &[&JobStatus]) -> (u64, u64) {
    jobs.iter().fold((0, 0), |(a, b), j| (a + j.step.min(j.total), b + j.total))
}

/// Steps done of those known and likely to come: an adaptive sweep's runs
/// it likely adds count too, so that its progress does not fall back each
/// time the rule adds one.
fn done_of(sw: Option<&SweepStatus>, jobs: &[&JobStatus]) -> (u64, u64) {
    let (step, total) = done(jobs);
    let per_run = jobs.first().map_or(0, |j| j.total);
    let likely = sw.and_then(|w| w.outlook).map_or(0, |o| o.likely);
    (step, total + likely.saturating_mul(per_run))
}

/// Every sweep, with its progress and runs by state.
pub fn sweeps(frame: &Frame, s: &Snapshot) -> String {
    let mut rows = String::new();
    for w in &s.sweeps {
        let jobs: Vec<&JobStatus> = s.jobs.iter().filter(|j| j.in_sweep(&w.id)).collect();
        let (step, total) = done_of(Some(w), &jobs);
        let _ = write!(
            rows,
            r#"<tr><td><a href="/sweeps/{id}">{name}</a>{cancelled}</td><td class="id">{id}</td><td>{n}</td><td>{bar}</td><td>{counts}</td></tr>"#,
            id = esc(&w.id.0),
            name = esc(&w.name),
            cancelled = if w.cancelled { r#" <span class="state failed">cancelled</span>"# } else { "" },
            n = jobs.len(),
            bar = progress(step, total),
            counts = counts(&jobs),
        );
    }
    let table = if s.sweeps.is_empty() {
        "<p>No sweeps yet: submit one with <code>coordinator submit FILE</code>.</p>".to_owned()
    } else {
        format!("<table><thead><tr><th>Sweep</th><th>Id</th><th>Runs</th><th>Progress</th><th>By state</th></tr></thead><tbody>{rows}</tbody></table>")
    };
    let main = format!(
        r#"<h1>Sweeps</h1><p class="summary">{} workers alive · eta {}</p>{table}"#,
        s.workers_alive,
        esc(&eta(s))
    );
    page(frame, "Sweeps", &main, s.any_open())
}

/// The confirmation before a sweep is cancelled: what stops, and the form
/// that cancels it.
pub fn confirm_cancel(frame: &Frame, s: &Snapshot) -> String {
    let Some(w) = s.sweeps.first() else { return page(frame, "Cancel", "<p>No such sweep.</p>", false) };
    let id = esc(&w.id.0);
    let open = s.jobs.iter().filter(|j| j.phase.is_open()).count();
    let main = if open == 0 || w.cancelled {
        format!(
            r#"<h1>Cancel {}</h1><p>Nothing to cancel: no run of it is open. <a href="/sweeps/{id}">Back to the sweep</a></p>"#,
            esc(&w.name)
        )
    } else {
        format!(
            r#"<h1>Cancel {name}?</h1><p>Its {open} open runs stop: queued ones are not leased, running ones are told to stop at their next heartbeat. Finished runs and their results stay; <code>coordinator retry {id}</code> queues the cancelled ones again.</p>
<form method="post" action="/sweeps/{id}/cancel" class="action"><input type="hidden" name="csrf" value="{csrf}"><button class="danger">Yes, cancel the sweep</button> <a href="/sweeps/{id}">No, back to the sweep</a></form>"#,
            name = esc(&w.name),
            csrf = esc(&frame.csrf),
        )
    };
    page(frame, &format!("Cancel {}", w.name), &main, false)
}

/// The sorted seeds of a sweep, whose index picks each seed's colour.
/// The seeds of a sweep's runs, ascending: a seed's colour is its place here.
pub fn seeds(s: &Snapshot) -> Vec<u64> {
    let mut v: Vec<u64> = s.jobs.iter().map(|j| j.seed).collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// A sweep page's figures: the Pareto plot and the metric panels, which
/// depend only on its runs' states and results, so that a cache can keep
/// them while those stay the same (they are most of the page's bytes).
pub struct Figures {
    pareto: String,
    panels: String,
    groups: String,
}

/// The figures of the sweep whose snapshot is `s`, aggregate `report` and
/// runs `data` (for a sweep with a [grid], its first setting group's), and
/// its setting groups' reports and comparisons (none without a grid).
pub fn figures(
    s: &Snapshot,
    report: &Report,
    data: &SweepData,
    groups: &[GroupReport],
    comparisons: &[Comparison],
) -> Figures {
    let seeds = seeds(s);
    Figures {
        pareto: pareto::plot(report, data, &seeds),
        panels: panels(report, data, &seeds),
        groups: super::groups::groups_section(groups, comparisons),
    }
}

/// Where a sweep page's figures come from.
pub struct Shown<'a> {
    /// The figures.
    pub figures: &'a Figures,
    /// What names them: the state of the runs they were drawn from.
    pub tag: &'a str,
    /// The browser already shows the figures of `tag` (`live.js` says so
    /// as it refreshes): send a placeholder for it to keep them in.
    pub kept: bool,
}

/// The run table's page of a sweep page.
pub struct Table<'a> {
    /// The view (filters, sort, page).
    pub view: &'a RunsView,
    /// The page's rows.
    pub rows: Vec<&'a JobStatus>,
    /// The rows the view keeps, over all pages.
    pub kept: usize,
    /// The recent training return of the page's running jobs.
    pub recent: &'a HashMap<JobId, f64>,
    /// The sparkline points of the page's finished runs.
    pub sparks: &'a HashMap<JobId, Vec<f32>>,
    /// Each finished run's metrics.
    pub metrics: &'a HashMap<&'a JobId, &'a RunMetrics>,
}

/// One sweep: `s` is its snapshot, `report` its aggregate, `data` its runs,
/// `shown` their figures, `table` its run table's page, `curves` its
/// training curves' section ([`super::curves::section`]), `now` the time.
/// The figures, which change only when a run's state does, are in `<div
/// id="figures" data-tag="TAG">`, or, when `shown.kept`, that element empty
/// with `data-keep`.
pub fn sweep(
    frame: &Frame,
    s: &Snapshot,
    (report, targets): (&Report, Option<&Targets>),
    data: &SweepData,
    shown: &Shown<'_>,
    (table, curves, now): (&Table<'_>, &str, Millis),
) -> String {
    let jobs: Vec<&JobStatus> = s.jobs.iter().collect();
    let sw = s.sweeps.first();
    let (step, total) = done_of(sw, &jobs);
    let seeds = seeds(s);
    let cancelled = s.sweeps.first().is_some_and(|w| w.cancelled);
    let id = esc(&data.id.0);
    // A link to a confirmation page: one click never cancels a sweep.
    let cancel = if s.any_open() && !cancelled {
        format!(r#"<p class="action"><a class="button" href="/sweeps/{id}/cancel">Cancel sweep…</a></p>"#)
    } else {
        String::new()
    };
    let hv = match &report.hypervolume {
        Some(h) => format!(
            "hypervolume (IQM over seeds) <b>{}</b>, 95% CI [{}, {}], reference ({}, {} m/s³)",
            num(Some(h.iqm), 3),
            num(Some(h.iqm_ci.lo), 3),
            num(Some(h.iqm_ci.hi), 3),
            report.reference.x,
            report.reference.y
        ),
        None => "hypervolume: once a seed has a finished run".to_owned(),
    };
    let timing = sw.map(|w| standing::timing(w, now)).filter(|t| !t.is_empty());
    let mut main = format!(
        r#"<h1>{name}</h1><p class="summary"><span class="id">{id}</span> · {n} · {bar} · {counts}{alive}{state}</p>{timing}{cancel}
{adaptive}<p class="links">Data: <a href="/api/v1/sweeps/{id}/export.csv">export.csv</a> · <a href="/api/v1/sweeps/{id}/export.json">export.json</a> · <a href="/api/v1/sweeps/{id}/pareto">pareto JSON</a></p>
{figures}
<section><h2>Training curves{of}</h2>{curves}</section>
<section><h2>Runs</h2>{table}</section>"#,
        name = esc(&data.name),
        n = sw.map_or_else(|| format!("{} runs", jobs.len()), |w| standing::runs(w, jobs.len())),
        bar = progress(step, total),
        counts = counts(&jobs),
        // Only while runs are open: a finished page stops refreshing, and a
        // count it showed then would disagree with `status` later.
        alive = if s.any_open() {
            format!(" · {} workers alive · eta {}", s.workers_alive, esc(&eta(s)))
        } else {
            " · done".to_owned()
        },
        timing = timing.map(|t| format!(r#"<p class="timing">{}</p>"#, esc(&t))).unwrap_or_default(),
        adaptive = sw.map(|w| standing::adaptive(w, targets, data)).unwrap_or_default(),
        state = if cancelled { r#" · <span class="state failed">cancelled</span>"# } else { "" },
        figures = figures_div(shown, &hv, &seeds),
        // The curves are of the runs the figures show.
        of = if data.settings.is_empty() { "" } else { " of setting group 0" },
        table = run_table(s, data, &seeds, table),
    );
    main.push('\n');
    page(frame, &data.name, &main, s.any_open())
}

/// The figures' element of a sweep page, or its placeholder.
fn figures_div(shown: &Shown<'_>, hv: &str, seeds: &[u64]) -> String {
    let tag = esc(shown.tag);
    if shown.kept {
        return format!(r#"<div id="figures" data-tag="{tag}" data-keep="1"></div>"#);
    }
    let of = if shown.figures.groups.is_empty() { "" } else { " of setting group 0" };
    format!(
        r#"<div id="figures" data-tag="{tag}">{groups}<section><h2>Pareto front{of}</h2><p class="note">{hv}</p>{pareto}</section>
<section><h2>Metrics by w<sub>j</sub>{of}</h2><p class="note">IQM line, its 95% bootstrap band, and one dot per seed. {legend}</p><div class="panels">{panels}</div></section></div>"#,
        groups = shown.figures.groups,
        pareto = shown.figures.pareto,
        legend = legend(seeds),
        panels = shown.figures.panels,
    )
}

fn legend(seeds: &[u64]) -> String {
    let more = seeds.len().saturating_sub(MAX_SEED_LINES);
    let rest = if more > 0 { format!(" … and {more} more seeds") } else { String::new() };
    seeds
        .iter()
        .take(MAX_SEED_LINES)
        .enumerate()
        .map(|(i, seed)| {
            format!(
                r#"<span class="seed"><svg width="10" height="10"><circle cx="5" cy="5" r="4" fill="{}"/></svg> seed {seed}</span>"#,
                seed_colour(i)
            )
        })
        .collect::<Vec<_>>()
        .join(" ")
        + &rest
}

/// One small panel per metric: IQM line and band over the grid, seed dots.
fn panels(report: &Report, data: &SweepData, seeds: &[u64]) -> String {
    if data.runs.iter().all(|r| r.run.metrics.is_none()) {
        return r#"<p class="empty">The panels appear once a run has finished.</p>"#.to_owned();
    }
    let names: Vec<String> = report.groups.iter().map(|g| weight(g.w_j)).collect();
    let mut out = String::new();
    for m in METRICS.iter() {
        let mut values = vec![];
        for g in &report.groups {
            if let Some(s) = g.metrics.get(m.name) {
                values.extend([s.iqm_ci.lo, s.iqm_ci.hi]);
            }
        }
        values.extend(data.runs.iter().filter_map(|r| r.run.metrics.as_ref().map(|x| (m.read)(x))));
        let mut c =
            Chart::new(300.0, 200.0, Axis::categories("w_j", &names), Axis::linear(&panel_unit(m), values, &[]));
        let at = |i: usize, v: f64| (i as f64, v);
        let band: Vec<_> = report
            .groups
            .iter()
            .enumerate()
            .filter_map(|(i, g)| g.metrics.get(m.name).map(|s| at(i, s.iqm_ci.lo)))
            .chain(
                report
                    .groups
                    .iter()
                    .enumerate()
                    .rev()
                    .filter_map(|(i, g)| g.metrics.get(m.name).map(|s| at(i, s.iqm_ci.hi))),
            )
            .collect();
        c.area(&band, "band", GREY);
        let line: Vec<_> =
            report.groups.iter().enumerate().filter_map(|(i, g)| g.metrics.get(m.name).map(|s| at(i, s.iqm))).collect();
        c.line(&line, "iqm-line", IQM);
        for r in data.runs.iter().filter(|_| data.runs.len() <= MAX_DOTS) {
            let (Some(x), Some(i)) = (&r.run.metrics, report.groups.iter().position(|g| g.w_j == r.run.w_j)) else {
                continue;
            };
            let k = seeds.iter().position(|&s| s == r.run.seed).unwrap_or(0);
            // Seeds side by side around their w_j, so equal values stay visible.
            let dx = if seeds.len() > 1 { (k as f64 / (seeds.len() - 1) as f64 - 0.5) * 0.3 } else { 0.0 };
            let v = (m.read)(x);
            let title =
                format!("run {} · w_j {} · seed {}\n{} {:.4} {}", r.job_id, r.run.w_j, r.run.seed, m.label, v, m.unit);
            c.dot(
                (i as f64 + dx, v),
                3.0,
                "seed-dot",
                seed_colour(k),
                &Mark { title, href: Some(format!("/runs/{}", r.job_id)) },
            );
        }
        let _ = write!(out, r#"<figure><figcaption>{}</figcaption>{}</figure>"#, esc(m.label), c.finish(m.label));
    }
    out
}

/// A panel's y label: the caption names the metric, so the axis says its
/// unit, or what a unitless value counts.
fn panel_unit(m: &sim_core::Metric) -> String {
    match (m.unit, m.name) {
        ("", "avg_return") => "return per episode".to_owned(),
        ("", _) => "fraction of episodes".to_owned(),
        (unit, _) => unit.to_owned(),
    }
}

/// The run table: the page of rows `t` holds, with its filters and pager.
fn run_table(s: &Snapshot, data: &SweepData, seeds: &[u64], t: &Table<'_>) -> String {
    let mut rows = String::new();
    // Each weight's anchor on its first row only: ids are unique.
    let mut anchored = std::collections::HashSet::new();
    let gridded = s.jobs.iter().any(|j| !j.group.is_empty());
    for j in &t.rows {
        let m = t.metrics.get(&j.id).copied();
        let test = m.map(|m| m.avg_return);
        let training = t.recent.get(&j.id).copied().filter(|_| j.phase.is_open());
        let spark = t.sparks.get(&j.id).map(|p| sparkline(&p.iter().map(|&v| f64::from(v)).collect::<Vec<_>>()));
        let anchor_attr =
            if anchored.insert(anchor(j.w_j)) { format!(r#" id="wj-{}""#, anchor(j.w_j)) } else { String::new() };
        let group = if gridded { format!("<td><code>{}</code></td>", esc(&j.group)) } else { String::new() };
        let _ = write!(
            rows,
            r#"<tr{anchor_attr} class="run" data-href="/runs/{id}"><td><a href="/runs/{id}">{id}</a></td>{group}<td>{w}</td><td><span class="swatch" data-colour="{c}"><svg width="10" height="10"><circle cx="5" cy="5" r="4" fill="{c}"/></svg></span> {seed}</td><td><span class="state {st}">{st}</span></td><td>{att}</td><td>{worker}</td><td>{bar}</td><td>{train}</td><td>{test}{spark}</td><td>{collisions}</td><td>{jerk}</td><td class="why">{why}</td></tr>"#,
            id = esc(&j.id.0),
            w = weight(j.w_j),
            c = colour_of(seeds, j.seed),
            seed = j.seed,
            st = j.phase.as_str(),
            att = j.attempt,
            worker = esc(&j.worker.as_ref().map(|w| w.0.clone()).unwrap_or_default()),
            bar = progress(j.step, j.total),
            train = num(training, 2),
            test = num(test, 2),
            spark = spark.map(|s| format!(" {s}")).unwrap_or_default(),
            collisions = num(m.map(|m| m.collision_rate), 4),
            jerk = num(m.map(|m| m.avg_jerk), 3),
            why = esc(&j.detail),
        );
    }
    let controls = controls(t.view, &data.grid, (t.rows.len(), t.kept, s.jobs.len()));
    let group = if gridded { "<th>Group</th>" } else { "" };
    format!(
        "{controls}<table class=\"runs\"><thead><tr><th>Run</th>{group}<th>w<sub>j</sub></th><th>Seed</th><th>State</th><th>Attempt</th><th>Worker</th><th>Progress</th><th title=\"mean training return of the last 50 episodes, while it runs\">Recent return</th><th title=\"the test return, and the training curve in 24 blocks of episodes\">Test return</th><th>Collision rate</th><th>Avg jerk (m/s³)</th><th>Last failure</th></tr></thead><tbody>{rows}</tbody></table>"
    )
}
