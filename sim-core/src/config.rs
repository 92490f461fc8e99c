//! Every number of the method (spec sections 1 to 6), in one validated
//! [`EnvConfig`]. `Default` is exactly the spec: the study's values plus the
//! ones the spec marks "(our choice)", each of which is a named field here.
//!
//! The config is plain data so that a sweep file can override any part of it
//! (`deny_unknown_fields` turns a typo into an error instead of a silent
//! default). [`EnvConfig::validate`] is the only gate: an env is never built
//! from a config it rejects.

use serde::{Deserialize, Serialize};

/// Why a config was rejected. `field` is the dotted path of the offending
/// value, e.g. `idm.a_max`, so the message points at the line to fix.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid env config: `{field}` = {value}: {reason}")]
pub struct ConfigError {
    /// Dotted path of the rejected field.
    pub field: &'static str,
    /// The rejected value, as written.
    pub value: String,
    /// What the value must satisfy.
    pub reason: &'static str,
}

/// The whole environment configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Simulation step for everything, s (spec 2: 0.1 s).
    pub dt: f64,
    /// Road geometry (spec 1).
    pub road: RoadConfig,
    /// Main-road car following (spec 2).
    pub idm: IdmConfig,
    /// Main-road traffic generation (spec 2).
    pub traffic: TrafficConfig,
    /// The merging vehicle (spec 3).
    pub merger: MergerConfig,
    /// Episode structure (spec 4).
    pub episode: EpisodeConfig,
    /// Sensing (spec 5).
    pub sensing: SensingConfig,
    /// Reward weights and terminal rewards (spec 6).
    pub reward: RewardConfig,
}

/// Road geometry; every position is `d`, the front bumper's distance to the
/// merge point (positive before it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RoadConfig {
    /// Where main-road vehicles enter, m (our choice: +600).
    pub entry_d: f64,
    /// Where main-road vehicles leave, m (our choice: -400).
    pub exit_d: f64,
    /// Start of the control zone on the ramp, m (+100).
    pub zone_start_d: f64,
    /// End of the control zone on the main road, m (-100).
    pub zone_end_d: f64,
    /// Junction area `d in (0, junction_length]`, m (our choice: 10).
    pub junction_length: f64,
    /// Length of every vehicle, m (5).
    pub vehicle_length: f64,
}

/// IDM parameters, SUMO's defaults (spec 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdmConfig {
    /// Maximum acceleration, m/s² (2.6).
    pub a_max: f64,
    /// Comfortable (normal) deceleration, m/s² (4.5).
    pub b: f64,
    /// Emergency deceleration, m/s² (9).
    pub emergency_decel: f64,
    /// Acceleration exponent (4).
    pub delta: f64,
    /// Minimum gap, m (2.5).
    pub s0: f64,
    /// Per-vehicle headway range, s (our choice: uniform in [0.8, 1.2]).
    pub headway_range: [f64; 2],
}

/// Traffic generation and desired speeds (spec 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrafficConfig {
    /// Speed limit, m/s (29.06, 65 mph).
    pub v_limit: f64,
    /// Mean of the desired-speed factor `g` (1).
    pub speed_factor_mean: f64,
    /// Standard deviation of `g` (0.1).
    pub speed_factor_std: f64,
    /// `g` is clipped to this range ([0.8, 1.2]).
    pub speed_factor_range: [f64; 2],
    /// An insertion is tried every this many seconds (1).
    pub spawn_period: f64,
    /// Probability that a try inserts a vehicle (0.5).
    pub spawn_probability: f64,
}

/// The merging vehicle (spec 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MergerConfig {
    /// Lowest commanded acceleration, m/s² (-4.5).
    pub a_min: f64,
    /// Highest commanded acceleration, m/s² (+2.6).
    pub a_max: f64,
    /// Initial speed range, m/s ([22.35, 26.82], 50 to 60 mph).
    pub initial_speed_range: [f64; 2],
}

/// Episode structure (spec 4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpisodeConfig {
    /// Traffic-only time before the first episode of a run, s (our choice: 120).
    pub fill_time: f64,
    /// Traffic-only time before every episode, s (10).
    pub buffer_time: f64,
    /// Control steps after which an episode is truncated (our choice: 1000).
    pub max_steps: u32,
    /// A bumper-to-bumper gap below this is a collision, m (2.5).
    pub collision_gap: f64,
}

/// Sensing and the network's view of the state (spec 5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensingConfig {
    /// Sensing radius; also where virtual vehicles are placed, m (200).
    pub radius: f64,
    /// Normalisation of the merging vehicle's `d` for the network (our
    /// choice: d_m / 100; neighbours are relative to it, over `radius`).
    pub d_scale: f64,
    /// Normalisation of speeds for the network (our choice: v / 29.06).
    pub v_scale: f64,
    /// Normalisation of the acceleration for the network (our choice: a / 4.5).
    pub a_scale: f64,
}

/// Reward weights (spec 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Merge-midway weight (0.015).
    pub w_m: f64,
    /// Braking-caused weight (0.015).
    pub w_b: f64,
    /// Jerk weight, the swept parameter (0 to 0.015; default 0).
    pub w_j: f64,
    /// Speed-difference normaliser, m/s (5).
    pub dv_max: f64,
    /// Jerk normaliser, m/s³ (3).
    pub j_max: f64,
    /// Reward on success (+1).
    pub success: f64,
    /// Reward on a collision (-1).
    pub collision: f64,
    /// Reward on a stop (-0.5).
    pub stop: f64,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            dt: 0.1,
            road: RoadConfig::default(),
            idm: IdmConfig::default(),
            traffic: TrafficConfig::default(),
            merger: MergerConfig::default(),
            episode: EpisodeConfig::default(),
            sensing: SensingConfig::default(),
            reward: RewardConfig::default(),
        }
    }
}

impl Default for RoadConfig {
    fn default() -> Self {
        Self {
            entry_d: 600.0,
            exit_d: -400.0,
            zone_start_d: 100.0,
            zone_end_d: -100.0,
            junction_length: 10.0,
            vehicle_length: 5.0,
        }
    }
}

impl Default for IdmConfig {
    fn default() -> Self {
        Self { a_max: 2.6, b: 4.5, emergency_decel: 9.0, delta: 4.0, s0: 2.5, headway_range: [0.8, 1.2] }
    }
}

impl Default for TrafficConfig {
    fn default() -> Self {
        Self {
            v_limit: 29.06,
            speed_factor_mean: 1.0,
            speed_factor_std: 0.1,
            speed_factor_range: [0.8, 1.2],
            spawn_period: 1.0,
            spawn_probability: 0.5,
        }
    }
}

impl Default for MergerConfig {
    fn default() -> Self {
        Self { a_min: -4.5, a_max: 2.6, initial_speed_range: [22.35, 26.82] }
    }
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self { fill_time: 120.0, buffer_time: 10.0, max_steps: 1000, collision_gap: 2.5 }
    }
}

impl Default for SensingConfig {
    fn default() -> Self {
        Self { radius: 200.0, d_scale: 100.0, v_scale: 29.06, a_scale: 4.5 }
    }
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self { w_m: 0.015, w_b: 0.015, w_j: 0.0, dv_max: 5.0, j_max: 3.0, success: 1.0, collision: -1.0, stop: -0.5 }
    }
}

/// A small checker that stops at the first rejected field.
struct Check;

impl Check {
    fn finite(field: &'static str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(err(field, v, "must be a finite number"))
        }
    }

    fn positive(field: &'static str, v: f64) -> Result<f64, ConfigError> {
        if Self::finite(field, v)? > 0.0 {
            Ok(v)
        } else {
            Err(err(field, v, "must be greater than zero"))
        }
    }

    fn non_negative(field: &'static str, v: f64) -> Result<f64, ConfigError> {
        if Self::finite(field, v)? >= 0.0 {
            Ok(v)
        } else {
            Err(err(field, v, "must not be negative"))
        }
    }

    fn range(field: &'static str, r: [f64; 2]) -> Result<[f64; 2], ConfigError> {
        Self::finite(field, r[0])?;
        Self::finite(field, r[1])?;
        if r[0] <= r[1] {
            Ok(r)
        } else {
            Err(err(field, format!("{r:?}"), "range is empty (low > high)"))
        }
    }

    fn whole_steps(field: &'static str, t: f64, dt: f64) -> Result<(), ConfigError> {
        let n = t / dt;
        if (n - n.round()).abs() < 1e-6 && n.round() < u32::MAX as f64 {
            Ok(())
        } else {
            Err(err(field, t, "must be a whole number of time steps `dt`"))
        }
    }
}

fn err(field: &'static str, value: impl ToString, reason: &'static str) -> ConfigError {
    ConfigError { field, value: value.to_string(), reason }
}

impl EnvConfig {
    /// Checks every field and the relations between them. The first problem
    /// found is returned; a config that passes never makes the env panic.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let dt = Check::positive("dt", self.dt)?;
        if dt > 1.0 {
            return Err(err("dt", dt, "must be at most 1 s"));
        }
        self.validate_road()?;
        self.validate_idm()?;
        self.validate_traffic(dt)?;
        self.validate_merger_and_episode(dt)?;
        self.validate_sensing_and_reward()
    }

    /// The road and the control zone, which the sensing radius must fit
    /// beside.
    fn validate_road(&self) -> Result<(), ConfigError> {
        let r = &self.road;
        let len = Check::positive("road.vehicle_length", r.vehicle_length)?;
        Check::non_negative("road.junction_length", r.junction_length)?;
        let start = Check::positive("road.zone_start_d", r.zone_start_d)?;
        let end = Check::finite("road.zone_end_d", r.zone_end_d)?;
        if end >= 0.0 {
            return Err(err("road.zone_end_d", end, "must be after the merge point (< 0)"));
        }
        if r.junction_length > start {
            return Err(err(
                "road.junction_length",
                r.junction_length,
                "junction area must lie inside the control zone",
            ));
        }
        let entry = Check::finite("road.entry_d", r.entry_d)?;
        let exit = Check::finite("road.exit_d", r.exit_d)?;
        let radius = Check::positive("sensing.radius", self.sensing.radius)?;
        // Spec 1: the road must extend past the sensing radius on both sides
        // of the control zone, or virtual vehicles would replace real ones.
        if entry < start + radius {
            return Err(err(
                "road.entry_d",
                entry,
                "road must start at least `sensing.radius` before the control zone",
            ));
        }
        if exit > end - radius {
            return Err(err("road.exit_d", exit, "road must end at least `sensing.radius` after the control zone"));
        }
        if entry - exit < 2.0 * len {
            return Err(err("road.entry_d", entry, "road is shorter than two vehicles"));
        }
        Ok(())
    }

    fn validate_idm(&self) -> Result<(), ConfigError> {
        let i = &self.idm;
        Check::positive("idm.a_max", i.a_max)?;
        let b = Check::positive("idm.b", i.b)?;
        if Check::finite("idm.emergency_decel", i.emergency_decel)? < b {
            return Err(err(
                "idm.emergency_decel",
                i.emergency_decel,
                "must be at least the normal deceleration `idm.b`",
            ));
        }
        Check::positive("idm.delta", i.delta)?;
        Check::non_negative("idm.s0", i.s0)?;
        let h = Check::range("idm.headway_range", i.headway_range)?;
        Check::positive("idm.headway_range", h[0])?;
        Ok(())
    }

    fn validate_traffic(&self, dt: f64) -> Result<(), ConfigError> {
        let t = &self.traffic;
        Check::positive("traffic.v_limit", t.v_limit)?;
        Check::positive("traffic.speed_factor_mean", t.speed_factor_mean)?;
        Check::non_negative("traffic.speed_factor_std", t.speed_factor_std)?;
        let g = Check::range("traffic.speed_factor_range", t.speed_factor_range)?;
        Check::positive("traffic.speed_factor_range", g[0])?;
        let period = Check::positive("traffic.spawn_period", t.spawn_period)?;
        Check::whole_steps("traffic.spawn_period", period, dt)?;
        let p = Check::finite("traffic.spawn_probability", t.spawn_probability)?;
        if !(0.0..=1.0).contains(&p) {
            return Err(err("traffic.spawn_probability", p, "must be in [0, 1]"));
        }
        Ok(())
    }

    fn validate_merger_and_episode(&self, dt: f64) -> Result<(), ConfigError> {
        let m = &self.merger;
        if Check::finite("merger.a_min", m.a_min)? >= 0.0 {
            return Err(err("merger.a_min", m.a_min, "must be negative"));
        }
        Check::positive("merger.a_max", m.a_max)?;
        let v = Check::range("merger.initial_speed_range", m.initial_speed_range)?;
        Check::positive("merger.initial_speed_range", v[0])?;

        let e = &self.episode;
        Check::whole_steps("episode.fill_time", Check::non_negative("episode.fill_time", e.fill_time)?, dt)?;
        Check::whole_steps("episode.buffer_time", Check::non_negative("episode.buffer_time", e.buffer_time)?, dt)?;
        if e.max_steps == 0 {
            return Err(err("episode.max_steps", e.max_steps, "must be at least 1"));
        }
        Check::non_negative("episode.collision_gap", e.collision_gap)?;
        Ok(())
    }

    fn validate_sensing_and_reward(&self) -> Result<(), ConfigError> {
        let s = &self.sensing;
        Check::positive("sensing.d_scale", s.d_scale)?;
        Check::positive("sensing.v_scale", s.v_scale)?;
        Check::positive("sensing.a_scale", s.a_scale)?;

        let w = &self.reward;
        Check::non_negative("reward.w_m", w.w_m)?;
        Check::non_negative("reward.w_b", w.w_b)?;
        Check::non_negative("reward.w_j", w.w_j)?;
        Check::positive("reward.dv_max", w.dv_max)?;
        Check::positive("reward.j_max", w.j_max)?;
        Check::finite("reward.success", w.success)?;
        Check::finite("reward.collision", w.collision)?;
        Check::finite("reward.stop", w.stop)?;
        Ok(())
    }

    /// Number of simulation steps in `seconds` (validated to be whole).
    pub(crate) fn steps(&self, seconds: f64) -> u64 {
        (seconds / self.dt).round() as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_the_spec_and_valid() {
        let c = EnvConfig::default();
        c.validate().unwrap();
        assert_eq!(c.dt, 0.1);
        assert_eq!((c.road.entry_d, c.road.exit_d), (600.0, -400.0));
        assert_eq!((c.road.zone_start_d, c.road.zone_end_d), (100.0, -100.0));
        assert_eq!((c.idm.a_max, c.idm.b, c.idm.s0, c.idm.delta), (2.6, 4.5, 2.5, 4.0));
        assert_eq!(c.idm.emergency_decel, 9.0);
        assert_eq!(c.traffic.v_limit, 29.06);
        assert_eq!(c.merger.initial_speed_range, [22.35, 26.82]);
        assert_eq!((c.merger.a_min, c.merger.a_max), (-4.5, 2.6));
        assert_eq!((c.reward.w_m, c.reward.w_b, c.reward.dv_max, c.reward.j_max), (0.015, 0.015, 5.0, 3.0));
        assert_eq!((c.reward.success, c.reward.collision, c.reward.stop), (1.0, -1.0, -0.5));
        assert_eq!(c.episode.max_steps, 1000);
        assert_eq!(c.steps(c.episode.fill_time), 1200);
        assert_eq!(c.steps(c.episode.buffer_time), 100);
    }

    fn rejects(f: impl FnOnce(&mut EnvConfig), field: &str) {
        let mut c = EnvConfig::default();
        f(&mut c);
        let e = c.validate().expect_err("config should be rejected");
        assert_eq!(e.field, field, "{e}");
        assert!(e.to_string().contains(field));
    }

    #[test]
    fn rejects_bad_values_naming_the_field() {
        rejects(|c| c.dt = 0.0, "dt");
        rejects(|c| c.dt = f64::NAN, "dt");
        rejects(|c| c.road.vehicle_length = -5.0, "road.vehicle_length");
        rejects(|c| c.road.zone_start_d = 700.0, "road.entry_d");
        rejects(|c| c.road.zone_end_d = -300.0, "road.exit_d");
        rejects(|c| c.road.zone_end_d = 5.0, "road.zone_end_d");
        rejects(|c| c.road.junction_length = 150.0, "road.junction_length");
        rejects(|c| c.idm.a_max = f64::INFINITY, "idm.a_max");
        rejects(|c| c.idm.emergency_decel = 3.0, "idm.emergency_decel");
        rejects(|c| c.idm.headway_range = [1.2, 0.8], "idm.headway_range");
        rejects(|c| c.traffic.speed_factor_range = [1.2, 0.8], "traffic.speed_factor_range");
        rejects(|c| c.traffic.spawn_probability = 1.5, "traffic.spawn_probability");
        rejects(|c| c.traffic.spawn_period = 0.15, "traffic.spawn_period");
        rejects(|c| c.merger.a_min = 1.0, "merger.a_min");
        rejects(|c| c.merger.initial_speed_range = [30.0, 20.0], "merger.initial_speed_range");
        rejects(|c| c.episode.max_steps = 0, "episode.max_steps");
        rejects(|c| c.episode.buffer_time = -1.0, "episode.buffer_time");
        rejects(|c| c.reward.w_j = -0.001, "reward.w_j");
        rejects(|c| c.reward.w_j = f64::NAN, "reward.w_j");
        rejects(|c| c.sensing.radius = 0.0, "sensing.radius");
    }
}
