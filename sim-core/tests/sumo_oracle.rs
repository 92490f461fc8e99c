//! SUMO as the oracle for the IDM step (spec section 2).
//!
//! `tests/sumo/idm_oracle.py` runs a leader/follower scenario in SUMO itself
//! (through libsumo) and prints every step. Here sim-core's IDM drives its
//! own follower behind SUMO's leader, from SUMO's initial state, and must
//! agree with SUMO's follower in position, speed and acceleration at every
//! step. The follower is never reset to SUMO's state, so errors would add up.
//!
//! The Python interpreter is `$SUMO_PYTHON`, else the workspace's
//! `.venv-sumo` (made by `scripts/install-sumo.sh`), else `python3`. Without
//! SUMO the test is skipped with a message, except under `CI=true`, where it
//! fails.

use std::path::{Path, PathBuf};
use std::process::Command;

use sim_core::config::IdmConfig;
use sim_core::idm::{Idm, Leader};

const TOLERANCE: f64 = 1e-6;
const STEPS: usize = 400;

#[derive(Debug)]
struct Row {
    leader_pos: f64,
    leader_speed: f64,
    follower_pos: f64,
    follower_speed: f64,
    follower_accel: f64,
}

fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("SUMO_PYTHON") {
        return p.into();
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv-sumo/bin/python");
    if venv.exists() {
        return venv;
    }
    "python3".into()
}

/// SUMO's trace of `case`, or `None` (test skipped) when SUMO is missing
/// outside CI.
fn sumo_trace(case: u32) -> Option<Vec<Row>> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/sumo/idm_oracle.py");
    let py = python();
    let out = Command::new(&py).arg(&script).arg(case.to_string()).arg(STEPS.to_string()).output();
    let failure = match out {
        Ok(o) if o.status.success() => {
            let text = String::from_utf8(o.stdout).expect("oracle prints UTF-8");
            return Some(text.lines().skip(1).map(parse).collect());
        }
        Ok(o) => format!("{} failed: {}", py.display(), String::from_utf8_lossy(&o.stderr)),
        Err(e) => format!("cannot run {}: {e}", py.display()),
    };
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("SUMO oracle unavailable under CI=true: {failure}");
    }
    eprintln!("SKIPPED: SUMO oracle unavailable (run scripts/install-sumo.sh): {failure}");
    None
}

fn parse(line: &str) -> Row {
    let f: Vec<f64> = line.split(',').skip(1).map(|x| x.parse().expect("oracle prints numbers")).collect();
    Row { leader_pos: f[0], leader_speed: f[1], follower_pos: f[2], follower_speed: f[3], follower_accel: f[4] }
}

/// Follows SUMO's leader with sim-core's IDM and compares every step;
/// returns the follower's lowest acceleration, to show the case's severity.
fn compare(case: u32) -> Option<f64> {
    let rows = sumo_trace(case)?;
    assert_eq!(rows.len(), STEPS, "oracle printed {} rows", rows.len());
    let idm = Idm::new(&IdmConfig::default(), 0.1);
    let (v0, headway, length) = (29.06, 1.0, 5.0);
    let (mut pos, mut v) = (rows[0].follower_pos, rows[0].follower_speed);
    let mut min_accel = f64::INFINITY;
    for (k, w) in rows.windows(2).enumerate() {
        let (now, next) = (&w[0], &w[1]);
        let leader = Leader { gap: now.leader_pos - length - pos, speed: now.leader_speed };
        let v_next = idm.next_speed(v, v0, headway, Some(leader));
        let accel = (v_next - v) / 0.1;
        pos += v_next * 0.1;
        v = v_next;
        min_accel = min_accel.min(accel);
        let ctx = format!("case {case}, step {}", k + 1);
        assert!((pos - next.follower_pos).abs() < TOLERANCE, "{ctx}: pos {pos} vs SUMO {}", next.follower_pos);
        assert!((v - next.follower_speed).abs() < TOLERANCE, "{ctx}: speed {v} vs SUMO {}", next.follower_speed);
        assert!(
            (accel - next.follower_accel).abs() < TOLERANCE,
            "{ctx}: accel {accel} vs SUMO {}",
            next.follower_accel
        );
    }
    Some(min_accel)
}

#[test]
fn leader_brakes_at_3_from_29_to_15() {
    if let Some(min_accel) = compare(1) {
        // A comfortable braking: the follower never needs its emergency range.
        assert!(min_accel > -4.5, "{min_accel}");
    }
}

#[test]
fn leader_brakes_at_8_to_standstill() {
    if let Some(min_accel) = compare(2) {
        // Harder than b: the follower must use emergency braking, capped at 9.
        assert!((-9.0..-4.5).contains(&min_accel), "{min_accel}");
    }
}
