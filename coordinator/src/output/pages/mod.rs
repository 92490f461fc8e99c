//! The dashboard's HTML pages, rendered on the server from domain types so
//! that they read without JavaScript: the sweeps, one sweep (run table,
//! metric panels, Pareto plot, hypervolume), one run, the workers and the
//! event log. Every text a user or worker supplied (sweep names, hosts,
//! failure reasons) goes through [`esc`]. Styles and the one script are
//! files served from the binary (`/static/...`), never inline, so a strict
//! Content-Security-Policy holds. `web` serves them.

pub mod chart;
pub mod curves;
mod groups;
mod pareto;
mod run;
pub mod runs;
mod standing;
mod sweep;

pub use run::{events, run, workers, RunPage, WorkerRow};
pub use sweep::{confirm_cancel, figures, seeds, sweep, sweeps, Figures, Shown, Table};

/// What every page shares: where it sits, and the CSRF token its forms
/// carry.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    /// The token a POST form must send back.
    pub csrf: String,
    /// Whether a login is needed (so a log-out button makes sense).
    pub login: bool,
}

/// `text` safe in HTML text and in quoted attributes.
pub fn esc(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// Seed colours, the same in every figure and table of a sweep: the
/// Okabe–Ito palette (distinguishable with colour-blindness) and four more.
const SEED_COLOURS: [&str; 12] = [
    "#0072b2", "#e69f00", "#009e73", "#cc79a7", "#56b4e9", "#d55e00", "#f0e442", "#000000", "#8c564b", "#7f7f7f",
    "#bcbd22", "#17becf",
];

/// The colour of the `i`-th seed of a sweep (in sorted order).
pub fn seed_colour(i: usize) -> &'static str {
    SEED_COLOURS[i % SEED_COLOURS.len()]
}

/// A whole page: `title`, the nav, then `main`. `live` asks the script to
/// refresh `<main>` while runs are open.
pub fn page(frame: &Frame, title: &str, main: &str, live: bool) -> String {
    let logout = if frame.login {
        format!(
            r#"<form method="post" action="/logout" class="logout"><input type="hidden" name="csrf" value="{}"><button>Log out</button></form>"#,
            esc(&frame.csrf)
        )
    } else {
        String::new()
    };
    format!(
        r#"<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title} · mergesweep</title><link rel="icon" href="/static/favicon.svg" type="image/svg+xml"><link rel="stylesheet" href="/static/style.css"><script src="/static/live.js" defer></script></head>
<body><header><a class="brand" href="/">mergesweep</a><nav><a href="/">Sweeps</a><a href="/workers">Workers</a><a href="/events">Events</a></nav>{logout}</header>
<main data-live="{live}" data-csrf="{csrf}">{main}</main></body></html>
"#,
        title = esc(title),
        live = u8::from(live),
        csrf = esc(&frame.csrf),
    )
}

/// The login page; `failed` after a wrong token.
/// The login page, with `error` (plain text) above the form if given.
pub fn login(error: Option<&str>) -> String {
    let note = error.map(|e| format!(r#"<p class="error">{}</p>"#, esc(e))).unwrap_or_default();
    let main = format!(
        r#"<h1>Log in</h1>{note}<form method="post" action="/login" class="login">
<label for="token">Token (the contents of the coordinator's <code>--token-file</code>)</label>
<input id="token" name="token" type="password" autocomplete="current-password" required autofocus>
<button>Log in</button></form>"#
    );
    page(&Frame::default(), "Log in", &main, false)
}

/// A number in a table cell: `—` when absent or not finite.
fn num(v: Option<f64>, decimals: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v:.decimals$}"),
        _ => "—".to_owned(),
    }
}

/// The grey of dominated IQM points and of the attainment band.
const GREY: &str = "#9aa0a6";
/// The IQM's colour: near-black, so that it is no seed's.
const IQM: &str = "#202124";
/// Most runs whose points the figures draw one by one (our choice): past
/// it, a dot per run is unreadable and each costs bytes (0.2 KB a dot,
/// in twelve figures), so a 100,000-run sweep's page would be megabytes.
/// The IQM points, CIs and surfaces stay.
pub const MAX_DOTS: usize = 2_000;
/// Most seeds whose own fronts the Pareto plot draws (our choice), and
/// the legend names; and most seeds' curves in a training-curve panel.
pub const MAX_SEED_LINES: usize = 60;

/// The colour of `seed` among `seeds`.
fn colour_of(seeds: &[u64], seed: u64) -> &'static str {
    seed_colour(seeds.iter().position(|&s| s == seed).unwrap_or(0))
}

/// A weight as an element id's part (`wj-0_0025`).
fn anchor(w: f64) -> String {
    weight(w).replace(['.', '-', '+'], "_")
}

/// A `<select>`'s `<option>`, selected when `on`.
fn option(value: &str, label: &str, on: bool) -> String {
    format!(r#"<option value="{}"{}>{}</option>"#, esc(value), if on { " selected" } else { "" }, esc(label))
}

/// Hidden form inputs for query-string `parts` (`name=value`, each value
/// as the form should send it): a form that changes one part of a view
/// keeps the rest.
fn hidden_inputs<'a>(parts: impl IntoIterator<Item = (&'a str, String)>) -> String {
    parts.into_iter().map(|(k, v)| format!(r#"<input type="hidden" name="{}" value="{}">"#, esc(k), esc(&v))).collect()
}

/// `w_j` as the sweep file wrote it (shortest round-trip form).
fn weight(w: f64) -> String {
    format!("{w}")
}

/// `step / total` as a `<progress>` bar with its percent.
fn progress(step: u64, total: u64) -> String {
    let pct = if total == 0 { 0.0 } else { 100.0 * step as f64 / total as f64 };
    format!(r#"<progress max="{total}" value="{step}"></progress> <span class="pct">{pct:.0}%</span>"#)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escaping_leaves_no_markup_and_no_way_out_of_an_attribute() {
        assert_eq!(
            esc(r#"<script>alert("x&'y")</script>"#),
            "&lt;script&gt;alert(&quot;x&amp;&#39;y&quot;)&lt;/script&gt;"
        );
        let p = page(&Frame { csrf: "\"><x".into(), login: true }, "<b>", "", false);
        assert!(p.contains("<title>&lt;b&gt; · mergesweep</title>") && !p.contains("\"><x"), "{p}");
    }

    #[test]
    fn cells_and_progress_by_hand() {
        assert_eq!(num(Some(0.123456), 3), "0.123");
        assert_eq!(num(Some(f64::NAN), 3), "—");
        assert_eq!(num(None, 1), "—");
        assert_eq!(weight(0.00075), "0.00075");
        assert!(progress(250, 1000).contains("25%"));
        assert!(progress(0, 0).contains("0%"));
    }
}
