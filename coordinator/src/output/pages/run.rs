//! One run's page (its training curve, metrics, attempts, checkpoint and
//! representative episodes), the workers page and the event log.

use std::fmt::Write;

use sim_core::trace::{F1, P1};
use worker::{EpisodeRecord, Traces};

use super::chart::{Axis, Chart, Mark};
use super::{esc, num, page, progress, weight, Frame};
use crate::model::attempts::Attempted;
use crate::model::ids::Millis;
use crate::model::jobs::Phase;
use crate::output::plot::{smooth, SMOOTHING};
use crate::query::snapshot::JobStatus;
use crate::sched::live::LiveCurve;
use crate::store::Event;

/// Most episodes drawn as dots on a training curve (the moving average
/// uses them all).
const CURVE_DOTS: usize = 600;

/// What a run's page shows.
pub struct RunPage<'a> {
    /// Its row in the status.
    pub status: &'a JobStatus,
    /// Its sweep's name.
    pub sweep_name: &'a str,
    /// Its attempts, oldest first.
    pub history: &'a [Attempted],
    /// Its live training curve while it runs.
    pub live: Option<&'a LiveCurve>,
    /// Its test metrics, once succeeded, as `(label, value, unit)`.
    pub metrics: Vec<(&'static str, f64, &'static str)>,
    /// Its training records, once succeeded.
    pub records: &'a [EpisodeRecord],
    /// Its representative test episodes, once succeeded.
    pub traces: &'a Traces,
    /// The training step of its committed checkpoint, if any.
    pub checkpoint: Option<u64>,
    /// Whether it kept final networks (`coordinator download` has them).
    pub final_nets: bool,
    /// The time now, for a running attempt's time so far.
    pub now: Option<Millis>,
}

/// One run.
pub fn run(frame: &Frame, p: &RunPage) -> String {
    let j = p.status;
    let sweep = esc(&j.sweep.0);
    let id = esc(&j.id.0);
    let mut main = format!(
        r#"<p class="crumbs"><a href="/sweeps/{sweep}">{name}</a> › run</p><h1>Run {id}</h1>
<p class="summary">w<sub>j</sub> {w} · seed {seed} · <span class="state {st}">{st}</span> · attempt {att} · {bar}</p>
{links}"#,
        name = esc(p.sweep_name),
        w = weight(j.w_j),
        seed = j.seed,
        st = j.phase.as_str(),
        att = j.attempt,
        bar = progress(j.step, j.total),
        links = data_links(&id, j.phase, !p.records.is_empty()),
    );
    let curve = match (p.records, p.live) {
        ([], Some(live)) if !live.points().is_empty() => live_curve(live),
        (records, _) => curve(records),
    };
    let _ = write!(main, "<section><h2>Training curve</h2>{curve}</section>");
    if !p.metrics.is_empty() {
        let rows: String = p
            .metrics
            .iter()
            .map(|(label, v, unit)| {
                format!("<tr><th>{}</th><td>{}</td><td>{}</td></tr>", esc(label), num(Some(*v), 4), esc(unit))
            })
            .collect();
        let _ = write!(main, r#"<section><h2>Test metrics</h2><table class="metrics">{rows}</table></section>"#);
    }
    let _ = write!(main, "<section><h2>Attempts</h2>{}</section>", attempts(p));
    let download = format!("<code>coordinator download {id} --out DIR</code> fetches them, with PyTorch-named weights");
    let ck = match (p.checkpoint, j.phase, p.final_nets) {
        (_, Phase::Succeeded, true) => format!("final networks stored; {download}"),
        (_, Phase::Succeeded, false) => "no final networks kept (the run ended before they were kept)".to_owned(),
        (Some(step), _, _) => format!("committed at training step {step}"),
        (None, _, _) => "none committed yet".to_owned(),
    };
    let _ = write!(main, r#"<section><h2>Checkpoint</h2><p>{ck}</p></section>"#);
    let _ = write!(main, "<section><h2>Representative episodes</h2>{}</section>", episodes(p.traces));
    page(frame, &format!("Run {}", j.id), &main, j.phase.is_open())
}

/// The links to a run's stored data: only a run whose result is stored has
/// any (the routes answer 404 before).
fn data_links(id: &str, phase: Phase, stored: bool) -> String {
    if !stored {
        let when = if phase.is_open() { "once it has succeeded" } else { "none: it did not succeed" };
        return format!(r#"<p class="links">Data: {when}</p>"#);
    }
    format!(
        r#"<p class="links">Data: <a href="/api/v1/runs/{id}/records.csv">records.csv</a> · <a href="/api/v1/runs/{id}/records.json">records.json</a> · <a href="/api/v1/runs/{id}/traces.json">traces.json</a></p>"#
    )
}

fn curve(records: &[EpisodeRecord]) -> String {
    if records.is_empty() {
        return r#"<p class="empty">The curve appears with the run's first heartbeat after an episode ends.</p>"#
            .to_owned();
    }
    let returns: Vec<f64> = records.iter().map(|r| r.episode_return).collect();
    let avg = smooth(&returns, SMOOTHING);
    let steps: Vec<f64> = records.iter().map(|r| r.end_step as f64).collect();
    let mut c = curve_chart(&steps, &returns);
    let every = records.len().div_ceil(CURVE_DOTS).max(1);
    for (i, r) in records.iter().enumerate().step_by(every) {
        let title =
            format!("episode {} · step {} · return {:.2} · {:?}", i + 1, r.end_step, r.episode_return, r.outcome);
        c.dot((steps[i], returns[i]), 2.2, "episode", "#80868b", &Mark { title, href: None });
    }
    let line: Vec<(f64, f64)> = steps.iter().copied().zip(avg.iter().copied()).collect();
    c.line(&line, "moving-average", "#1a73e8");
    format!(
        r#"{}<p class="key">grey: each episode's return · blue: moving average over {SMOOTHING} episodes · {} episodes</p>"#,
        c.finish("training curve"),
        records.len()
    )
}

fn curve_chart(steps: &[f64], returns: &[f64]) -> Chart {
    Chart::new(
        760.0,
        320.0,
        Axis::linear("training step", steps.iter().copied(), &[0.0]),
        Axis::linear("return per episode", returns.iter().copied(), &[]),
    )
}

/// The curve of a running job, from its heartbeats: each point the mean of
/// a block of episodes, and a moving average over about [`SMOOTHING`]
/// episodes.
fn live_curve(live: &LiveCurve) -> String {
    let pts = live.points();
    let steps: Vec<f64> = pts.iter().map(|p| p.end_step as f64).collect();
    let means: Vec<f64> = pts.iter().map(|p| p.mean_return).collect();
    let width = pts.iter().map(|p| p.episodes).max().unwrap_or(1);
    let avg = smooth(&means, (SMOOTHING as u64).div_ceil(width).max(1) as usize);
    let mut c = curve_chart(&steps, &means);
    let every = pts.len().div_ceil(CURVE_DOTS).max(1);
    for (i, p) in pts.iter().enumerate().step_by(every) {
        let last = p.first + p.episodes - 1;
        let title = format!("episodes {}–{last} · step {} · mean return {:.2}", p.first, p.end_step, p.mean_return);
        c.dot((steps[i], means[i]), 2.2, "episode", "#80868b", &Mark { title, href: None });
    }
    let line: Vec<(f64, f64)> = steps.iter().copied().zip(avg.iter().copied()).collect();
    c.line(&line, "moving-average", "#1a73e8");
    let each =
        if width == 1 { "each episode's return".to_owned() } else { format!("mean return of up to {width} episodes") };
    let episodes = pts.last().map_or(0, |p| p.first + p.episodes - 1);
    format!(
        r#"{}<p class="key">live, from heartbeats · grey: {each} · blue: moving average over {SMOOTHING} episodes · {episodes} episodes · recent return {}</p>"#,
        c.finish("training curve"),
        num(live.recent_return(), 2)
    )
}

fn attempts(p: &RunPage) -> String {
    if p.history.is_empty() {
        return "<p>Not leased yet.</p>".to_owned();
    }
    let rows: String = p
        .history
        .iter()
        .map(|a| {
            let (end, how) = match &a.ended {
                Some(e) => (crate::output::clock::iso(e.at), e.how.describe()),
                None => ("—".to_owned(), "running".to_owned()),
            };
            let secs = a.seconds(p.now).map(|s| format!("{s:.0} s")).unwrap_or_default();
            format!(
                r#"<tr><td>{}</td><td class="id">{}</td><td>{}</td><td>{}</td><td>{secs}</td><td class="why">{}</td></tr>"#,
                a.attempt,
                esc(&a.worker.0),
                crate::output::clock::iso(a.started),
                esc(&end),
                esc(&how)
            )
        })
        .collect();
    let older = p.history[0].attempt.0.saturating_sub(1);
    let note =
        if older > 0 { format!(r#"<p class="note">{older} older attempts are not kept.</p>"#) } else { String::new() };
    format!(
        r#"<table class="attempts"><thead><tr><th>Attempt</th><th>Worker</th><th>Started</th><th>Ended</th><th>Time</th><th>Why it ended</th></tr></thead><tbody>{rows}</tbody></table>{note}"#
    )
}

fn episodes(traces: &Traces) -> String {
    if traces.is_empty() {
        return r#"<p class="empty">Traces appear once the run has succeeded.</p>"#.to_owned();
    }
    let mut out = String::new();
    for (name, rows) in traces {
        let t: Vec<f64> = rows.iter().map(|r| r.t).collect();
        // NaN where the followed vehicle is off the road: `Chart::line` leaves a gap.
        let gap = |bit: u8, v: f64, r: &sim_core::trace::TraceRow| if r.absent & bit != 0 { f64::NAN } else { v };
        let series = [
            ("m", "#1a73e8", rows.iter().map(|r| r.m.v).collect::<Vec<_>>()),
            ("p1", "#e69f00", rows.iter().map(|r| gap(P1, r.p1.v, r)).collect()),
            ("f1", "#009e73", rows.iter().map(|r| gap(F1, r.f1.v, r)).collect()),
        ];
        let all = series.iter().flat_map(|s| s.2.iter().copied());
        let mut c = Chart::new(
            360.0,
            220.0,
            Axis::linear("time (s)", t.iter().copied(), &[0.0]),
            Axis::linear("speed (m/s)", all, &[]),
        );
        for (_, colour, v) in &series {
            let pts: Vec<_> = t.iter().copied().zip(v.iter().copied()).collect();
            c.line(&pts, "trace", colour);
        }
        // The first row at or past the merge point.
        let merge = rows.iter().find(|r| r.m.d <= 0.0).map(|r| r.t);
        if let Some(at) = merge {
            let ((_, lo), (_, hi)) = (c.bottom_left(), c.top_right());
            c.segment((at, lo), (at, hi), "merge", "#202124");
        }
        let _ = write!(
            out,
            "<figure><figcaption>{} · m blue, p1 orange, f1 green: the vehicles ahead and behind at the merge{}</figcaption>{}</figure>",
            esc(name),
            merge.map(|t| format!(" (dashed, t = {t:.1} s)")).unwrap_or_default(),
            c.finish(name)
        );
    }
    format!(r#"<div class="panels">{out}</div>"#)
}

/// One worker as the workers page shows it.
pub struct WorkerRow {
    /// Its id.
    pub id: String,
    /// Its host, as it said.
    pub host: String,
    /// Jobs it runs at once.
    pub slots: u32,
    /// The jobs leased to it now: id, (steps done, in all), steps per
    /// second lately.
    pub jobs: Vec<(String, (u64, u64), Option<f64>)>,
    /// Seconds since it was last heard from.
    pub seen_ago: f64,
    /// Whether it counts as alive.
    pub alive: bool,
    /// Its quarantine, if it is in one: seconds left, and why.
    pub quarantined: Option<(f64, String)>,
}

/// The workers.
pub fn workers(frame: &Frame, rows: &[WorkerRow]) -> String {
    let body: String = rows
        .iter()
        .map(|w| {
            let state = match (&w.quarantined, w.alive) {
                (Some((left, why)), _) => format!(
                    r#"<span class="state failed" title="{}">quarantined, {:.0} s left</span>"#,
                    esc(why),
                    left
                ),
                (None, true) => r#"<span class="state leased">alive</span>"#.to_owned(),
                (None, false) => r#"<span class="state failed">gone</span>"#.to_owned(),
            };
            let jobs: Vec<String> = w
                .jobs
                .iter()
                .map(|(id, (step, total), rate)| {
                    let pace = rate.map(|r| format!(" · {r:.0} steps/s")).unwrap_or_default();
                    format!(r#"<a href="/runs/{id}">{id}</a> {}{pace}"#, progress(*step, *total), id = esc(id))
                })
                .collect();
            let jobs = if jobs.is_empty() { "—".to_owned() } else { jobs.join("<br>") };
            format!(
                r#"<tr><td class="id">{}</td><td>{}</td><td>{}</td><td>{jobs}</td><td>{:.0} s ago</td><td>{state}</td></tr>"#,
                esc(&w.id),
                esc(&w.host),
                w.slots,
                w.seen_ago,
            )
        })
        .collect();
    let main = if rows.is_empty() {
        "<h1>Workers</h1><p>No worker has registered: start one with <code>worker join --coordinator URL</code>.</p>"
            .to_owned()
    } else {
        format!("<h1>Workers</h1><table><thead><tr><th>Worker</th><th>Host</th><th>Slots</th><th>Running</th><th>Last heartbeat</th><th>State</th></tr></thead><tbody>{body}</tbody></table>")
    };
    page(frame, "Workers", &main, true)
}

/// The event log, newest first; `sweep` is the filter applied, if any.
pub fn events(frame: &Frame, lines: &[Event], sweep: Option<&str>, sweeps: &[(String, String)]) -> String {
    let options: String = sweeps
        .iter()
        .map(|(id, name)| {
            let sel = if Some(id.as_str()) == sweep { " selected" } else { "" };
            format!(r#"<option value="{id}"{sel}>{name} ({id})</option>"#, id = esc(id), name = esc(name))
        })
        .collect();
    let items: String = lines
        .iter()
        .rev()
        .map(|e| {
            let at = e.at.map(|t| format!(r#"<time datetime="{0}">{0}</time> "#, crate::output::clock::iso(t)));
            format!("<li>{}{}</li>", at.unwrap_or_default(), esc(&e.text))
        })
        .collect();
    let items = if items.is_empty() { r#"<li class="empty">No events yet.</li>"#.to_owned() } else { items };
    let main = format!(
        r#"<h1>Events</h1><form method="get" action="/events" class="filter"><label for="sweep">Sweep</label> <select id="sweep" name="sweep"><option value="">all</option>{options}</select> <button>Filter</button></form><ol class="events">{items}</ol>"#
    );
    page(frame, "Events", &main, true)
}
