//! A sweep file's `[grid]`: settings other than `w_j` crossed with the
//! weights and seeds. Each key is a dotted path into `[ddpg]` or `[env]`
//! (`"ddpg.algorithm"`, `"env.reward.w_m"`) and its value a list; each
//! combination of the lists is a *setting group*, with its own front.
//!
//! Groups are numbered in mixed radix over the keys in sorted order (the
//! canonical order of the TOML table), the first key most significant and
//! each list in its written order, so group 0 takes every list's first
//! value. A value is applied by writing it at its path into the file's
//! own `[ddpg]` and `[env]` and reading them back, so the type and the
//! unknown-key checks are serde's, and an error names the key.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sim_core::EnvConfig;
use worker::DdpgConfig;

use crate::model::quoted;

/// The settings of one group: `(dotted path, value)` in key order.
pub type Setting = Vec<(String, Value)>;

/// The `[grid]` table: dotted path to its list of values.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Grid(pub BTreeMap<String, Vec<Value>>);

/// Why a `[grid]` was refused: the key, and what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct GridError {
    /// `grid."<path>"`, or `grid` for the table as a whole.
    pub field: String,
    /// What is wrong.
    pub reason: String,
}

/// Paths a grid may not take, with why.
const OWN: [(&str, &str); 4] = [
    ("w_j", "the top-level `w_j` list is the weight's grid already"),
    ("seed", "seeds are the sweep's `seeds` (or `[adaptive]`'s)"),
    ("seeds", "seeds are the sweep's `seeds` (or `[adaptive]`'s)"),
    ("env.reward.w_j", "the top-level `w_j` list gives every run its weight"),
];

impl Grid {
    /// Whether it has no key (a sweep of `w_j` and seeds alone).
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// How many setting groups: the product of the lists' lengths,
    /// saturating (1 without keys).
    pub fn groups(&self) -> u64 {
        self.0.values().fold(1u64, |n, v| n.saturating_mul(v.len() as u64))
    }

    /// The gridded paths, in key order.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.0.keys().map(String::as_str)
    }

    /// Group `g`'s settings.
    pub fn setting(&self, g: usize) -> Setting {
        let mut rest = g;
        let mut out: Setting = Vec::with_capacity(self.0.len());
        for (key, values) in self.0.iter().rev() {
            let n = values.len().max(1);
            out.push((key.clone(), values.get(rest % n).cloned().unwrap_or(Value::Null)));
            rest /= n;
        }
        out.reverse();
        out
    }

    /// Group `g` as one line: `ddpg.algorithm=td3, ddpg.hidden=[256,256]`
    /// (empty without keys).
    pub fn label(&self, g: usize) -> String {
        label(&self.setting(g))
    }

    /// Checks every key and list, then gives each group's `[ddpg]` and
    /// `[env]`: `base` with the group's values applied. Call after
    /// [`Self::groups`] is known to be within the run limit.
    pub fn configs(&self, ddpg: &DdpgConfig, env: &EnvConfig) -> Result<Vec<(DdpgConfig, EnvConfig)>, GridError> {
        let field = |key: &str| format!("grid.\"{key}\"");
        for (key, values) in &self.0 {
            if let Some((_, why)) = OWN.iter().find(|(k, _)| k == key) {
                return Err(GridError { field: field(key), reason: format!("cannot be gridded: {why}") });
            }
            if !(key.starts_with("ddpg.") || key.starts_with("env.")) || key.split('.').any(str::is_empty) {
                let reason = "a grid key is a dotted path into [ddpg] or [env], such as \"ddpg.algorithm\"".into();
                return Err(GridError { field: field(key), reason });
            }
            if values.is_empty() {
                return Err(GridError { field: field(key), reason: "the list is empty".into() });
            }
            for (i, v) in values.iter().enumerate() {
                if values[..i].contains(v) {
                    let reason = format!("{} is listed twice", quoted::brief(&v.to_string()));
                    return Err(GridError { field: field(key), reason });
                }
            }
        }
        let base = serde_json::json!({ "ddpg": to_value(ddpg), "env": to_value(env) });
        let mut out = Vec::with_capacity(self.groups() as usize);
        for g in 0..self.groups() as usize {
            let mut doc = base.clone();
            for (key, value) in self.setting(g) {
                set(&mut doc, &key, value);
            }
            let read = |table: &str| doc.get(table).cloned().unwrap_or(Value::Null);
            // The key whose value does not read is named: the first one
            // in its table, as a group's error comes from one of them.
            let named = |table: &str, e: serde_json::Error| {
                let key = self.keys().find(|k| k.starts_with(&format!("{table}."))).unwrap_or(table);
                GridError { field: field(key), reason: format!("{} (group {})", e, self.label(g)) }
            };
            let d: DdpgConfig = serde_json::from_value(read("ddpg")).map_err(|e| named("ddpg", e))?;
            let e: EnvConfig = serde_json::from_value(read("env")).map_err(|e| named("env", e))?;
            out.push((d, e));
        }
        Ok(out)
    }

    /// Each key alone at its first value, so that an unknown path or a
    /// mistyped value is named by its own key, not by a neighbour's.
    pub fn check_keys(&self, ddpg: &DdpgConfig, env: &EnvConfig) -> Result<(), GridError> {
        for (key, values) in &self.0 {
            let one = Grid(BTreeMap::from([(key.clone(), values.clone())]));
            one.configs(ddpg, env)?;
        }
        Ok(())
    }
}

/// A setting as one line.
pub fn label(setting: &Setting) -> String {
    setting.iter().map(|(k, v)| format!("{k}={}", plain(v))).collect::<Vec<_>>().join(", ")
}

/// A value as a cell shows it: strings without their quotes.
pub fn plain(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

fn to_value<T: Serialize>(v: &T) -> Value {
    // Plain structs of numbers, strings and flags always serialise.
    serde_json::to_value(v).unwrap_or(Value::Null)
}

/// Writes `value` at the dotted `path` of `doc`, making tables on the way.
fn set(doc: &mut Value, path: &str, value: Value) {
    let mut at = doc;
    let parts: Vec<&str> = path.split('.').collect();
    for part in &parts[..parts.len() - 1] {
        if !at.get(*part).is_some_and(Value::is_object) {
            if let Some(map) = at.as_object_mut() {
                map.insert((*part).to_owned(), Value::Object(Default::default()));
            }
        }
        let Some(next) = at.get_mut(*part) else { return };
        at = next;
    }
    if let (Some(map), Some(last)) = (at.as_object_mut(), parts.last()) {
        map.insert((*last).to_owned(), value);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use worker::Algorithm;

    fn grid(pairs: &[(&str, Value)]) -> Grid {
        Grid(pairs.iter().map(|(k, v)| ((*k).to_owned(), v.as_array().unwrap().clone())).collect())
    }

    #[test]
    fn groups_are_the_product_in_mixed_radix_over_sorted_keys() {
        let g = grid(&[
            ("ddpg.hidden", serde_json::json!([[64, 64], [256, 256]])),
            ("ddpg.algorithm", serde_json::json!(["ddpg", "td3"])),
            ("env.reward.w_m", serde_json::json!([1.0, 2.0, 3.0])),
        ]);
        assert_eq!(g.groups(), 12);
        // Keys sort: algorithm, hidden, w_m; the last varies fastest.
        assert_eq!(g.label(0), "ddpg.algorithm=ddpg, ddpg.hidden=[64,64], env.reward.w_m=1.0");
        assert_eq!(g.label(5), "ddpg.algorithm=ddpg, ddpg.hidden=[256,256], env.reward.w_m=3.0");
        assert_eq!(g.label(7), "ddpg.algorithm=td3, ddpg.hidden=[64,64], env.reward.w_m=2.0");
        let configs = g.configs(&DdpgConfig::default(), &EnvConfig::default()).unwrap();
        assert_eq!(configs.len(), 12);
        let (d, e) = &configs[7];
        assert_eq!((d.algorithm, d.hidden, e.reward.w_m), (Algorithm::Td3, [64, 64], 2.0));
        // Everything else is the file's own.
        assert_eq!(DdpgConfig { algorithm: Algorithm::Ddpg, ..d.clone() }, DdpgConfig::default());
        assert_eq!(Grid::default().groups(), 1);
        assert_eq!(Grid::default().label(0), "");
    }

    #[test]
    fn bad_keys_and_lists_are_refused_naming_the_key() {
        let err = |pairs: &[(&str, Value)]| {
            let g = grid(pairs);
            let e = g.check_keys(&DdpgConfig::default(), &EnvConfig::default()).unwrap_err();
            format!("{}: {}", e.field, e.reason)
        };
        let e = err(&[("ddpg.hiden", serde_json::json!([[1, 1]]))]);
        assert!(e.starts_with("grid.\"ddpg.hiden\"") && e.contains("unknown field `hiden`"), "{e}");
        let e = err(&[("ddpg.hidden", serde_json::json!(["wide"]))]);
        assert!(e.starts_with("grid.\"ddpg.hidden\"") && e.contains("invalid type"), "{e}");
        let e = err(&[("ddpg.algorithm", serde_json::json!(["sac"]))]);
        assert!(e.contains("unknown variant `sac`"), "{e}");
        assert!(err(&[("w_j", serde_json::json!([0.1]))]).contains("cannot be gridded"));
        assert!(err(&[("seed", serde_json::json!([1]))]).contains("cannot be gridded"));
        assert!(err(&[("env.reward.w_j", serde_json::json!([0.1]))]).contains("cannot be gridded"));
        assert!(err(&[("train_steps", serde_json::json!([1]))]).contains("dotted path into [ddpg] or [env]"));
        assert!(err(&[("ddpg.", serde_json::json!([1]))]).contains("dotted path"));
        assert!(err(&[("ddpg.tau", serde_json::json!([]))]).contains("the list is empty"));
        assert!(err(&[("ddpg.tau", serde_json::json!([0.1, 0.1]))]).contains("listed twice"));
        let e = err(&[("env.bogus.x", serde_json::json!([1]))]);
        assert!(e.starts_with("grid.\"env.bogus.x\"") && e.contains("unknown field `bogus`"), "{e}");
    }
}
