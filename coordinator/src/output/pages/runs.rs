//! A sweep page's run table, paged on the server: filtered by state,
//! `w_j`, seed and worker, sorted by any column, [`PAGE_ROWS`] rows a page,
//! so that a 100,000-run sweep's page stays small and quick (only the
//! page's rows are rendered, and the live refresh asks for the same page).
//! The view is the query string (`?state=leased&sort=collision_rate&desc=1
//! &page=3`), so a view is a link, and `live.js` refreshes it as it is.

use std::cmp::Ordering;
use std::collections::HashMap;
use std::fmt::Write;

use sim_core::RunMetrics;

use super::curves::CurvesView;
use super::{esc, hidden_inputs, num, option, weight};
use crate::model::ids::JobId;
use crate::model::jobs::Phase;
use crate::query::snapshot::JobStatus;

/// Rows a page shows.
pub const PAGE_ROWS: usize = 100;

/// Longest worker filter, in bytes (a worker id is far shorter).
const MAX_WORKER_FILTER: usize = 256;

/// A column the table sorts by.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum SortKey {
    /// The sweep's own order (grid order).
    #[default]
    Grid,
    WJ,
    Seed,
    State,
    Progress,
    TestReturn,
    CollisionRate,
    AvgJerk,
    Worker,
}

impl SortKey {
    const ALL: [SortKey; 9] = [
        SortKey::Grid,
        SortKey::WJ,
        SortKey::Seed,
        SortKey::State,
        SortKey::Progress,
        SortKey::TestReturn,
        SortKey::CollisionRate,
        SortKey::AvgJerk,
        SortKey::Worker,
    ];

    /// Its name in the query string.
    pub fn as_str(self) -> &'static str {
        match self {
            SortKey::Grid => "grid",
            SortKey::WJ => "w_j",
            SortKey::Seed => "seed",
            SortKey::State => "state",
            SortKey::Progress => "progress",
            SortKey::TestReturn => "test_return",
            SortKey::CollisionRate => "collision_rate",
            SortKey::AvgJerk => "avg_jerk",
            SortKey::Worker => "worker",
        }
    }

    fn label(self) -> &'static str {
        match self {
            SortKey::Grid => "grid order",
            SortKey::WJ => "w_j",
            SortKey::Seed => "seed",
            SortKey::State => "state",
            SortKey::Progress => "progress",
            SortKey::TestReturn => "test return",
            SortKey::CollisionRate => "collision rate",
            SortKey::AvgJerk => "avg jerk",
            SortKey::Worker => "worker",
        }
    }
}

/// The query string of a sweep page, as it came (every field optional).
#[derive(Debug, Clone, Default, serde::Deserialize)]
pub struct RunsQuery {
    #[serde(default)]
    pub page: Option<String>,
    #[serde(default)]
    pub sort: Option<String>,
    #[serde(default)]
    pub desc: Option<String>,
    #[serde(default)]
    pub state: Option<String>,
    #[serde(default)]
    pub w_j: Option<String>,
    #[serde(default)]
    pub seed: Option<String>,
    #[serde(default)]
    pub worker: Option<String>,
    #[serde(default)]
    pub smooth: Option<String>,
    #[serde(default)]
    pub axis: Option<String>,
}

/// A checked view of the run table.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunsView {
    /// The page, from 0.
    pub page: usize,
    pub sort: SortKey,
    pub desc: bool,
    pub state: Option<Phase>,
    pub w_j: Option<f64>,
    pub seed: Option<u64>,
    /// Rows whose worker id contains it.
    pub worker: Option<String>,
    /// How the training curves above the table are drawn.
    pub curves: CurvesView,
}

/// A query that names no view: the field and what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{field}`: {reason}")]
pub struct BadView {
    pub field: &'static str,
    pub reason: String,
}

fn given(v: &Option<String>) -> Option<&str> {
    v.as_deref().map(str::trim).filter(|v| !v.is_empty())
}

impl RunsView {
    /// The view `q` names; an empty field is no filter.
    pub fn parse(q: &RunsQuery) -> Result<Self, BadView> {
        let bad = |field, reason: String| BadView { field, reason };
        let page = match given(&q.page) {
            Some(p) => p.parse().map_err(|_| bad("page", format!("{p:?} is not a page number")))?,
            None => 0,
        };
        let sort = match given(&q.sort) {
            Some(s) => SortKey::ALL.into_iter().find(|k| k.as_str() == s).ok_or_else(|| {
                let names: Vec<&str> = SortKey::ALL.iter().map(|k| k.as_str()).collect();
                bad("sort", format!("{s:?} is none of {}", names.join(", ")))
            })?,
            None => SortKey::Grid,
        };
        let desc = matches!(given(&q.desc), Some("1" | "true"));
        let state = given(&q.state).map(|s| s.parse::<Phase>().map_err(|e| bad("state", e.to_string()))).transpose()?;
        let w_j = given(&q.w_j)
            .map(|w| {
                w.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| bad("w_j", format!("{w:?} is not a weight")))
            })
            .transpose()?;
        let seed = given(&q.seed)
            .map(|s| s.parse::<u64>().map_err(|_| bad("seed", format!("{s:?} is not a seed"))))
            .transpose()?;
        let worker = given(&q.worker).map(str::to_owned);
        if worker.as_ref().is_some_and(|w| w.len() > MAX_WORKER_FILTER) {
            return Err(bad("worker", format!("longer than {MAX_WORKER_FILTER} bytes")));
        }
        let curves = CurvesView::parse(given(&q.smooth), given(&q.axis)).map_err(|(f, why)| bad(f, why))?;
        Ok(Self { page, sort, desc, state, w_j, seed, worker, curves })
    }

    fn keeps(&self, j: &JobStatus) -> bool {
        self.state.is_none_or(|p| j.phase == p)
            && self.w_j.is_none_or(|w| j.w_j == w)
            && self.seed.is_none_or(|s| j.seed == s)
            && self.worker.as_ref().is_none_or(|w| j.worker.as_ref().is_some_and(|x| x.0.contains(w.as_str())))
    }

    /// This view's query string with `page` set to `page`.
    fn link(&self, page: usize) -> String {
        let mut parts = self.table_parts();
        parts.extend(self.curves.query());
        if page > 0 {
            parts.push(format!("page={page}"));
        }
        format!("?{}", parts.join("&"))
    }

    /// The run table's filters and sort as hidden form inputs, for a form
    /// that changes the rest of the view (the curves') and keeps them.
    pub fn table_inputs(&self) -> String {
        let parts = self.table_parts();
        hidden_inputs(parts.iter().filter_map(|p| p.split_once('=')).map(|(k, v)| (k, unpercent(v))))
    }

    /// The table's filters and sort as query-string parts (not its page).
    fn table_parts(&self) -> Vec<String> {
        let mut parts = vec![];
        if self.sort != SortKey::Grid {
            parts.push(format!("sort={}", self.sort.as_str()));
        }
        if self.desc {
            parts.push("desc=1".to_owned());
        }
        if let Some(p) = self.state {
            parts.push(format!("state={}", p.as_str()));
        }
        if let Some(w) = self.w_j {
            parts.push(format!("w_j={}", weight(w)));
        }
        if let Some(s) = self.seed {
            parts.push(format!("seed={s}"));
        }
        if let Some(w) = &self.worker {
            parts.push(format!("worker={}", percent(w)));
        }
        parts
    }
}

/// A value [`percent`] wrote, as it was.
fn unpercent(v: &str) -> String {
    let b = v.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = b.get(i + 1..i + 3).and_then(|h| u8::from_str_radix(std::str::from_utf8(h).ok()?, 16).ok());
        match (b[i], hex) {
            (b'%', Some(byte)) => {
                out.push(byte);
                i += 3;
            }
            (c, _) => {
                out.push(c);
                i += 1;
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// `text` safe inside a query string's value.
fn percent(text: &str) -> String {
    text.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// The rows of `jobs` the view keeps, sorted, and how many it keeps in
/// all; `metrics` holds each finished run's.
pub fn select<'a>(
    view: &RunsView,
    jobs: &'a [JobStatus],
    metrics: &HashMap<&JobId, &RunMetrics>,
) -> (Vec<&'a JobStatus>, usize) {
    let mut kept: Vec<&JobStatus> = jobs.iter().filter(|j| view.keeps(j)).collect();
    let of = |j: &JobStatus, read: fn(&RunMetrics) -> f64| metrics.get(&j.id).map(|m| read(m));
    // Rows without the value (an unfinished run) sort last either way.
    let by_value = |a: Option<f64>, b: Option<f64>, desc: bool| match (a, b) {
        (Some(x), Some(y)) if desc => y.total_cmp(&x),
        (Some(x), Some(y)) => x.total_cmp(&y),
        (Some(_), None) => Ordering::Less,
        (None, Some(_)) => Ordering::Greater,
        (None, None) => Ordering::Equal,
    };
    let d = view.desc;
    let flip = |o: Ordering| if d { o.reverse() } else { o };
    match view.sort {
        SortKey::Grid => {
            if d {
                kept.reverse();
            }
        }
        SortKey::WJ => kept.sort_by(|a, b| flip(a.w_j.total_cmp(&b.w_j))),
        SortKey::Seed => kept.sort_by(|a, b| flip(a.seed.cmp(&b.seed))),
        SortKey::State => kept.sort_by(|a, b| flip(a.phase.as_str().cmp(b.phase.as_str()))),
        SortKey::Progress => kept.sort_by(|a, b| {
            let p = |j: &JobStatus| if j.total == 0 { 0.0 } else { j.step.min(j.total) as f64 / j.total as f64 };
            flip(p(a).total_cmp(&p(b)))
        }),
        SortKey::Worker => kept.sort_by(|a, b| flip(a.worker.cmp(&b.worker))),
        SortKey::TestReturn => kept.sort_by(|a, b| by_value(of(a, |m| m.avg_return), of(b, |m| m.avg_return), d)),
        SortKey::CollisionRate => {
            kept.sort_by(|a, b| by_value(of(a, |m| m.collision_rate), of(b, |m| m.collision_rate), d))
        }
        SortKey::AvgJerk => kept.sort_by(|a, b| by_value(of(a, |m| m.avg_jerk), of(b, |m| m.avg_jerk), d)),
    }
    let n = kept.len();
    let from = (view.page * PAGE_ROWS).min(n);
    let to = (from + PAGE_ROWS).min(n);
    (kept.drain(from..to).collect(), n)
}

/// The filter form and the pager above the table: `weights` are the
/// sweep's, `shown` the rows on this page, `kept` those the view keeps of
/// `all`.
pub fn controls(view: &RunsView, weights: &[f64], (shown, kept, all): (usize, usize, usize)) -> String {
    let states: String = std::iter::once(option("", "any", view.state.is_none()))
        .chain(Phase::ALL.iter().map(|p| option(p.as_str(), p.as_str(), view.state == Some(*p))))
        .collect();
    let ws: String = std::iter::once(option("", "any", view.w_j.is_none()))
        .chain(weights.iter().map(|w| option(&weight(*w), &weight(*w), view.w_j == Some(*w))))
        .collect();
    let sorts: String = SortKey::ALL.iter().map(|k| option(k.as_str(), k.label(), view.sort == *k)).collect();
    let order = option("", "ascending", !view.desc) + &option("1", "descending", view.desc);
    let mut out = format!(
        r#"<form method="get" class="filter runs-filter"><label for="f-state">State</label> <select id="f-state" name="state">{states}</select> <label for="f-wj">w<sub>j</sub></label> <select id="f-wj" name="w_j">{ws}</select> <label for="f-seed">Seed</label> <input id="f-seed" name="seed" size="6" value="{seed}"> <label for="f-worker">Worker</label> <input id="f-worker" name="worker" size="14" value="{worker}"> <label for="f-sort">Sort by</label> <select id="f-sort" name="sort">{sorts}</select> <select name="desc" aria-label="order">{order}</select>{curves} <button>Show</button></form>"#,
        seed = view.seed.map(|s| s.to_string()).unwrap_or_default(),
        worker = esc(view.worker.as_deref().unwrap_or("")),
        curves = {
            let parts = view.curves.query();
            hidden_inputs(parts.iter().filter_map(|p| p.split_once('=')).map(|(k, v)| (k, v.to_owned())))
        },
    );
    let first = view.page * PAGE_ROWS;
    let range = if shown == 0 { "no runs".to_owned() } else { format!("runs {}–{}", first + 1, first + shown) };
    let of = if kept == all { format!("of {all}") } else { format!("of {kept} that match ({all} in all)") };
    let prev = if view.page > 0 {
        format!(r#"<a rel="prev" href="{}">← previous</a> · "#, esc(&view.link(view.page - 1)))
    } else {
        String::new()
    };
    let next = if first + shown < kept {
        format!(r#" · <a rel="next" href="{}">next →</a>"#, esc(&view.link(view.page + 1)))
    } else {
        String::new()
    };
    let _ = write!(out, r#"<p class="pager">{prev}{range} {of}{next}</p>"#);
    out
}

/// A small line of a run's training returns (a sparkline), `points`
/// oldest first; empty when there are fewer than two.
pub fn sparkline(points: &[f64]) -> String {
    let finite: Vec<f64> = points.iter().copied().filter(|v| v.is_finite()).collect();
    if finite.len() < 2 {
        return String::new();
    }
    let (lo, hi) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let span = if hi > lo { hi - lo } else { 1.0 };
    let (w, h) = (60.0, 16.0);
    let step = w / (finite.len() - 1) as f64;
    let mut d = String::new();
    for (i, v) in finite.iter().enumerate() {
        let _ = write!(
            d,
            "{}{:.1},{:.1}",
            if i == 0 { "M" } else { "L" },
            i as f64 * step,
            h - 1.0 - (v - lo) / span * (h - 2.0)
        );
    }
    format!(
        r##"<svg class="spark" width="60" height="16" viewBox="0 0 60 16" role="img" aria-label="training return from {} to {}"><path d="{d}" fill="none" stroke="#1a73e8" stroke-width="1"/></svg>"##,
        num(finite.first().copied(), 2),
        num(finite.last().copied(), 2)
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ids::{Attempt, SweepId, WorkerId};

    fn job(i: u64, w_j: f64, phase: Phase, worker: &str) -> JobStatus {
        JobStatus {
            id: JobId(format!("j{i:03}")),
            sweep: SweepId("s".into()),
            also: vec![],
            w_j,
            seed: i,
            phase,
            attempt: Attempt(1),
            worker: (!worker.is_empty()).then(|| WorkerId(worker.into())),
            seconds: None,
            step: i,
            total: 10,
            detail: String::new(),
            group: String::new(),
        }
    }

    fn q(pairs: &[(&str, &str)]) -> RunsQuery {
        let mut q = RunsQuery::default();
        for (k, v) in pairs {
            let v = Some((*v).to_owned());
            match *k {
                "page" => q.page = v,
                "sort" => q.sort = v,
                "desc" => q.desc = v,
                "state" => q.state = v,
                "w_j" => q.w_j = v,
                "seed" => q.seed = v,
                "worker" => q.worker = v,
                _ => unreachable!(),
            }
        }
        q
    }

    #[test]
    fn a_view_filters_sorts_and_pages_and_a_bad_one_is_named() {
        let jobs: Vec<JobStatus> = (0..250)
            .map(|i| {
                job(
                    i,
                    if i % 2 == 0 { 0.0 } else { 0.015 },
                    if i < 5 { Phase::Leased } else { Phase::Queued },
                    if i < 5 { "w-a" } else { "" },
                )
            })
            .collect();
        let m = RunMetrics { collision_rate: 0.5, ..Default::default() };
        let low = RunMetrics { collision_rate: 0.1, ..Default::default() };
        let metrics: HashMap<&JobId, &RunMetrics> = [(&jobs[7].id, &m), (&jobs[9].id, &low)].into();

        let all = RunsView::parse(&q(&[])).unwrap();
        let (rows, n) = select(&all, &jobs, &metrics);
        assert_eq!((rows.len(), n, rows[0].seed), (PAGE_ROWS, 250, 0));
        let last = RunsView::parse(&q(&[("page", "2")])).unwrap();
        let (rows, _) = select(&last, &jobs, &metrics);
        assert_eq!((rows.len(), rows[0].seed), (50, 200));
        // Odd seeds are w_j 0.015; by collision rate, lowest first, the
        // runs without metrics last.
        let v = RunsView::parse(&q(&[("w_j", "0.015"), ("sort", "collision_rate")])).unwrap();
        let (rows, n) = select(&v, &jobs, &metrics);
        assert_eq!((n, rows[0].seed, rows[1].seed), (125, 9, 7));
        let v = RunsView::parse(&q(&[("w_j", "0.015"), ("sort", "collision_rate"), ("desc", "1")])).unwrap();
        assert_eq!(select(&v, &jobs, &metrics).0[0].seed, 7);
        let v = RunsView::parse(&q(&[("state", "leased"), ("worker", "w-")])).unwrap();
        assert_eq!(select(&v, &jobs, &metrics).1, 5);
        let v = RunsView::parse(&q(&[("seed", "42"), ("sort", "seed"), ("desc", "1")])).unwrap();
        assert_eq!(select(&v, &jobs, &metrics).0.iter().map(|j| j.seed).collect::<Vec<_>>(), [42]);
        // The pager links keep the view.
        let v = RunsView::parse(&q(&[("state", "queued"), ("worker", "a b&c")])).unwrap();
        assert_eq!(v.link(3), "?state=queued&worker=a%20b%26c&page=3");

        for (field, bad) in [("page", "-1"), ("sort", "colour"), ("state", "done"), ("w_j", "NaN"), ("seed", "x")] {
            let e = RunsView::parse(&q(&[(field, bad)])).unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
        assert_eq!(RunsView::parse(&q(&[("worker", &"w".repeat(300))])).unwrap_err().field, "worker");
    }

    #[test]
    fn a_sparkline_spans_its_box() {
        let s = sparkline(&[-1.0, 0.0, 1.0]);
        assert!(s.contains(r#"d="M0.0,15.0L30.0,8.0L60.0,1.0""#), "{s}");
        assert!(sparkline(&[1.0]).is_empty());
    }
}
