//! A sweep with a `[grid]`, end to end: DDPG and TD3 as two setting
//! groups, the DDPG group's runs shared with an earlier sweep of the same
//! runs (trained once), TD3's trained as `worker train --algorithm td3`
//! trains them, and every query showing the groups.

use std::time::Duration;

use serde_json::Value;

use crate::util::*;

const PLAIN: &str = "name = \"plain\"\nw_j = [0.0, 0.015]\nseeds = 2\ntrain_steps = 3000\ntest_steps = 1000\n\
    checkpoint_every = 1000\n";

#[test]
fn a_grid_of_ddpg_and_td3_trains_each_run_once_and_compares_the_fronts() {
    let tmp_dir = tmp("grid");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    let (plain, grid) = (dir.join("plain.toml"), dir.join("grid.toml"));
    std::fs::write(&plain, PLAIN).unwrap();
    let text = format!("{}\n[grid]\n\"ddpg.algorithm\" = [\"ddpg\", \"td3\"]\n", PLAIN.replace("plain", "grid"));
    std::fs::write(&grid, text).unwrap();
    let plain_id = ok(&c.cli(&["submit", plain.to_str().unwrap()])).split_whitespace().nth(1).unwrap().to_owned();
    let mut w = join(&c.url, &dir.join("w1"), &dir.join("w1.log"));
    exited_ok(&mut w, Duration::from_secs(300));

    let out = ok(&c.cli(&["submit", grid.to_str().unwrap()]));
    let id = out.split_whitespace().nth(1).unwrap().to_owned();
    assert_eq!(out.trim(), format!("sweep {id} submitted: 8 jobs (4 of them shared with other sweeps, trained once)"));
    let mut w = join(&c.url, &dir.join("w2"), &dir.join("w2.log"));
    exited_ok(&mut w, Duration::from_secs(300));

    // Every run of the grid once, each in its group.
    let jobs: Vec<Value> = serde_json::from_str(&ok(&c.cli(&["jobs", "--json", "--sweep", &id]))).unwrap();
    assert_eq!(jobs.len(), 8);
    let groups: Vec<&str> = jobs.iter().map(|j| j["group"].as_str().unwrap()).collect();
    assert_eq!(groups.iter().filter(|g| **g == "ddpg.algorithm=ddpg").count(), 4, "{jobs:?}");
    assert_eq!(groups.iter().filter(|g| **g == "ddpg.algorithm=td3").count(), 4, "{jobs:?}");
    assert!(jobs.iter().all(|j| j["state"] == "succeeded" && j["attempt"] == 1), "{jobs:?}");
    let log = std::fs::read_to_string(dir.join("w2.log")).unwrap();
    for j in &jobs {
        let trained_now = log.contains(j["job_id"].as_str().unwrap());
        assert_eq!(trained_now, j["group"] == "ddpg.algorithm=td3", "only TD3's runs were new: {j}");
    }
    let table = ok(&c.cli(&["jobs", "--sweep", &id]));
    assert!(table.lines().next().unwrap().contains("group") && table.contains("ddpg.algorithm=td3"), "{table}");
    let status = ok(&c.cli(&["status", "--sweep", &id]));
    assert!(status.contains("group ddpg.algorithm=td3: queued 0, leased 0, succeeded 4"), "{status}");

    // Exported with a column for the gridded key, default value included;
    // TD3's metrics are those `worker train --algorithm td3` gives.
    let csv = ok(&c.cli(&["export", "--format", "csv", "--sweep", &id]));
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "ddpg.algorithm").expect("a ddpg.algorithm column");
    let cells: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').nth(col).unwrap()).collect();
    assert_eq!(cells, ["ddpg", "ddpg", "ddpg", "ddpg", "td3", "td3", "td3", "td3"], "{csv}");
    let rows: Vec<Value> = serde_json::from_str(&ok(&c.cli(&["export", "--format", "json", "--sweep", &id]))).unwrap();
    let td3 = rows.iter().find(|r| r["group"] == 1 && r["w_j"] == 0.015 && r["seed"] == 2).unwrap();
    assert_eq!(td3["settings"]["ddpg.algorithm"], "td3");
    assert_eq!(td3["metrics"], reference_of("td3", "0.015", "2", CI_BUDGETS));
    let ddpg = rows.iter().find(|r| r["group"] == 0 && r["w_j"] == 0.015 && r["seed"] == 2).unwrap();
    assert_eq!(ddpg["metrics"], reference("0.015", "2", CI_BUDGETS));
    assert_ne!(td3["metrics"], ddpg["metrics"]);

    // A front per group, and the comparison.
    let text = ok(&c.cli(&["pareto", "--sweep", &id]));
    for want in
        ["setting group 0: ddpg.algorithm=ddpg", "setting group 1: ddpg.algorithm=td3", "hypervolume difference"]
    {
        assert!(text.contains(want), "{want}: {text}");
    }
    let json: Value = serde_json::from_str(&ok(&c.cli(&["pareto", "--format", "json", "--sweep", &id]))).unwrap();
    assert_eq!(json["schema"], "mergesweep.pareto-groups/1");
    let reports = json["setting_groups"].as_array().unwrap();
    assert_eq!(reports.len(), 2);
    assert_eq!(reports[1]["setting"]["ddpg.algorithm"], "td3");
    assert_eq!(reports[1]["report"]["seed_fronts"].as_array().unwrap().len(), 2);
    let diff = &json["hypervolume_difference"][0];
    assert_eq!((&diff["a"], &diff["b"], &diff["paired"]), (&1.into(), &0.into(), &true.into()), "{diff}");
    let (a, b) = (diff["hv_iqm_a"].as_f64().unwrap(), diff["hv_iqm_b"].as_f64().unwrap());
    assert!((diff["difference"].as_f64().unwrap() - (a - b)).abs() < 1e-9);
    let (lo, hi) = (diff["ci"]["lo"].as_f64().unwrap(), diff["ci"]["hi"].as_f64().unwrap());
    assert!(lo <= hi, "{diff}");
    // The same groups plain: the group's report is the plain sweep's.
    let alone: Value =
        serde_json::from_str(&ok(&c.cli(&["pareto", "--format", "json", "--sweep", &plain_id]))).unwrap();
    assert_eq!(reports[0]["report"]["seed_fronts"], alone["seed_fronts"]);
    let csv = ok(&c.cli(&["pareto", "--format", "csv", "--sweep", &id]));
    assert!(csv.starts_with("group,section,") && csv.contains(",hypervolume_difference,"), "{csv}");
    let compared = ok(&c.cli(&["compare", "--groups", "1,0", "--sweep", &id]));
    assert!(compared.contains("A: ddpg.algorithm=td3") && compared.contains("B: ddpg.algorithm=ddpg"), "{compared}");
    // The API answers with the CLI's bytes, and the page overlays the
    // groups, the EAF difference shaded.
    let api: Value = serde_json::from_str(&http_get(c.port, &format!("/api/v1/sweeps/{id}/pareto"))).unwrap();
    assert_eq!(api, json);
    let page = http_get(c.port, &format!("/sweeps/{id}"));
    assert!(page.contains(r#"<section id="setting-groups">"#) && page.contains("Pareto front of setting group 0"));
    let shaded = page.matches(r#"<rect class="eafdiff""#).count();
    assert_eq!(shaded > 0, !json["hypervolume_difference"][0]["attainment_difference"].as_array().unwrap().is_empty());
    assert!(page.contains("<th>Group</th>") && page.contains("<td><code>ddpg.algorithm=td3</code></td>"));
    let ids: Vec<&str> = page.match_indices(" id=\"").map(|(i, _)| page[i + 5..].split('"').next().unwrap()).collect();
    let unique: std::collections::HashSet<&&str> = ids.iter().collect();
    assert_eq!(unique.len(), ids.len(), "element ids are unique: {ids:?}");
    let o = c.cli(&["compare", "--groups", "1,2", "--sweep", &id]);
    assert_eq!(o.status.code(), Some(1), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no setting group 2"));
}

const ADAPTIVE: &str = "name = \"adaptive grid\"\nw_j = [0.0]\ntrain_steps = 3000\ntest_steps = 1000\n\
    checkpoint_every = 1000\n[adaptive]\nmin_seeds = 2\nmax_seeds = 3\nci_width = { avg_jerk = 0.001 }\n\
    refine_front = 0\nmax_runs = 3\n[grid]\n\"ddpg.algorithm\" = [\"ddpg\", \"td3\"]\n";

/// Each setting group of an adaptive sweep grows on its own: its targets
/// per (group, w_j), its own max_runs.
#[test]
fn an_adaptive_grid_grows_each_setting_group_to_its_own_cap() {
    let tmp_dir = tmp("adaptive-grid");
    let dir = tmp_dir.path();
    let c = Coordinator::start(&dir.join("data"), 0, &[]);
    let file = dir.join("a.toml");
    std::fs::write(&file, ADAPTIVE).unwrap();
    let id = ok(&c.cli(&["submit", file.to_str().unwrap()])).split_whitespace().nth(1).unwrap().to_owned();
    let mut w = join(&c.url, &dir.join("w1"), &dir.join("w1.log"));
    exited_ok(&mut w, Duration::from_secs(300));
    let jobs: Vec<Value> = serde_json::from_str(&ok(&c.cli(&["jobs", "--json", "--sweep", &id]))).unwrap();
    let mut got: Vec<(String, u64)> =
        jobs.iter().map(|j| (j["group"].as_str().unwrap().to_owned(), j["seed"].as_u64().unwrap())).collect();
    got.sort();
    let want: Vec<(String, u64)> = ["ddpg.algorithm=ddpg", "ddpg.algorithm=td3"]
        .iter()
        .flat_map(|g| (1..=3).map(move |s| (g.to_string(), s)))
        .collect();
    assert_eq!(got, want, "three seeds in each group, no more: {jobs:?}");
    let status: Value = serde_json::from_str(&ok(&c.cli(&["status", "--json", "--sweep", &id]))).unwrap();
    let note = status["sweeps"][0]["note"].as_str().unwrap();
    assert!(note.starts_with("adaptive, done, per setting group"), "{note}");
    assert!(note.contains("group ddpg.algorithm=td3: adaptive, done, 3 of at most 3 runs"), "{note}");
    // The TD3 group's added seed trains as `worker train` does.
    let rows: Vec<Value> = serde_json::from_str(&ok(&c.cli(&["export", "--format", "json", "--sweep", &id]))).unwrap();
    let third = rows.iter().find(|r| r["group"] == 1 && r["seed"] == 3).unwrap();
    assert_eq!(third["metrics"], reference_of("td3", "0", "3", CI_BUDGETS));
    let json: Value = serde_json::from_str(&ok(&c.cli(&["pareto", "--format", "json", "--sweep", &id]))).unwrap();
    let targets = &json["setting_groups"][1]["adaptive"]["targets"];
    assert_eq!(targets.as_array().map(Vec::len), Some(1), "{json}");
}
