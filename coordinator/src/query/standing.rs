//! Where an adaptive sweep stands: the rule of
//! [`crate::analysis::adaptive`] applied to its stored runs. The scheduler
//! grows a sweep by it after every finish, and a store no coordinator
//! serves (`status --data`) shows the same note from it, as both read the
//! same stored results.

use crate::analysis::adaptive::outlook::{outlook_by_weight, Outlook, WeightOutlook};
use crate::analysis::adaptive::{self, Added, Plan};
use crate::analysis::bootstrap::Bootstrap;

use crate::error::CoordError;
use crate::model::jobs::{Job, JobState};
use crate::model::sweep_file::Sweep;
use crate::query::runs::{self, Detail};
use crate::store::Store;

/// The note of a sweep that a cancelled run holds back.
pub const PAUSED: &str = "adaptive, paused: a run was cancelled; `coordinator retry` resumes it";

/// An adaptive sweep's standing.
pub struct Standing {
    /// The rule's decision; `None` while a cancelled run pauses the sweep.
    pub plan: Option<Plan>,
    /// What `status` says of it.
    pub note: String,
    /// The runs it may still add (none while paused).
    pub outlook: Outlook,
    /// Each open weight's.
    pub weights: Vec<WeightOutlook>,
}

/// Where `sweep` stands, `rows` giving its current runs' states; `None`
/// for a sweep without `[adaptive]`.
pub fn standing(store: &Store, sweep: &Sweep, rows: &[Job]) -> Result<Option<Standing>, CoordError> {
    let Some(cfg) = &sweep.file.adaptive else { return Ok(None) };
    let current: Vec<&Job> = {
        let ids: std::collections::HashSet<_> = sweep.current().map(|(id, _)| id).collect();
        rows.iter().filter(|j| ids.contains(&j.id)).collect()
    };
    if current.iter().any(|j| j.state == JobState::Cancelled) {
        let (note, outlook) = (PAUSED.to_owned(), Outlook::default());
        return Ok(Some(Standing { plan: None, note, outlook, weights: vec![] }));
    }
    // The runs as `pareto` reads them, so the rule decides from the very
    // inputs of the intervals it reports.
    let data = runs::collect(store, sweep, rows, Detail::Metrics)?;
    let weights: Vec<f64> = sweep.file.w_j.iter().chain(&sweep.refined).copied().collect();
    if sweep.file.grid.is_empty() {
        let given = sweep.file.w_j.len();
        let plan = adaptive::decide(cfg, given, &weights, &data.plain_runs(), Bootstrap::default());
        let (outlook, by_weight) = outlook_by_weight(&plan, cfg, given, 0);
        let note = plan.summary(cfg);
        return Ok(Some(Standing { plan: Some(plan), note, outlook, weights: by_weight }));
    }
    // With a [grid], each setting group grows as an adaptive sweep of its
    // own (front refinement is refused there, so the weights are the
    // file's): its targets per (group, w_j), its own max_runs.
    let mut plan = Plan { add: vec![], weights: weights.clone(), groups: vec![], done: true };
    let mut notes = Vec::with_capacity(data.group_count());
    let (mut more, mut by_weight) = (Outlook::default(), vec![]);
    for g in 0..data.group_count() {
        let runs = data.group(g).plain_runs();
        let p = adaptive::decide(cfg, weights.len(), &weights, &runs, Bootstrap::default());
        notes.push(format!("group {}: {}", sweep.file.grid.label(g), p.summary(cfg)));
        let (o, w) = outlook_by_weight(&p, cfg, weights.len(), g as u32);
        more = more + o;
        by_weight.extend(w);
        plan.add.extend(p.add.into_iter().map(|a| Added { group: g as u32, ..a }));
        plan.groups.extend(p.groups);
        plan.done &= p.done;
    }
    let head = if plan.done { "adaptive, done, per setting group" } else { "adaptive, per setting group" };
    let note = format!("{head}: {}", notes.join(" | "));
    Ok(Some(Standing { plan: Some(plan), note, outlook: more, weights: by_weight }))
}
