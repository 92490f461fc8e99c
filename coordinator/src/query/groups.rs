//! A sweep's setting groups as the queries see them: each group's runs as
//! a sweep of their own, its report, and every group compared with the
//! first (the baseline, as the first weight is for `P(coll)`), or any two.

use serde::Serialize;

use crate::analysis::adaptive::Targets;
use crate::analysis::aggregate::Report;
use crate::analysis::bootstrap::Bootstrap;
use crate::analysis::compare::{self, Comparison};
use crate::model::grid::Setting;
use crate::query::runs::SweepData;

/// One setting group's report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GroupReport {
    /// Its index in the sweep's `[grid]`.
    pub group: usize,
    /// Its settings, by dotted path.
    #[serde(serialize_with = "as_map")]
    pub setting: Setting,
    /// Its settings as one line.
    pub label: String,
    /// The aggregate of its runs.
    pub report: Report,
    /// Where an adaptive sweep's targets stand for it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub adaptive: Option<Targets>,
}

fn as_map<S: serde::Serializer>(setting: &Setting, s: S) -> Result<S::Ok, S::Error> {
    s.collect_map(setting.iter().map(|(k, v)| (k, v)))
}

impl SweepData {
    /// How many setting groups (1 without a grid).
    pub fn group_count(&self) -> usize {
        self.settings.groups() as usize
    }

    /// Group `g`'s runs as a sweep of their own (the whole sweep when it
    /// has no grid).
    pub fn group(&self, g: usize) -> SweepData {
        if self.settings.is_empty() {
            return self.clone();
        }
        let runs = self.runs.iter().filter(|r| r.info.group as usize == g).cloned().collect();
        SweepData { runs, settings: Default::default(), ..self.clone() }
    }

    /// Every group's report, in group order.
    pub fn group_reports(&self, boot: Bootstrap) -> Vec<GroupReport> {
        (0..self.group_count())
            .map(|g| {
                let (report, adaptive) = self.group(g).report(boot);
                GroupReport {
                    group: g,
                    setting: self.settings.setting(g),
                    label: self.settings.label(g),
                    report,
                    adaptive,
                }
            })
            .collect()
    }

    /// Group `a` against group `b`, from their reports; `None` until both
    /// have a seed with a front.
    pub fn compare_groups(&self, reports: &[GroupReport], a: usize, b: usize, boot: &Bootstrap) -> Option<Comparison> {
        let (ra, rb) = (reports.get(a)?, reports.get(b)?);
        let (da, db) = (self.group(a).plain_runs(), self.group(b).plain_runs());
        compare::compare((a, &ra.label, &ra.report, &da), (b, &rb.label, &rb.report, &db), boot)
    }

    /// Every group after the first against the first.
    pub fn comparisons(&self, reports: &[GroupReport], boot: &Bootstrap) -> Vec<Comparison> {
        (1..reports.len()).filter_map(|g| self.compare_groups(reports, g, 0, boot)).collect()
    }
}
