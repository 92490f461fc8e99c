//! Where, how and for how long a run ran: its budgets, the settings it
//! changed from the defaults, its attempts, its worker and host, and its
//! wall time. `export` puts these beside the metrics, so that one table
//! answers "which runs took longest, where, and with what settings?".

use std::collections::{BTreeMap, HashMap};

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sim_core::EnvConfig;
use worker::config::{DdpgConfig, JobSpec};

use crate::model::ids::WorkerId;
use crate::model::jobs::Job;

/// How a run ran.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// Training budget in control steps.
    pub train_steps: u64,
    /// Test budget in control steps.
    pub test_steps: u64,
    /// Attempts leased so far (retries included).
    pub attempts: u32,
    /// The worker of the latest attempt.
    pub worker: Option<WorkerId>,
    /// That worker's host, as it registered; empty if unknown.
    pub host: String,
    /// The latest attempt's wall seconds, once it succeeded.
    pub wall_seconds: Option<f64>,
    /// The DDPG and environment settings that differ from their defaults,
    /// by dotted path (`ddpg.actor_lr`, `env.traffic.…`); `w_j` has its
    /// own column and is left out.
    pub settings: BTreeMap<String, Value>,
    /// Its setting group in its sweep's `[grid]` (0 without one).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub group: u32,
}

fn is_zero(g: &u32) -> bool {
    *g == 0
}

impl RunInfo {
    /// The info of `spec`'s run, whose row is `job` (if any), with hosts by
    /// worker id.
    pub fn of(spec: &JobSpec, job: Option<&Job>, hosts: &HashMap<WorkerId, String>) -> Self {
        let ran = job.and_then(|j| j.succeeded().or(j.latest()));
        let worker = ran.map(|r| r.worker.clone());
        Self {
            train_steps: spec.train_steps,
            test_steps: spec.test_steps,
            attempts: job.map_or(0, |j| j.attempt.0),
            host: worker.as_ref().and_then(|w| hosts.get(w)).cloned().unwrap_or_default(),
            worker,
            wall_seconds: ran.and_then(|r| r.seconds(None)),
            settings: non_defaults(spec),
            group: 0,
        }
    }
}

/// `spec`'s DDPG and environment settings that differ from the defaults.
pub fn non_defaults(spec: &JobSpec) -> BTreeMap<String, Value> {
    let mut out = BTreeMap::new();
    diff("ddpg", &json(&spec.ddpg), &json(&DdpgConfig::default()), &mut out);
    let mut env = json(&spec.env);
    let defaults = json(&EnvConfig::default());
    // The job's own w_j overrides the env's; the weight has its own column.
    if let (Some(r), Some(d)) = (env.pointer_mut("/reward/w_j"), defaults.pointer("/reward/w_j")) {
        *r = d.clone();
    }
    diff("env", &env, &defaults, &mut out);
    out
}

/// Adds every leaf of `value` that differs from `default` at the same path.
fn diff(path: &str, value: &Value, default: &Value, out: &mut BTreeMap<String, Value>) {
    match (value, default) {
        (Value::Object(v), Value::Object(d)) => {
            for (k, x) in v {
                diff(&format!("{path}.{k}"), x, d.get(k).unwrap_or(&Value::Null), out);
            }
        }
        _ if value != default => {
            out.insert(path.to_owned(), value.clone());
        }
        _ => {}
    }
}

fn json<T: Serialize>(v: &T) -> Value {
    // Plain structs of numbers, strings and flags always serialise.
    serde_json::to_value(v).unwrap_or(Value::Null)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::attempts::{Attempted, Ended, Ending};
    use crate::model::ids::{Attempt, JobId, SweepId};
    use crate::model::jobs::JobState;

    #[test]
    fn only_the_changed_settings_are_listed_and_w_j_is_not_one() {
        let mut spec = JobSpec::study(0.015, 3);
        assert_eq!(non_defaults(&spec), BTreeMap::new(), "the study's own settings");
        spec.ddpg.batch_size = 256;
        spec.env.reward.w_j = 0.5;
        let changed = non_defaults(&spec);
        assert_eq!(changed.into_iter().collect::<Vec<_>>(), [("ddpg.batch_size".to_owned(), Value::from(256))]);
    }

    #[test]
    fn a_run_names_its_worker_host_attempts_and_wall_time() {
        let spec = JobSpec::study(0.0, 1);
        let w = WorkerId("w-7".into());
        let job = Job {
            id: JobId("s-0000".into()),
            sweep: SweepId("s".into()),
            state: JobState::Succeeded { attempt: Attempt(2) },
            attempt: Attempt(2),
            failures: 1,
            max_attempts: 3,
            reasons: vec![],
            progress: (10, 10),
            // A first attempt elsewhere that failed; the second succeeded.
            history: vec![
                Attempted {
                    attempt: Attempt(1),
                    worker: WorkerId("w-1".into()),
                    started: 0,
                    ended: Some(Ended { at: 900, how: Ending::Failed { reason: "oom".into() } }),
                },
                Attempted {
                    attempt: Attempt(2),
                    worker: w.clone(),
                    started: 1_000,
                    ended: Some(Ended { at: 319_400, how: Ending::Succeeded }),
                },
            ],
        };
        let hosts = HashMap::from([(w.clone(), "node-3".to_owned())]);
        let info = RunInfo::of(&spec, Some(&job), &hosts);
        assert_eq!((info.train_steps, info.test_steps, info.attempts), (1_500_000, 1_500_000, 2));
        assert_eq!((info.worker, info.host.as_str(), info.wall_seconds), (Some(w), "node-3", Some(318.4)));
        let queued = RunInfo::of(&spec, None, &hosts);
        assert_eq!((queued.attempts, queued.worker, queued.wall_seconds), (0, None, None));
    }
}
