//! Scripted scenarios for [`MergeEnv`], each checked against values worked
//! out by hand: outcomes, the junction rule, merge sides, reward parts,
//! timeouts, determinism and serialisation.

use crate::config::EnvConfig;
use crate::env::MergeEnv;
use crate::metrics::MergeSide;
use crate::reward::Outcome;
use crate::traffic::Vehicle;

/// No random traffic, no fill, no buffer, merger at exactly `v` m/s.
fn quiet(v: f64) -> EnvConfig {
    let mut cfg = EnvConfig::default();
    cfg.traffic.spawn_probability = 0.0;
    cfg.episode.fill_time = 0.0;
    cfg.episode.buffer_time = 0.0;
    cfg.merger.initial_speed_range = [v, v];
    cfg
}

/// A main-road vehicle cruising at its own desired speed `v`.
fn cruiser(id: u64, d: f64, v: f64) -> Vehicle {
    Vehicle { id, d, v, a: 0.0, v0: v, headway: 1.0 }
}

fn env_with(cfg: EnvConfig, road: Vec<Vehicle>) -> MergeEnv {
    let mut env = MergeEnv::new(cfg, 3).unwrap();
    env.traffic_mut().set_vehicles(road);
    env
}

#[test]
fn merging_into_a_big_gap_succeeds_at_d_minus_100() {
    // p1 starts 90 m ahead, f1 90 m behind, everyone at 25 m/s: the merger
    // sits in the middle of a 170 m gap and moves 2.5 m per step.
    let mut env = env_with(quiet(25.0), vec![cruiser(0, 10.0, 25.0), cruiser(1, 190.0, 25.0)]);
    let obs = env.reset();
    assert_eq!((obs.m.d, obs.m.v, obs.m.a), (100.0, 25.0, 0.0));
    assert_eq!((obs.p1.id, obs.f1.id), (Some(0), Some(1)));
    let mut last = None;
    for k in 1..=80 {
        let r = env.step(0.0);
        assert_eq!(r.obs.m.d, 100.0 - 2.5 * k as f64);
        // Nearly centred and at nearly the neighbours' speed (f1 brakes a
        // little for p1, 175 m ahead of it): a tiny midway penalty.
        let (gf, gb) = (r.obs.gap_front(5.0), r.obs.gap_back(5.0));
        let w = (gf - gb).abs() / (gf + gb) + ((r.obs.p1.v + r.obs.f1.v) / 2.0 - 25.0).abs() / 5.0;
        let want = if r.obs.m.d <= 0.0 { -0.015 * w } else { 0.0 };
        assert!((r.reward.merge - want).abs() < 1e-15 && want > -1e-3);
        last = Some(r);
        if r.outcome.is_some() {
            break;
        }
    }
    let r = last.unwrap();
    assert_eq!(r.outcome, Some(Outcome::Success));
    assert_eq!(r.obs.m.d, -100.0);
    assert_eq!(r.reward.terminal, 1.0);
    let e = r.episode.unwrap();
    assert_eq!((e.steps, e.merge, e.order_changes), (80, Some(MergeSide::Ahead), 0));
    assert_eq!((e.mean_abs_jerk, e.mean_abs_accel, e.mean_speed), (0.0, 0.0, 25.0));
    assert!(!env.in_episode());
}

#[test]
fn full_braking_from_the_start_ends_in_stop() {
    // Real traffic. v_k = 25 - 0.45 k reaches 0 at step 56; the distance
    // covered is 0.1 * (56 * 25 - 0.45 * 55 * 56 / 2) = 70.7 m, so the stop
    // happens on the ramp at d = 29.3, where no collision is possible.
    let mut cfg = EnvConfig::default();
    cfg.merger.initial_speed_range = [25.0, 25.0];
    let mut env = MergeEnv::new(cfg, 11).unwrap();
    env.reset();
    let mut steps = 0;
    let r = loop {
        steps += 1;
        let r = env.step(-100.0); // clipped to a_min = -4.5
        if r.outcome.is_some() {
            break r;
        }
    };
    assert_eq!(steps, 56);
    assert_eq!(r.outcome, Some(Outcome::Stop));
    assert_eq!(r.reward.terminal, -0.5);
    assert!((r.obs.m.d - 29.3).abs() < 1e-9, "{}", r.obs.m.d);
    assert_eq!(r.obs.m.a, -4.5);
    assert_eq!(r.episode.unwrap().merge, None);
}

#[test]
fn a_gap_below_the_collision_gap_is_a_collision_once_in_the_junction() {
    // A vehicle 1 m behind the merger's projection, same speed. On the ramp
    // (d > 10) nothing happens; the first step that ends with d <= 10 is a
    // collision. Steps end at 97.5, ..., 12.5, 10.0: the 36th step.
    let mut env = env_with(quiet(25.0), vec![cruiser(0, 106.0, 25.0)]);
    env.reset();
    for _ in 0..35 {
        let r = env.step(0.0);
        assert_eq!(r.outcome, None);
        // Cruising at v0 on a free road: SUMO's free term gives -1.6e-9.
        assert!(r.obs.f1.a > -1e-8, "no reaction before the junction");
    }
    let r = env.step(0.0);
    assert_eq!(r.obs.m.d, 10.0);
    assert_eq!(r.outcome, Some(Outcome::Collision));
    assert_eq!(r.reward.terminal, -1.0);
    assert!(r.obs.gap_back(5.0) < 2.5);
}

#[test]
fn main_road_vehicles_yield_to_the_merger_in_the_junction_and_pay_braking() {
    // f1 is 30 m behind the projection at the same speed: a free road until
    // the merger reaches the junction, then the merger is its leader.
    let mut env = env_with(quiet(25.0), vec![cruiser(0, 135.0, 25.0)]);
    env.reset();
    let mut d = 100.0;
    loop {
        let r = env.step(0.0);
        let in_junction_before = d <= 10.0;
        d = r.obs.m.d;
        if in_junction_before {
            // Leader = merger at gap 30 - 5 = 25 m, same speed: IDM braking.
            assert!(r.obs.f1.a < 0.0);
            let want = -0.015 * r.obs.f1.a.abs() / 4.5;
            assert!((r.reward.braking - want).abs() < 1e-15);
            break;
        }
        assert!(r.obs.f1.a > -1e-8);
    }
}

#[test]
fn slowing_to_let_f1_pass_merges_behind_with_one_order_change() {
    // f1 starts 3 m behind at 25 m/s; the merger brakes to 18 m/s, lets it
    // pass on the ramp, and follows it onto the main road.
    let mut env = env_with(quiet(25.0), vec![cruiser(0, 108.0, 25.0)]);
    let mut v = env.reset().m.v;
    let mut order_flips = 0;
    let e = loop {
        let r = env.step(if v > 18.0 { -4.5 } else { 0.0 });
        v = r.obs.m.v;
        if r.obs.p1.id == Some(0) && order_flips == 0 {
            order_flips += 1;
            assert_eq!(r.obs.f1.id, None, "the flip makes f1 the leader p1");
        }
        if let Some(e) = r.episode {
            break e;
        }
    };
    assert_eq!(order_flips, 1);
    assert_eq!(e.outcome, Outcome::Success);
    assert_eq!((e.merge, e.order_changes), (Some(MergeSide::Behind), 1));
}

#[test]
fn jerk_reward_and_metric_by_hand() {
    let mut cfg = quiet(25.0);
    cfg.reward.w_j = 0.015;
    let mut env = env_with(cfg, vec![]);
    env.reset();
    // a: 1, -1, -1 -> jerk 10, -20, 0 -> r_j = -0.015 * |j| / 3.
    let r: Vec<_> = [1.0, -1.0, -1.0].iter().map(|&a| env.step(a).reward.jerk).collect();
    assert!((r[0] - -0.05).abs() < 1e-15 && (r[1] - -0.1).abs() < 1e-15 && r[2] == 0.0, "{r:?}");
}

#[test]
fn an_episode_is_truncated_at_max_steps_as_a_timeout() {
    let mut cfg = quiet(25.0);
    cfg.episode.max_steps = 10;
    let mut env = env_with(cfg, vec![]);
    env.reset();
    for _ in 0..9 {
        assert_eq!(env.step(0.0).outcome, None);
    }
    let r = env.step(0.0);
    assert_eq!(r.outcome, Some(Outcome::Timeout));
    assert!(!Outcome::Timeout.is_terminal());
    assert_eq!(r.reward.terminal, 0.0);
    assert_eq!(r.episode.unwrap().steps, 10);
}

#[test]
fn the_first_reset_fills_the_road_and_each_reset_runs_the_buffer() {
    let mut env = MergeEnv::new(EnvConfig::default(), 5).unwrap();
    env.reset();
    assert_eq!(env.traffic().stats().steps, 1300);
    // 0.5 veh/s at ~25 m/s for 130 s: some 20 vehicles on 1 km of road.
    let n = env.traffic().vehicles().len();
    assert!((8..=40).contains(&n), "{n} vehicles");
    env.reset();
    assert_eq!(env.traffic().stats().steps, 1400);
}

#[test]
fn traces_record_every_step_of_the_episode() {
    let mut env = MergeEnv::new(quiet(25.0), 1).unwrap();
    env.set_trace(true);
    env.reset();
    env.step(1.0);
    env.step(1.0);
    let t = env.trace().unwrap();
    assert_eq!(t.len(), 3);
    assert_eq!((t[0].t, t[0].m.d, t[0].m.v), (0.0, 100.0, 25.0));
    assert!((t[2].t - 0.2).abs() < 1e-12);
    assert_eq!((t[1].m.a, t[1].jerk, t[2].jerk), (1.0, 10.0, 0.0));
    assert_eq!(t[1].f1.d, t[1].m.d + 200.0, "virtual follower");
    assert_eq!(t[2].to_array()[1], t[2].m.d);
}

/// Runs `n` steps with a deterministic, state-dependent policy.
fn drive(env: &mut MergeEnv, n: usize) -> Vec<crate::env::StepResult> {
    let mut out = Vec::with_capacity(n);
    if !env.in_episode() {
        env.reset();
    }
    for k in 0..n {
        let r = env.step(((k % 13) as f64 - 6.0) * 0.7);
        out.push(r);
        if r.outcome.is_some() {
            env.reset();
        }
    }
    out
}

#[test]
fn same_seed_same_trajectory_different_seed_different() {
    let mut a = MergeEnv::new(EnvConfig::default(), 9).unwrap();
    let mut b = MergeEnv::new(EnvConfig::default(), 9).unwrap();
    let mut c = MergeEnv::new(EnvConfig::default(), 10).unwrap();
    let (ra, rb, rc) = (drive(&mut a, 5000), drive(&mut b, 5000), drive(&mut c, 5000));
    assert_eq!(ra, rb);
    assert_eq!(a, b);
    assert_ne!(ra, rc);
}

#[test]
fn a_serde_round_trip_mid_episode_continues_bit_identically() {
    let mut env = MergeEnv::new(EnvConfig::default(), 21).unwrap();
    env.set_trace(true);
    drive(&mut env, 1234);
    assert!(env.in_episode(), "snapshot must be taken mid-episode");
    let json = serde_json::to_string(&env).unwrap();
    let mut restored: MergeEnv = serde_json::from_str(&json).unwrap();
    assert_eq!(restored, env);
    assert_eq!(drive(&mut restored, 20_000), drive(&mut env, 20_000));
    assert_eq!(restored, env);
}

#[test]
fn traced_neighbours_are_the_vehicles_of_the_merge_followed_through_the_episode() {
    use crate::trace::{F1, F2, P1, P2};
    let (mut merged, mut passed) = (0, 0);
    // Flat out, gently, or braking hard and then flat out (merging behind).
    let policies: [fn(usize) -> f64; 3] = [|_| 2.0, |_| 0.5, |k| if k < 40 { -3.0 } else { 2.0 }];
    for (seed, policy) in (0..12).flat_map(|s| policies.map(|p| (s, p))) {
        let mut env = MergeEnv::new(EnvConfig::default(), seed).unwrap();
        env.set_trace(true);
        let mut obs = vec![env.reset()];
        let mut cars = vec![env.traffic().vehicles().to_vec()];
        loop {
            let r = env.step(policy(obs.len()));
            obs.push(r.obs);
            cars.push(env.traffic().vehicles().to_vec());
            if r.outcome.is_some() {
                break;
            }
        }
        let t = env.trace().unwrap();
        assert_eq!(t.len(), obs.len());
        let Some(k) = env.trace_merge_row() else { continue };
        merged += 1;
        assert!(obs[k].m.d <= 0.0 && obs[k - 1].m.d > 0.0, "the first step at or past the merge point");
        type Slot = fn(&crate::trace::TraceRow) -> crate::trace::TracePoint;
        let slots: [(Option<u64>, Slot); 4] =
            [(obs[k].p1.id, |r| r.p1), (obs[k].p2.id, |r| r.p2), (obs[k].f1.id, |r| r.f1), (obs[k].f2.id, |r| r.f2)];
        for ((id, get), bit) in slots.into_iter().zip([P1, P2, F1, F2]) {
            for (i, row) in t.iter().enumerate() {
                let on_road = id.and_then(|id| cars[i].iter().find(|v| v.id == id));
                assert_eq!(row.absent & bit != 0, id.is_some() && on_road.is_none(), "seed {seed}, row {i}");
                let want = match on_road {
                    Some(v) => (v.d, v.v, v.a),
                    None => {
                        // Virtual at the merge, or off the road: as sensed.
                        let p = get(&crate::trace::TraceRow::new(row.t, &obs[i], row.jerk));
                        (p.d, p.v, p.a)
                    }
                };
                assert_eq!((get(row).d, get(row).v, get(row).a), want, "seed {seed}, row {i}");
            }
        }
        // Nearest-at-each-step would have shown another vehicle early on.
        passed += usize::from((0..k).any(|i| obs[i].p1.id != obs[k].p1.id || obs[i].f1.id != obs[k].f1.id));
    }
    assert!(merged > 0 && passed > 0, "{merged} episodes merged, {passed} passed someone first");
}
