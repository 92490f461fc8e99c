//! Sweep files (TOML): a `w_j` list times seeds, budgets, optional
//! `[ddpg]` / `[env]` overrides and an optional `[grid]` of other settings
//! crossed with them ([`crate::model::grid`]). The whole file is validated before anything
//! is stored; every error names the field.
//!
//! Resubmission is idempotent: the sweep id is a hash of the canonical
//! (parsed and re-serialised) sweep, so the same content gives the same id
//! and the coordinator answers with the stored sweep instead of a copy.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::analysis::adaptive::Adaptive;
use worker::{DdpgConfig, JobSpec};

use crate::model::grid::Grid;
use crate::model::ids::run_key;
use crate::model::ids::{hex, JobId, RunKey, SweepId};
use crate::model::quoted;

/// Why a sweep file was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SweepError {
    /// Not valid TOML, or an unknown or mistyped key (the message names it).
    #[error("sweep file: {0}")]
    Parse(String),
    /// A value is out of range.
    #[error("sweep file: `{field}`: {reason}")]
    Invalid {
        /// The field.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

/// `seeds = [1, 2, 3]` or `seeds = 3` (meaning 1, 2, 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Seeds {
    /// Explicit seeds.
    List(Vec<u64>),
    /// Seeds 1 to n.
    Count(u64),
}

/// A sweep file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    /// A human name.
    pub name: String,
    /// The jerk weights.
    pub w_j: Vec<f64>,
    /// The seeds of every `w_j`; absent in an adaptive sweep, which draws
    /// seeds 1, 2, ... itself.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seeds: Option<Seeds>,
    /// Training steps per job.
    pub train_steps: u64,
    /// Test steps per job.
    pub test_steps: u64,
    /// Training steps between checkpoints.
    pub checkpoint_every: u64,
    /// Failed attempts after which a job is given up.
    #[serde(default = "default_max_attempts")]
    pub max_attempts: u32,
    /// DDPG overrides.
    #[serde(default)]
    pub ddpg: DdpgConfig,
    /// Env overrides.
    #[serde(default)]
    pub env: sim_core::EnvConfig,
    /// Adaptive seeds and front refinement ([`crate::analysis::adaptive`]).
    /// Absent, it leaves the canonical form, and so the ids, of files
    /// without it as they were.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adaptive: Option<Adaptive>,
    /// Settings crossed with `w_j` and seeds, one setting group per
    /// combination. Absent, it leaves the canonical form as it was.
    #[serde(default, skip_serializing_if = "Grid::is_empty")]
    pub grid: Grid,
}

fn default_max_attempts() -> u32 {
    3
}

/// A validated sweep: its id and its jobs in grid order (`w_j` major).
/// As stored, it may have been revised (a file submitted again under its
/// name; see the `revision` module): then `file`
/// is its current revision's, and `jobs` every run it has held.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sweep {
    /// The content hash of its first revision's file, which every later
    /// revision keeps.
    pub id: SweepId,
    /// The file, canonical: the current revision's.
    pub file: SweepFile,
    /// One spec per run, in the order runs were added (grid order for the
    /// first revision): run `i` is [`Sweep::run_id`]`(i)`. A revision
    /// appends and never removes.
    pub jobs: Vec<JobSpec>,
    /// Weights front refinement added, in the order it added them (after
    /// the file's `w_j`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub refined: Vec<f64>,
    /// Each run's content key, as `jobs`. Empty in sweeps stored before
    /// runs had keys, whose runs are all of result version 1.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub keys: Vec<RunKey>,
    /// The current revision's runs, as indices into `jobs` in its grid
    /// order; `None` while the sweep has one revision (all of `jobs`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub members: Option<Vec<u32>>,
    /// The content ids of the revisions after the first, oldest first:
    /// each names this sweep too.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub revisions: Vec<SweepId>,
    /// Runs another sweep stored first, by index into `jobs`: when run `i`
    /// was added, a stored run had its key, so `i` is that run, trained
    /// once and shown in both sweeps, and `JobId::of(id, i)` is never made.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub shared: BTreeMap<u32, JobId>,
    /// Whether its runs' ids are their keys (every sweep stored since runs
    /// were shared), not `<sweep>-<index>` (sweeps stored before, whose
    /// runs keep their ids).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub content_ids: bool,
    /// Each run's setting group (an index of [`SweepFile::grid`]), as
    /// `jobs`; empty in a sweep without a grid, where every run is of
    /// group 0.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub groups: Vec<u32>,
}

/// The most bytes of sweep file read: real files are well under a KiB.
pub const MAX_FILE_BYTES: usize = 1 << 20;
/// The most runs (setting groups x `w_j` values x seeds) in one sweep.
pub const MAX_RUNS: usize = 100_000;
/// The longest sweep name, in bytes.
pub const MAX_NAME_BYTES: usize = 200;

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> SweepError {
    SweepError::Invalid { field: field.into(), reason: reason.into() }
}

impl SweepFile {
    /// Parses TOML; unknown keys are errors, and so is a file over
    /// [`MAX_FILE_BYTES`].
    pub fn parse(text: &str) -> Result<Self, SweepError> {
        if text.len() > MAX_FILE_BYTES {
            return Err(SweepError::Parse(format!("the file is {} bytes; the limit is {MAX_FILE_BYTES}", text.len())));
        }
        let file: Self = toml::from_str(text).map_err(|e| SweepError::Parse(quoted::toml_error(&e, text)))?;
        // The grid owns `w_j`: a weight in `[env.reward]` would be
        // overwritten by it, run by run, so it is refused rather than
        // silently dropped. Only a file that parsed gets this far.
        let table: toml::Table = toml::from_str(text).map_err(|e| SweepError::Parse(quoted::toml_error(&e, text)))?;
        let in_env = table.get("env").and_then(|e| e.get("reward")).and_then(|r| r.get("w_j"));
        for key in file.grid.keys() {
            let set = key.rsplit_once('.').and_then(|(parent, last)| {
                let mut t = Some(&table);
                for part in parent.split('.') {
                    t = t.and_then(|t| t.get(part)).and_then(toml::Value::as_table);
                }
                t.and_then(|t| t.get(last))
            });
            if set.is_some() {
                return Err(invalid(
                    format!("grid.\"{key}\""),
                    format!("`{key}` is also set in its own table: a gridded key takes its values from [grid] alone"),
                ));
            }
        }
        if let Some(w) = in_env {
            return Err(invalid(
                "env.reward.w_j",
                format!(
                    "{} is set, but the top-level `w_j` list gives every run its weight: remove it",
                    quoted::brief(&w.to_string())
                ),
            ));
        }
        Ok(file)
    }

    /// How many seeds, without listing them: an adaptive sweep's first
    /// round has `min_seeds`.
    fn seed_count(&self) -> u64 {
        match (&self.seeds, &self.adaptive) {
            (Some(Seeds::List(v)), _) => v.len() as u64,
            (Some(Seeds::Count(n)), _) => *n,
            (None, Some(a)) => a.min_seeds.into(),
            (None, None) => 0,
        }
    }

    /// The seeds of the first round as a list.
    pub fn seed_list(&self) -> Vec<u64> {
        match (&self.seeds, &self.adaptive) {
            (Some(Seeds::List(v)), _) => v.clone(),
            (Some(Seeds::Count(n)), _) => (1..=*n).collect(),
            (None, Some(a)) => (1..=u64::from(a.min_seeds)).collect(),
            (None, None) => vec![],
        }
    }

    /// The spec of run `(w_j, seed)` of this file, without its grid's
    /// settings (a sweep's runs are [`Sweep::jobs`]).
    pub fn spec(&self, w_j: f64, seed: u64) -> JobSpec {
        JobSpec {
            w_j,
            seed,
            train_steps: self.train_steps,
            test_steps: self.test_steps,
            checkpoint_every: self.checkpoint_every,
            ddpg: self.ddpg.clone(),
            env: self.env.clone(),
        }
    }

    /// Each setting group's `[ddpg]` and `[env]` (the file's own, once,
    /// without a grid), for the runs an adaptive sweep adds later.
    pub fn group_configs(&self) -> Result<Vec<(DdpgConfig, sim_core::EnvConfig)>, SweepError> {
        self.grid.configs(&self.ddpg, &self.env).map_err(|e| invalid(e.field, e.reason))
    }

    /// `seeds` is for fixed grids, `[adaptive]` draws its own.
    fn check_seeds(&self) -> Result<(), SweepError> {
        match (&self.seeds, &self.adaptive) {
            (Some(_), Some(_)) => Err(invalid(
                "seeds",
                "an adaptive sweep draws seeds 1, 2, ... itself (adaptive.min_seeds of them first): remove `seeds`",
            )),
            (None, None) => Err(invalid("seeds", "missing: a list of seeds, or a count n meaning 1..n")),
            (_, Some(a)) => {
                a.validate(self.w_j.len(), MAX_RUNS).map_err(|e| invalid(format!("adaptive.{}", e.field), e.reason))
            }
            (Some(_), None) => Ok(()),
        }
    }

    /// Validates everything and expands the grid. Sizes are checked
    /// before anything is allocated for them.
    pub fn into_sweep(self) -> Result<Sweep, SweepError> {
        if self.name.trim().is_empty() {
            return Err(invalid("name", "must not be empty"));
        }
        if self.name.len() > MAX_NAME_BYTES {
            return Err(invalid("name", format!("is {} bytes; the limit is {MAX_NAME_BYTES}", self.name.len())));
        }
        if self.name.chars().any(char::is_control) {
            return Err(invalid("name", "must be printable (no control characters)"));
        }
        if let Some(c) = self.name.chars().find(|&c| is_bidi_control(c)) {
            let reason =
                format!("must not hold U+{:04X}, a bidirectional control that reorders how it reads", c as u32);
            return Err(invalid("name", reason));
        }
        for (i, w) in self.w_j.iter().enumerate() {
            if !(w.is_finite() && *w >= 0.0) {
                return Err(invalid(format!("w_j[{i}]"), format!("{w} is not a finite number >= 0")));
            }
        }
        self.check_seeds()?;
        let groups = self.grid.groups();
        if let (false, Some(a)) = (self.grid.is_empty(), &self.adaptive) {
            // Each setting group grows as an adaptive sweep of its own.
            if a.refine_front > 0 {
                let reason = "front refinement cannot refine each setting group's front yet: set it to 0 with a [grid]";
                return Err(invalid("adaptive.refine_front", reason));
            }
            let most = (a.max_runs as u64).saturating_mul(groups);
            if most > MAX_RUNS as u64 {
                let reason = format!(
                    "{} (per setting group) x {groups} groups is {most} runs; the limit is {MAX_RUNS}",
                    a.max_runs
                );
                return Err(invalid("adaptive.max_runs", reason));
            }
        }
        let runs = (self.w_j.len() as u64).saturating_mul(self.seed_count()).saturating_mul(groups);
        if runs > MAX_RUNS as u64 {
            let of_grid = if self.grid.is_empty() { String::new() } else { format!(" x {groups} setting groups") };
            let reason = format!(
                "{} w_j values x {} seeds{of_grid} is {runs} runs; the limit is {MAX_RUNS}",
                self.w_j.len(),
                self.seed_count()
            );
            return Err(invalid(if self.grid.is_empty() { "w_j/seeds" } else { "w_j/seeds/grid" }, reason));
        }
        let seeds = self.seed_list();
        if self.w_j.is_empty() || seeds.is_empty() {
            return Err(invalid(if self.w_j.is_empty() { "w_j" } else { "seeds" }, "the grid is empty"));
        }
        for (field, v) in [
            ("train_steps", self.train_steps),
            ("test_steps", self.test_steps),
            ("checkpoint_every", self.checkpoint_every),
        ] {
            if v == 0 {
                return Err(invalid(field, "must be at least 1"));
            }
        }
        if self.max_attempts == 0 {
            return Err(invalid("max_attempts", "must be at least 1"));
        }
        let grid_error = |e: crate::model::grid::GridError| invalid(e.field, e.reason);
        self.grid.check_keys(&self.ddpg, &self.env).map_err(grid_error)?;
        let configs = self.grid.configs(&self.ddpg, &self.env).map_err(grid_error)?;
        let in_group =
            |g: usize| if self.grid.is_empty() { String::new() } else { format!(" (group {})", self.grid.label(g)) };
        // A spec's validity depends on its w_j, not its seed: one check per
        // group and w_j.
        for (g, (ddpg, env)) in configs.iter().enumerate() {
            for &w_j in &self.w_j {
                let spec = JobSpec { ddpg: ddpg.clone(), env: env.clone(), ..self.spec(w_j, seeds[0]) };
                spec.validate().map_err(|e| match e {
                    worker::SpecError::Invalid { field, value, reason } => {
                        invalid(field, format!("{value}: {reason}{}", in_group(g)))
                    }
                    worker::SpecError::Env(e) => {
                        invalid(format!("env.{}", e.field), format!("{}: {}{}", e.value, e.reason, in_group(g)))
                    }
                })?;
            }
        }
        let mut seen = std::collections::HashSet::with_capacity(self.w_j.len() * seeds.len());
        for &w_j in &self.w_j {
            for &seed in &seeds {
                // `+ 0.0` makes -0 and 0 one weight, as `==` has it.
                if !seen.insert(((w_j + 0.0).to_bits(), seed)) {
                    return Err(invalid("w_j/seeds", format!("duplicate pair (w_j {w_j}, seed {seed})")));
                }
            }
        }
        let mut jobs = Vec::with_capacity(runs as usize);
        let mut group_of = Vec::with_capacity(if self.grid.is_empty() { 0 } else { runs as usize });
        for (g, (ddpg, env)) in configs.iter().enumerate() {
            for &w_j in &self.w_j {
                for &seed in &seeds {
                    jobs.push(JobSpec { ddpg: ddpg.clone(), env: env.clone(), ..self.spec(w_j, seed) });
                    if !self.grid.is_empty() {
                        group_of.push(g as u32);
                    }
                }
            }
        }
        let canonical = serde_json::to_vec(&self).map_err(|e| SweepError::Parse(e.to_string()))?;
        let hash = Sha256::digest(&canonical);
        let id = SweepId(hex(&hash[..6]));
        let keys: Vec<RunKey> = jobs.iter().map(|j| run_key(j, worker::RESULT_VERSION)).collect();
        if !self.grid.is_empty() {
            let per_group = self.w_j.len() * seeds.len();
            let mut first: std::collections::HashMap<&RunKey, usize> = std::collections::HashMap::new();
            for (i, k) in keys.iter().enumerate() {
                if let Some(&j) = first.get(k) {
                    let reason = format!(
                        "groups `{}` and `{}` make the same runs (a setting that does nothing here, such as a TD3 \
                         key under DDPG): grid it where it counts",
                        self.grid.label(j / per_group),
                        self.grid.label(i / per_group)
                    );
                    return Err(invalid("grid", reason));
                }
                first.insert(k, i);
            }
        }
        Ok(Sweep {
            groups: group_of,
            id,
            file: self,
            jobs,
            refined: vec![],
            keys,
            members: None,
            revisions: vec![],
            shared: BTreeMap::new(),
            content_ids: true,
        })
    }
}

/// Whether `c` is a bidirectional control (Unicode's `Bidi_Control`): it
/// can make a name shown in a table or page read other than it is.
pub(crate) fn is_bidi_control(c: char) -> bool {
    matches!(c, '\u{061C}' | '\u{200E}' | '\u{200F}' | '\u{202A}'..='\u{202E}' | '\u{2066}'..='\u{2069}')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_presets_in_examples_are_valid_sweeps() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples");
        let load = |name: &str| {
            let text = std::fs::read_to_string(dir.join(name)).unwrap();
            SweepFile::parse(&text).and_then(SweepFile::into_sweep).unwrap()
        };
        let quick = load("quick.toml");
        assert_eq!(quick.file.w_j, vec![0.0, 0.00075, 0.015]);
        assert_eq!(quick.jobs.len(), 9);
        let paper = load("paper.toml");
        // Spec section 9's default grid, 10 seeds, 1.5M + 1.5M steps.
        let grid = [0.0, 0.00025, 0.0005, 0.00075, 0.001, 0.0025, 0.005, 0.0075, 0.01, 0.015];
        assert_eq!(paper.file.w_j, grid);
        assert_eq!(paper.jobs.len(), 100);
        assert!(paper.jobs.iter().all(|j| j.train_steps == 1_500_000 && j.test_steps == 1_500_000));
        assert_eq!(load("ci.toml").jobs.len(), 4);
        let td3 = load("td3-vs-ddpg.toml");
        assert_eq!((td3.jobs.len(), td3.file.grid.groups()), (18, 2));
        assert!(td3.jobs[9..].iter().all(|j| j.ddpg.algorithm == worker::Algorithm::Td3 && j.train_steps == 1_500_000));
    }

    const OK: &str = r#"
name = "t"
w_j = [0.0, 0.00075]
seeds = 2
train_steps = 1000
test_steps = 500
checkpoint_every = 250
"#;

    fn err(text: &str) -> String {
        SweepFile::parse(text).and_then(SweepFile::into_sweep).unwrap_err().to_string()
    }

    #[test]
    fn grid_and_stable_ids() {
        let s = SweepFile::parse(OK).unwrap().into_sweep().unwrap();
        assert_eq!(s.jobs.len(), 4);
        assert_eq!((s.jobs[1].w_j, s.jobs[1].seed, s.jobs[2].w_j), (0.0, 2, 0.00075));
        assert_eq!(s.file.max_attempts, 3);
        let again = SweepFile::parse(&format!("# a comment\n{OK}")).unwrap().into_sweep().unwrap();
        assert_eq!(again.id, s.id, "same content, same id");
        let other = SweepFile::parse(&OK.replace("seeds = 2", "seeds = [1, 2, 3]")).unwrap().into_sweep().unwrap();
        assert_ne!(other.id, s.id);
    }

    #[test]
    fn every_error_names_its_field() {
        assert!(err(&format!("{OK}\nbogus = 1")).contains("bogus"));
        assert!(err(&OK.replace("[0.0, 0.00075]", "[0.0, -0.1]")).contains("w_j[1]"));
        assert!(err(&OK.replace("[0.0, 0.00075]", "[0.0, nan]")).contains("w_j[1]"));
        assert!(err(&OK.replace("[0.0, 0.00075]", "[0.0, 0.0]")).contains("duplicate"));
        assert!(err(&OK.replace("train_steps = 1000", "train_steps = 0")).contains("train_steps"));
        assert!(err(&OK.replace("[0.0, 0.00075]", "[]")).contains("empty"));
        assert!(err(&format!("{OK}\n[ddpg]\ntau = 5.0")).contains("ddpg.tau"));
        assert!(err(&format!("{OK}\n[env]\ndt = -1.0")).contains("env.dt"));
        assert!(err(&format!("{OK}\n[ddpg]\ntaux = 5.0")).contains("taux"));
        let e = err(&format!("{OK}\n[env.reward]\nw_j = 0.5"));
        assert!(e.contains("`env.reward.w_j`") && e.contains("0.5") && e.contains("top-level"), "{e}");
        assert!(err(&format!("{OK}\nenv = {{ reward = {{ w_j = 0.1 }} }}")).contains("env.reward.w_j"));
        // Other reward weights are the file's to set.
        assert!(SweepFile::parse(&format!("{OK}\n[env.reward]\nw_m = 2.0")).is_ok());
    }

    const ADAPTIVE: &str = r#"
name = "a"
w_j = [0.0, 0.00075]
train_steps = 1000
test_steps = 500
checkpoint_every = 250

[adaptive]
min_seeds = 3
max_seeds = 20
ci_width = { collision_rate = 0.01, avg_jerk = 0.5 }
refine_front = 4
max_runs = 200
"#;

    #[test]
    fn an_adaptive_sweep_starts_at_min_seeds_and_leaves_other_ids_as_they_were() {
        let s = SweepFile::parse(ADAPTIVE).unwrap().into_sweep().unwrap();
        let pairs: Vec<(f64, u64)> = s.jobs.iter().map(|j| (j.w_j, j.seed)).collect();
        assert_eq!(pairs, [(0.0, 1), (0.0, 2), (0.0, 3), (0.00075, 1), (0.00075, 2), (0.00075, 3)]);
        let a = s.file.adaptive.as_ref().unwrap();
        assert_eq!((a.max_seeds, a.refine_front, a.max_runs, a.ci_width["avg_jerk"]), (20, 4, 200, 0.5));
        // The canonical form of a file without `[adaptive]` is that of the
        // releases before it: examples/ci.toml keeps the README's id.
        let ci = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/ci.toml")).unwrap();
        assert_eq!(SweepFile::parse(&ci).unwrap().into_sweep().unwrap().id.0, "5beb16f83e32");
    }

    #[test]
    fn bad_adaptive_tables_are_refused_naming_the_field() {
        let e = err(&ADAPTIVE.replace("train_steps", "seeds = 2\ntrain_steps"));
        assert!(e.contains("`seeds`") && e.contains("remove"), "{e}");
        assert!(err(&OK.replace("seeds = 2\n", "")).contains("`seeds`: missing"));
        for (from, to, field) in [
            ("collision_rate = 0.01", "collision_rate = -0.01", "adaptive.ci_width.collision_rate"),
            ("collision_rate = 0.01", "collision_rate = nan", "adaptive.ci_width.collision_rate"),
            ("collision_rate = 0.01", "collision_rat = 0.01", "adaptive.ci_width"),
            ("max_seeds = 20", "max_seeds = 2", "adaptive.max_seeds"),
            ("min_seeds = 3", "min_seeds = 1", "adaptive.min_seeds"),
            ("max_runs = 200", "max_runs = 5", "adaptive.max_runs"),
            ("refine_front = 4", "refine_front = 65", "adaptive.refine_front"),
            ("refine_front = 4", "refine_fronts = 4", "refine_fronts"),
        ] {
            let e = err(&ADAPTIVE.replace(from, to));
            assert!(e.contains(field), "{to}: {e}");
        }
        assert!(err(&ADAPTIVE.replace("collision_rat", "x")).contains("known: "));
    }

    #[test]
    fn sizes_past_the_limits_are_refused_before_they_are_allocated() {
        // Would be 8 GB of seeds if expanded.
        let e = err(&OK.replace("seeds = 2", "seeds = 1000000000"));
        assert!(e.contains("w_j/seeds") && e.contains("limit is 100000"), "{e}");
        let e = err(&OK.replace("name = \"t\"", &format!("name = \"{}\"", "x".repeat(MAX_NAME_BYTES + 1))));
        assert!(e.contains("`name`") && e.contains("limit is 200"), "{e}");
        assert!(err(&OK.replace("name = \"t\"", "name = \"a\\u0007b\"")).contains("printable"));
        for bidi in ["\\u202E", "\\u2066", "\\u200F"] {
            let e = err(&OK.replace("name = \"t\"", &format!("name = \"txt{bidi}exe\"")));
            assert!(e.contains("bidirectional control"), "{bidi}: {e}");
        }
        assert!(SweepFile::parse(&OK.replace("name = \"t\"", "name = \"café — β\"")).unwrap().into_sweep().is_ok());
        let e = err(&format!("{OK}\n[ddpg]\nhidden = [100000000, 100000000]"));
        assert!(e.contains("ddpg.hidden"), "{e}");
        assert!(err(&OK.replace("train_steps = 1000", "train_steps = 9223372036854775807")).contains("train_steps"));
        assert!(err(&OK.replace("[0.0, 0.00075]", "[0.0, 1e300]")).contains("w_j"));
        let big = format!("{OK}\n# {}", "x".repeat(MAX_FILE_BYTES));
        assert!(err(&big).contains("limit is 1048576"));
        assert!(err(&OK.replace("[0.0, 0.00075]", "[0.0, -0.0]")).contains("duplicate"));
        let most = OK.replace("seeds = 2", "seeds = 50000");
        assert_eq!(SweepFile::parse(&most).unwrap().into_sweep().unwrap().jobs.len(), MAX_RUNS);
    }

    const GRID: &str = r#"
name = "g"
w_j = [0.0, 0.015]
seeds = 3
train_steps = 1000
test_steps = 500
checkpoint_every = 250

[grid]
"ddpg.algorithm" = ["ddpg", "td3"]
"ddpg.hidden" = [[64, 64], [32, 32]]
"#;

    #[test]
    fn a_grid_crosses_its_settings_with_the_weights_and_seeds() {
        let s = SweepFile::parse(GRID).unwrap().into_sweep().unwrap();
        assert_eq!(s.jobs.len(), 2 * 2 * 2 * 3);
        assert_eq!(s.groups.len(), 24);
        // Group-major (algorithm, then hidden), then w_j, then seed.
        let at =
            |i: usize| (s.group(i), s.jobs[i].ddpg.algorithm, s.jobs[i].ddpg.hidden, s.jobs[i].w_j, s.jobs[i].seed);
        use worker::Algorithm::{Ddpg, Td3};
        assert_eq!(at(0), (0, Ddpg, [64, 64], 0.0, 1));
        assert_eq!(at(5), (0, Ddpg, [64, 64], 0.015, 3));
        assert_eq!(at(6), (1, Ddpg, [32, 32], 0.0, 1));
        assert_eq!(at(12), (2, Td3, [64, 64], 0.0, 1));
        assert_eq!(at(23), (3, Td3, [32, 32], 0.015, 3));
        assert_eq!(s.file.grid.label(2), "ddpg.algorithm=td3, ddpg.hidden=[64,64]");
        // Group 0's runs are those of the same file without a grid: their
        // ids are shared with it, so a grid over a finished sweep trains
        // only what is new.
        let plain = SweepFile::parse(GRID.split("[grid]").next().unwrap()).unwrap().into_sweep().unwrap();
        assert_eq!(plain.keys[..], s.keys[..6]);
        assert!(plain.groups.is_empty() && plain.file.grid.is_empty());
        // Resubmitting is idempotent, and another grid is another sweep.
        assert_eq!(SweepFile::parse(GRID).unwrap().into_sweep().unwrap().id, s.id);
        let other = SweepFile::parse(&GRID.replace("[32, 32]", "[16, 16]")).unwrap().into_sweep().unwrap();
        assert_ne!(other.id, s.id);
    }

    #[test]
    fn bad_grids_are_refused_naming_the_key() {
        let with = |grid: &str| format!("{}[grid]\n{grid}\n", GRID.split("[grid]").next().unwrap());
        for (grid, want) in [
            ("\"ddpg.hiden\" = [[1, 1]]", "grid.\"ddpg.hiden\""),
            ("\"ddpg.hidden\" = [\"wide\"]", "grid.\"ddpg.hidden\""),
            ("\"ddpg.algorithm\" = [\"sac\"]", "unknown variant `sac`"),
            ("\"w_j\" = [0.1]", "cannot be gridded"),
            ("\"seed\" = [1, 2]", "cannot be gridded"),
            ("\"env.reward.w_j\" = [0.1]", "cannot be gridded"),
            ("\"ddpg.tau\" = []", "the list is empty"),
            ("\"ddpg.tau\" = [0.1, 0.1]", "listed twice"),
            ("\"train_steps\" = [1, 2]", "dotted path into [ddpg] or [env]"),
            ("\"ddpg.tau\" = [0.1, 5.0]", "`ddpg.tau`"),
            ("\"ddpg.target_noise\" = [0.1, 0.3]", "make the same runs"),
        ] {
            let e = err(&with(grid));
            assert!(e.contains(want), "{grid}: {e}");
        }
        // Out of range in one group: the group is named.
        let e = err(&with("\"ddpg.tau\" = [0.1, 5.0]"));
        assert!(e.contains("group ddpg.tau=5.0"), "{e}");
        // Set both in its table and in the grid.
        let e = err(&format!("{}\n[ddpg]\ntau = 0.5\n", with("\"ddpg.tau\" = [0.1, 0.2]")));
        assert!(e.contains("grid.\"ddpg.tau\"") && e.contains("also set in its own table"), "{e}");
        // The run limit counts the whole product, before expanding it.
        let e = err(&with("\"ddpg.batch_size\" = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17]")
            .replace("seeds = 3", "seeds = 3000"));
        assert!(e.contains("`w_j/seeds/grid`") && e.contains("17 setting groups") && e.contains("102000 runs"), "{e}");
        // An adaptive sweep grows each group on its own: not by refining
        // fronts (yet), and its max_runs counts per group.
        let adaptive = format!("{ADAPTIVE}\n[grid]\n\"ddpg.tau\" = [0.1, 0.2]\n");
        assert!(err(&adaptive).contains("`adaptive.refine_front`"), "{}", err(&adaptive));
        let fixed = adaptive.replace("refine_front = 4", "refine_front = 0");
        let s = SweepFile::parse(&fixed).unwrap().into_sweep().unwrap();
        assert_eq!(s.jobs.len(), 2 * 2 * 3, "min_seeds of each (group, w_j) first");
        let over = fixed.replace("max_runs = 200", "max_runs = 60000").replace("max_seeds = 20", "max_seeds = 10000");
        let e = err(&over);
        assert!(e.contains("`adaptive.max_runs`") && e.contains("x 2 groups is 120000 runs"), "{e}");
    }

    /// Every key a sweep file takes, as a path (`ddpg.hidden`,
    /// `env.road.entry_d`), from the types serde reads it into.
    fn config_keys() -> Vec<String> {
        let adaptive = "[adaptive]\nmin_seeds = 2\nmax_seeds = 3\nci_width = { avg_jerk = 1.0 }\nmax_runs = 8\n";
        let mut file = SweepFile::parse(&format!("{}\n{adaptive}", OK.replace("seeds = 2\n", ""))).unwrap();
        file.seeds = Some(Seeds::Count(2));
        fn walk(prefix: &str, v: &serde_json::Value, out: &mut Vec<String>) {
            match v.as_object() {
                // `ci_width` is a table of metrics, the user's keys.
                Some(map) if !prefix.ends_with("ci_width") => {
                    for (k, v) in map {
                        let path = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                        walk(&path, v, out);
                    }
                }
                _ => out.push(prefix.to_owned()),
            }
        }
        let mut keys = Vec::new();
        walk("", &serde_json::to_value(&file).unwrap(), &mut keys);
        keys
    }

    #[test]
    fn every_config_key_is_in_the_reference() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/reference/config.md");
        let doc = std::fs::read_to_string(&path).unwrap();
        // The reference's sections, by the table a key sits in.
        let section = |title: &str| {
            let start = doc.find(&format!("\n## {title}")).unwrap_or_else(|| panic!("no section `{title}`"));
            let rest = &doc[start + 4..];
            rest[..rest.find("\n## ").unwrap_or(rest.len())].to_owned()
        };
        let (top, ddpg, env, adaptive) =
            (section("Sweep file"), section("`[ddpg]`"), section("`[env]`"), section("`[adaptive]`"));
        let keys = config_keys();
        assert!(keys.len() > 50, "{keys:?}");
        for key in &keys {
            let (table, name) = match key.split_once('.') {
                Some(("ddpg", rest)) => (&ddpg, rest),
                Some(("env", rest)) => (&env, rest),
                Some(("adaptive", rest)) => (&adaptive, rest),
                _ => (&top, key.as_str()),
            };
            assert!(table.contains(&format!("| `{name}` |")), "`{key}` is missing from {}", path.display());
        }
        for table in ["ddpg", "env", "adaptive"] {
            assert!(top.contains(&format!("| `[{table}]` |")), "`[{table}]` is missing from the top-level table");
        }
    }
}
