//! moocore (PyPI) as the oracle of the front statistics on fixed inputs:
//! per-seed hypervolume, the attainment surfaces and the EAF difference
//! of two groups, as `coordinator::analysis` computes them. The Python
//! side is `tests/python/moocore_oracle.py`, its package in `.venv-clients`
//! (`scripts/install-python-clients.sh`); without it this test is skipped
//! with a message, except under `CI=true`, where it fails.

use std::process::Command;

use coordinator::analysis::aggregate::REFERENCE;
use coordinator::analysis::eaf;
use coordinator::analysis::pareto::{self, Point};
use serde_json::Value;

use crate::util::{root, under_ci};

/// Fronts of `sets` seeds of up to 7 points, from a fixed LCG: some
/// coordinates repeat (ties), as rates of a few hundred episodes do.
fn fronts(seed: u64, sets: usize) -> Vec<Vec<Point>> {
    let mut s = seed;
    let mut next = move || {
        s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        (s >> 33) as f64 / (1u64 << 31) as f64
    };
    (0..sets)
        .map(|_| {
            let n = 1 + (next() * 7.0) as usize;
            let raw: Vec<Point> =
                (0..n).map(|_| Point { x: (next() * 20.0).round() / 20.0, y: (next() * 60.0).round() / 4.0 }).collect();
            pareto::front(&raw)
        })
        .collect()
}

fn as_json(f: &[Vec<Point>]) -> Value {
    f.iter().map(|s| s.iter().map(|p| vec![p.x, p.y]).collect::<Vec<_>>()).collect::<Vec<_>>().into()
}

#[test]
fn moocore_agrees_on_hypervolumes_surfaces_and_the_attainment_difference() {
    let py = root().join(".venv-clients/bin/python");
    if !Command::new(&py).args(["-c", "import moocore"]).output().is_ok_and(|o| o.status.success()) {
        assert!(!under_ci(), "{} lacks moocore under CI=true: run scripts/install-python-clients.sh", py.display());
        eprintln!("SKIPPED: no moocore (run scripts/install-python-clients.sh)");
        return;
    }
    let (a, b) = (fronts(7, 6), fronts(11, 6));
    // Probes: every cell centre of the coordinates' grid, and past its ends.
    let axis = |f: fn(&Point) -> f64| {
        let mut v: Vec<f64> = a.iter().chain(&b).flatten().map(f).collect();
        v.sort_by(f64::total_cmp);
        v.dedup();
        let mut mids: Vec<f64> = v.windows(2).map(|w| (w[0] + w[1]) / 2.0).collect();
        mids.extend([v[0] - 1.0, v[v.len() - 1] + 1.0]);
        mids.extend(v); // on the points' own coordinates too (closed edges)
        mids
    };
    let probes: Vec<Point> =
        axis(|p| p.x).into_iter().flat_map(|x| axis(|p| p.y).into_iter().map(move |y| Point { x, y })).collect();
    let spec = serde_json::json!({
        "a": as_json(&a), "b": as_json(&b), "reference": [REFERENCE.x, REFERENCE.y],
        "probes": probes.iter().map(|p| vec![p.x, p.y]).collect::<Vec<_>>(),
    });
    let o =
        Command::new(&py).arg(root().join("tests/python/moocore_oracle.py")).arg(spec.to_string()).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let oracle: Value = serde_json::from_slice(&o.stdout).unwrap();
    eprintln!("moocore {}", oracle["version"]);

    for (fronts, key) in [(&a, "hv_a"), (&b, "hv_b")] {
        for (f, want) in fronts.iter().zip(oracle[key].as_array().unwrap()) {
            let got = pareto::hypervolume(f, REFERENCE);
            assert!((got - want.as_f64().unwrap()).abs() < 1e-9, "{key}: {got} vs {want}");
        }
    }
    for k in 1..=a.len() {
        let mut want: Vec<(f64, f64)> = oracle["surfaces_a"][k.to_string()]
            .as_array()
            .map(|v| v.iter().map(|p| (p[0].as_f64().unwrap(), p[1].as_f64().unwrap())).collect())
            .unwrap_or_default();
        want.sort_by(|p, q| p.0.total_cmp(&q.0));
        let got: Vec<(f64, f64)> = pareto::attainment(&a, k).iter().map(|p| (p.x, p.y)).collect();
        assert_eq!(got, want, "level {k}");
    }
    // moocore counts sets (as many on each side); ours is the share.
    let rects = eaf::difference(&a, &b);
    let n = a.len() as f64;
    let mut nonzero = 0;
    for (z, want) in probes.iter().zip(oracle["eafdiff"].as_array().unwrap()) {
        let want = want.as_f64().unwrap();
        let inside = rects.iter().find(|r| r.x_lo <= z.x && z.x < r.x_hi && r.y_lo <= z.y && z.y < r.y_hi);
        let got = inside.map_or(0.0, |r| r.diff) * n;
        assert!((got - want).abs() < 1e-9, "at ({}, {}): {got} vs moocore {want}", z.x, z.y);
        assert!((eaf::difference_at(&a, &b, *z) * n - want).abs() < 1e-9);
        nonzero += usize::from(want != 0.0);
    }
    assert!(nonzero > 20, "the fronts differ in many places: {nonzero} probes");
}
