//! The Pareto plot of a sweep's page: collision rate against average
//! jerk, each weight's IQM point with its CI whiskers on both axes (grey
//! where dominated) and its `w_j`, each seed's front, the median
//! attainment surface with its 25–75% band, and each run's point. The
//! view is where the trade-off lies; what falls beyond it is drawn on its
//! edge and said to be.

use super::chart::{Axis, Chart, Mark};
use super::{anchor, colour_of, weight, GREY, IQM, MAX_DOTS, MAX_SEED_LINES};
use crate::analysis::aggregate::{Group, Report, OBJECTIVES};
use crate::output::plot::staircase;
use crate::query::runs::SweepData;

/// Weights whose IQM points get a `w_j` label on the Pareto plot (our
/// choice): past it labels would cover the points; tooltips name them.
const MAX_LABELS: usize = 24;

/// The Pareto plot of collision rate against average jerk.
pub(super) fn plot(report: &Report, data: &SweepData, seeds: &[u64]) -> String {
    let metric = |name| sim_core::metric(name).map(|m| m.axis_label()).unwrap_or_default();
    let [xm, ym] = OBJECTIVES;
    let iqm = Group::objectives;
    if !data.runs.iter().any(|r| r.run.metrics.is_some()) {
        return r#"<p class="empty">The plot appears once a run has finished.</p>"#.to_owned();
    }
    // The view: the IQM points and the seeds' fronts, where the trade-off
    // lies. A weak weight's runs and its CI (w_j = 0's jerk) would stretch
    // it until the front were a corner: those are cut at its edges instead.
    let (mut xs, mut ys) = (vec![], vec![]);
    let fronts = report.seed_fronts.iter().flat_map(|f| f.front.iter().map(|p| (p.x, p.y)));
    for (x, y) in report.groups.iter().filter_map(iqm).map(|(x, y)| (x.iqm, y.iqm)).chain(fronts) {
        xs.push(x);
        ys.push(y);
    }
    if xs.is_empty() {
        // Runs finished, none succeeded yet at every weight's IQM: all of them.
        for m in data.runs.iter().filter_map(|r| r.run.metrics.as_ref()) {
            xs.push(m.collision_rate);
            ys.push(m.avg_jerk);
        }
    }
    let mut c = Chart::new(
        640.0,
        420.0,
        Axis::linear(&metric(xm), xs.iter().copied(), &[0.0]),
        Axis::linear(&metric(ym), ys.iter().copied(), &[]),
    );
    // Staircases close at the frame's right and top edges.
    let (xe, ye) = c.top_right();
    let surface = |name: &str| report.attainment.iter().find(|s| s.name == name).map(|s| s.points.as_slice());
    if let (Some(q25), Some(q75)) = (surface("q25"), surface("q75")) {
        let mut band = staircase(q25, xe, ye);
        band.extend(staircase(q75, xe, ye).into_iter().rev());
        c.area(&band, "band", GREY);
    }
    let dots = data.runs.len() <= MAX_DOTS;
    for f in report.seed_fronts.iter().filter(|_| report.seed_fronts.len() <= MAX_SEED_LINES) {
        let pts: Vec<_> = f.front.iter().map(|p| crate::analysis::pareto::Point { x: p.x, y: p.y }).collect();
        c.line(&staircase(&pts, xe, ye), "front", colour_of(seeds, f.seed));
    }
    if let Some(median) = surface("median") {
        c.line(&staircase(median, xe, ye), "median", "#5f6368");
    }
    let mut beyond = 0;
    for r in data.runs.iter().filter(|_| dots) {
        if let Some(m) = &r.run.metrics {
            let at = (m.collision_rate, m.avg_jerk);
            let shown = c.shows(at);
            beyond += usize::from(!shown);
            let title = format!(
                "run {} · w_j {} · seed {}\ncollision rate {:.4} · avg jerk {:.3} m/s³{}",
                r.job_id,
                r.run.w_j,
                r.run.seed,
                m.collision_rate,
                m.avg_jerk,
                if shown { "" } else { "\nbeyond the view: drawn on its edge" }
            );
            let mark = Mark { title, href: Some(format!("/runs/{}", r.job_id)) };
            let class = if shown { "seed-dot" } else { "seed-dot beyond" };
            c.dot(c.onto_frame(at), 3.0, class, colour_of(seeds, r.run.seed), &mark);
        }
    }
    for g in &report.groups {
        let Some((x, y)) = iqm(g) else { continue };
        let colour = if g.on_front { IQM } else { GREY };
        c.whisker((x.iqm_ci.lo, y.iqm), (x.iqm_ci.hi, y.iqm), "whisker", colour);
        c.whisker((x.iqm, y.iqm_ci.lo), (x.iqm, y.iqm_ci.hi), "whisker", colour);
        if report.groups.len() <= MAX_LABELS {
            c.label((x.iqm, y.iqm), &format!("w_j={}", weight(g.w_j)), "wj-label");
        }
        let title = format!(
            "w_j {} · IQM of {} seeds{}\ncollision rate {:.4} [{:.4}, {:.4}]\navg jerk {:.3} [{:.3}, {:.3}] m/s³",
            g.w_j,
            g.succeeded,
            if g.on_front { " · on the front" } else { " · dominated" },
            x.iqm,
            x.iqm_ci.lo,
            x.iqm_ci.hi,
            y.iqm,
            y.iqm_ci.lo,
            y.iqm_ci.hi
        );
        let mark = Mark { title, href: Some(format!("#wj-{}", anchor(g.w_j))) };
        c.dot((x.iqm, y.iqm), 6.0, if g.on_front { "iqm" } else { "iqm dominated" }, colour, &mark);
    }
    let key = r##"<p class="key"><span class="k iqm"></span> IQM per w<sub>j</sub>, 95% CI whiskers (grey: dominated) · <span class="k dot"></span> a run · thin lines: each seed's front · <span class="k median"></span> median attainment surface · <span class="k band"></span> 25–75% band</p>"##;
    let mut left_out = vec![];
    if beyond > 0 {
        let runs = if beyond == 1 { "1 run lies" } else { &format!("{beyond} runs lie") };
        left_out.push(format!("{runs} beyond the view, drawn faint on its edge; whiskers cut by it end in arrows"));
    }
    if let Some(note) = crate::output::report::partial_seeds_note(report) {
        left_out.push(note);
    }
    if !dots {
        left_out.push(format!("{} runs: their own points are left out past {MAX_DOTS}", data.runs.len()));
    }
    if report.seed_fronts.len() > MAX_SEED_LINES {
        left_out
            .push(format!("{} seeds: their own fronts are left out past {MAX_SEED_LINES}", report.seed_fronts.len()));
    }
    let note =
        if left_out.is_empty() { String::new() } else { format!(r#"<p class="note">{}</p>"#, left_out.join("; ")) };
    format!("{}{key}{note}", c.finish("Pareto plot: collision rate against average jerk"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::aggregate::{Run, RunState};
    use crate::analysis::bootstrap::Bootstrap;
    use crate::model::ids::{JobId, SweepId};
    use crate::query::runs::RunData;

    fn data(runs: &[(f64, u64, f64, f64)]) -> SweepData {
        let runs = runs
            .iter()
            .enumerate()
            .map(|(i, &(w_j, seed, x, y))| RunData {
                job_id: JobId(format!("r{i}")),
                run: Run {
                    w_j,
                    seed,
                    state: RunState::Succeeded,
                    metrics: Some(sim_core::RunMetrics { collision_rate: x, avg_jerk: y, ..Default::default() }),
                },
                records: vec![],
                traces: vec![],
                info: Default::default(),
                note: String::new(),
            })
            .collect();
        let grid = vec![0.0, 0.01];
        SweepData {
            id: SweepId("s".into()),
            name: "n".into(),
            grid,
            runs,
            adaptive: None,
            settings: Default::default(),
        }
    }

    #[test]
    fn a_weak_weights_runs_and_ci_are_cut_at_the_view_and_every_iqm_point_is_labelled() {
        // w_j = 0: one seed's jerk 70, far above every other point, and
        // dominated by that seed's run at w_j 0.01.
        let d = data(&[
            (0.0, 1, 0.10, 6.0),
            (0.0, 2, 0.30, 70.0),
            (0.0, 3, 0.14, 5.0),
            (0.01, 1, 0.20, 2.0),
            (0.01, 2, 0.22, 2.5),
            (0.01, 3, 0.24, 3.0),
        ]);
        let (report, _) = d.report(Bootstrap { reps: 300, level: 0.95, seed: 1 });
        let svg = plot(&report, &d, &[1, 2, 3]);
        assert!(svg.contains(">w_j=0</text>") && svg.contains(">w_j=0.01</text>"), "{svg}");
        // The y axis ends near the IQM points and fronts (w_j 0's IQM of 6,
        // 70 and 5 is 27), not at 70.
        let ticks: Vec<f64> =
            svg.split(r#"text-anchor="end">"#).skip(1).filter_map(|t| t.split('<').next()?.parse().ok()).collect();
        assert!(ticks.last().is_some_and(|&t| t < 40.0), "{ticks:?}");
        assert_eq!(svg.matches("seed-dot beyond").count(), 1, "the run at 70 is on the edge: {svg}");
        assert!(svg.contains("beyond the view: drawn on its edge") && svg.contains("1 run lies beyond the view"));
        assert!(svg.contains(r#"class="cut""#), "w_j = 0's jerk CI reaches 70: cut, with an arrow");
    }
}
