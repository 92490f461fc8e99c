//! Sweeps that grow, end to end: a revision under the same name trains
//! only its new runs, and `retry` brings a cancelled sweep back.

use std::time::Duration;

use serde_json::Value;

use crate::util::*;

const TWO_SEEDS: &str =
    "name = \"grow\"\nw_j = [0.0]\nseeds = 2\ntrain_steps = 3000\ntest_steps = 1000\ncheckpoint_every = 1000\n";

fn jobs(c: &Coordinator, sweep: &str) -> Vec<Value> {
    let out = ok(&c.cli(&["jobs", "--json", "--sweep", sweep]));
    serde_json::from_str::<Value>(&out).unwrap().as_array().unwrap().clone()
}

#[test]
fn a_third_seed_trains_only_the_new_run_and_retry_brings_a_cancelled_sweep_back() {
    let tmp_dir = tmp("revise");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    let file = dir.join("grow.toml");
    std::fs::write(&file, TWO_SEEDS).unwrap();
    let out = ok(&c.cli(&["submit", file.to_str().unwrap()]));
    let id = out.split_whitespace().nth(1).unwrap().to_owned();
    let mut w = join(&c.url, &dir.join("w1"), &dir.join("w1.log"));
    exited_ok(&mut w, Duration::from_secs(300));
    let before = ok(&c.cli(&["export", "--format", "json", "--sweep", &id]));
    let old: Vec<Value> = serde_json::from_str(&before).unwrap();
    assert_eq!(old.len(), 2);

    // Two seeds to three, under the same name.
    std::fs::write(&file, TWO_SEEDS.replace("seeds = 2", "seeds = 3")).unwrap();
    let out = ok(&c.cli(&["submit", file.to_str().unwrap()]));
    assert_eq!(out.trim(), format!("sweep {id} revised (revision 2): 1 added, 2 kept, 0 dropped: 3 jobs"));
    let mut w = join(&c.url, &dir.join("w2"), &dir.join("w2.log"));
    exited_ok(&mut w, Duration::from_secs(300));
    let listed = jobs(&c, &id);
    let attempts: Vec<(u64, u64)> =
        listed.iter().map(|j| (j["seed"].as_u64().unwrap(), j["attempt"].as_u64().unwrap())).collect();
    assert_eq!(attempts, [(1, 1), (2, 1), (3, 1)], "no old run was leased again: {listed:?}");
    let log = std::fs::read_to_string(dir.join("w2.log")).unwrap();
    let ids: Vec<&str> = listed.iter().map(|j| j["job_id"].as_str().unwrap()).collect();
    assert!(log.contains(ids[2]) && !log.contains(ids[0]) && !log.contains(ids[1]), "{log}");
    let after: Vec<Value> = serde_json::from_str(&ok(&c.cli(&["export", "--format", "json", "--sweep", &id]))).unwrap();
    assert_eq!(after.len(), 3);
    let same = |v: &Value| serde_json::to_string(v).unwrap();
    assert_eq!(after[..2].iter().map(same).collect::<Vec<_>>(), old.iter().map(same).collect::<Vec<_>>(), "byte-equal");
    // The new seed trains the bits `worker train` does.
    assert_eq!(after[2]["metrics"], reference("0", "3", CI_BUDGETS));
    let again = ok(&c.cli(&["submit", file.to_str().unwrap()]));
    assert!(again.contains("already stored"), "{again}");

    // A budget change under the same name is refused, naming the field.
    std::fs::write(&file, TWO_SEEDS.replace("train_steps = 3000", "train_steps = 4000")).unwrap();
    let o = c.cli(&["submit", file.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("train_steps") && e.contains("--new-revision"), "{e}");

    // A cancelled sweep is retried by name and runs to its end.
    let other = dir.join("retry.toml");
    std::fs::write(&other, TWO_SEEDS.replace("grow", "again").replace("seeds = 2", "seeds = [7]")).unwrap();
    let retried = ok(&c.cli(&["submit", other.to_str().unwrap()])).split_whitespace().nth(1).unwrap().to_owned();
    ok(&c.cli(&["cancel", &retried]));
    assert_eq!(jobs(&c, &retried)[0]["state"], "failed", "a cancelled run shows as failed");
    let out = ok(&c.cli(&["retry", "again"]));
    assert_eq!(out.trim(), format!("sweep {retried}: 1 runs queued again (0 failed, 1 cancelled, 0 diverged)"));
    let mut w = join(&c.url, &dir.join("w3"), &dir.join("w3.log"));
    exited_ok(&mut w, Duration::from_secs(300));
    let listed = jobs(&c, &retried);
    assert_eq!((&listed[0]["state"], &listed[0]["attempt"]), (&"succeeded".into(), &1.into()), "{listed:?}");
    let o = c.cli(&["retry", "no such sweep"]);
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn a_run_two_sweeps_hold_is_trained_once_and_exported_by_both() {
    let tmp_dir = tmp("shared");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    let (one, two) = (dir.join("grow.toml"), dir.join("other.toml"));
    std::fs::write(&one, TWO_SEEDS).unwrap();
    std::fs::write(
        &two,
        TWO_SEEDS.replace("grow", "other").replace("[0.0]", "[0.0, 0.015]").replace("seeds = 2", "seeds = [2]"),
    )
    .unwrap();
    let first = ok(&c.cli(&["submit", one.to_str().unwrap()])).split_whitespace().nth(1).unwrap().to_owned();
    let out = ok(&c.cli(&["submit", two.to_str().unwrap()]));
    let second = out.split_whitespace().nth(1).unwrap().to_owned();
    assert_eq!(
        out.trim(),
        format!("sweep {second} submitted: 2 jobs (1 of them shared with other sweeps, trained once)")
    );
    let mut w = join(&c.url, &dir.join("w1"), &dir.join("w1.log"));
    exited_ok(&mut w, Duration::from_secs(300));
    let all: Value = serde_json::from_str(&ok(&c.cli(&["jobs", "--json"]))).unwrap();
    assert_eq!(all.as_array().unwrap().len(), 3, "three runs trained, not four: {all}");
    let listed = jobs(&c, &second);
    let shared: Vec<&Value> = listed.iter().filter(|j| j["sweep_id"] == first.as_str()).collect();
    assert_eq!(shared.len(), 1, "{listed:?}");
    assert_eq!(
        (&shared[0]["w_j"], &shared[0]["seed"], &shared[0]["also_in"]),
        (&0.0.into(), &2.into(), &vec![second.clone()].into())
    );
    let export = |s: &str| -> Vec<Value> {
        serde_json::from_str(&ok(&c.cli(&["export", "--format", "json", "--sweep", s]))).unwrap()
    };
    let (a, b) = (export(&first), export(&second));
    let seed_two = |rows: &[Value]| rows.iter().find(|r| r["w_j"] == 0.0 && r["seed"] == 2).cloned().unwrap();
    assert_eq!(seed_two(&a)["metrics"], seed_two(&b)["metrics"], "one run, one result, in both sweeps");
    assert_eq!(seed_two(&b)["metrics"], reference("0", "2", CI_BUDGETS));
    assert_eq!(b.len(), 2);
    // The sweep that stored it cannot be deleted while the other shows it.
    let o = c.cli(&["delete", &first]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains(&second) && e.contains("1 of its runs"), "{e}");
    ok(&c.cli(&["delete", &second]));
    assert_eq!(export(&first).len(), 2, "the first sweep keeps all of its runs");
}

const ADAPTIVE: &str = "name = \"adaptive\"\nw_j = [0.0, 0.015]\ntrain_steps = 3000\ntest_steps = 1000\n\
    checkpoint_every = 1000\n[adaptive]\nmin_seeds = 2\nmax_seeds = 3\nci_width = { avg_jerk = 0.001 }\n\
    refine_front = 1\nmax_runs = 8\n";

/// Runs the adaptive sweep to its end with `workers` workers; returns its
/// runs as (w_j, seed, state), its pareto JSON and its status note.
fn adaptive_with(workers: usize) -> (Vec<(f64, u64, String)>, Value, String) {
    let tmp_dir = tmp("adaptive");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    let file = dir.join("adaptive.toml");
    std::fs::write(&file, ADAPTIVE).unwrap();
    ok(&c.cli(&["submit", file.to_str().unwrap()]));
    let mut joined: Vec<_> =
        (0..workers).map(|i| join(&c.url, &dir.join(format!("w{i}")), &dir.join(format!("w{i}.log")))).collect();
    for w in &mut joined {
        exited_ok(w, Duration::from_secs(600));
    }
    let status: Value = serde_json::from_str(&ok(&c.cli(&["status", "--json"]))).unwrap();
    let note = status["sweeps"][0]["note"].as_str().unwrap().to_owned();
    let id = status["sweeps"][0]["sweep_id"].as_str().unwrap().to_owned();
    let mut runs: Vec<(f64, u64, String)> = jobs(&c, &id)
        .iter()
        .map(|j| (j["w_j"].as_f64().unwrap(), j["seed"].as_u64().unwrap(), j["state"].as_str().unwrap().to_owned()))
        .collect();
    runs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let pareto = serde_json::from_str(&ok(&c.cli(&["pareto", "--format", "json"]))).unwrap();
    (runs, pareto, note)
}

#[test]
fn an_adaptive_sweep_ends_the_same_with_one_worker_and_with_three() {
    let (runs, pareto, note) = adaptive_with(1);
    // Every weight asks for seeds to max_seeds (no 0.001-wide jerk CI is
    // met), and nothing passes max_runs.
    assert!(runs.len() >= 6 && runs.len() <= 8, "{runs:?}");
    for w in [0.0, 0.015] {
        assert_eq!(runs.iter().filter(|r| r.0 == w).map(|r| r.1).collect::<Vec<_>>(), [1, 2, 3], "{runs:?}");
    }
    assert!(note.starts_with("adaptive, done"), "{note}");
    let targets = &pareto["adaptive"]["targets"];
    assert_eq!(targets.as_array().unwrap().len(), pareto["groups"].as_array().unwrap().len(), "{pareto}");
    assert_eq!(pareto["adaptive"]["all_met"], false);
    let (runs3, pareto3, note3) = adaptive_with(3);
    assert_eq!(runs3, runs);
    assert_eq!(note3, note);
    assert_eq!(pareto3, pareto, "the same pareto JSON");
}
