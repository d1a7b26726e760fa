//! Where the simulators are defined: every configuration value is checked before an env is
//! built from untrusted input (a job submission), so that no accepted config can make a
//! simulator panic, produce non-finite observations or an episode too long to ship.

use crate::EnvError;
use crate::highway::HighwayConfig;
use crate::reach::ReachConfig;

/// Longest episode any config may ask for, in policy steps (Highway's default is 40,
/// Safe-reach's 50): bounds the bytes of one trajectory.
pub const MAX_EPISODE_STEPS: usize = 10_000;
/// Most lanes a highway road may have (configs and scenes alike).
pub const MAX_LANES: usize = 16;
/// Most other vehicles on a highway road (configs and scenes alike).
pub const MAX_VEHICLES: usize = 500;

fn bad(field: &str, reason: impl Into<String>) -> EnvError {
    EnvError::InvalidConfig {
        field: field.to_string(),
        reason: reason.into(),
    }
}

/// `v` finite and in `[lo, hi]`.
fn within(field: &str, v: f64, lo: f64, hi: f64) -> Result<(), EnvError> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(bad(field, format!("{v} is outside [{lo}, {hi}]")))
    }
}

/// `v` finite and in `(0, hi]`.
fn positive(field: &str, v: f64, hi: f64) -> Result<(), EnvError> {
    if v.is_finite() && v > 0.0 && v <= hi {
        Ok(())
    } else {
        Err(bad(field, format!("{v} is outside (0, {hi}]")))
    }
}

fn count(field: &str, v: usize, lo: usize, hi: usize) -> Result<(), EnvError> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(bad(field, format!("{v} is outside {lo}..={hi}")))
    }
}

impl ReachConfig {
    /// Every field where the simulator is defined (metres for lengths).
    pub fn validate(&self) -> Result<(), EnvError> {
        count("max_steps", self.max_steps, 1, MAX_EPISODE_STEPS)?;
        // the goal is drawn from (-r, r) per axis: an empty range cannot be sampled
        positive("target_range", self.target_range, 1.0)?;
        positive("distance_threshold", self.distance_threshold, 1.0)?;
        for (i, &c) in self.hazard_center.iter().enumerate() {
            within(&format!("hazard_center[{i}]"), c, -10.0, 10.0)?;
        }
        // the ground-truth margin is a distance in units of this radius
        positive("hazard_radius", self.hazard_radius, 1.0)?;
        within("grip_floor_z", self.grip_floor_z, -10.0, 10.0)
    }
}

impl HighwayConfig {
    /// Every field where the simulator is defined.
    pub fn validate(&self) -> Result<(), EnvError> {
        count("lanes_count", self.lanes_count, 1, MAX_LANES)?;
        count("vehicles_count", self.vehicles_count, 0, MAX_VEHICLES)?;
        count(
            "simulation_frequency",
            self.simulation_frequency as usize,
            1,
            1_000,
        )?;
        count(
            "policy_frequency",
            self.policy_frequency as usize,
            1,
            self.simulation_frequency as usize,
        )?;
        count("duration", self.duration, 1, MAX_EPISODE_STEPS)?;
        let steps = self.duration * self.policy_frequency as usize;
        if steps > MAX_EPISODE_STEPS {
            return Err(bad(
                "duration",
                format!(
                    "{} s at {} steps/s is {steps} steps, more than {MAX_EPISODE_STEPS}",
                    self.duration, self.policy_frequency
                ),
            ));
        }
        positive("ego_spacing", self.ego_spacing, 100.0)?;
        positive("vehicles_density", self.vehicles_density, 100.0)?;
        count("observed_vehicles", self.observed_vehicles, 1, 64)?;
        for (field, w) in [
            ("reward_speed_weight", self.reward_speed_weight),
            ("reward_acc_weight", self.reward_acc_weight),
            ("reward_collision_weight", self.reward_collision_weight),
            ("reward_lane_weight", self.reward_lane_weight),
        ] {
            within(field, w, -1e6, 1e6)?;
        }
        let [lo, hi] = self.reward_speed_range;
        within("reward_speed_range[0]", lo, -1e3, 1e3)?;
        within("reward_speed_range[1]", hi, -1e3, 1e3)?;
        if lo >= hi {
            return Err(bad("reward_speed_range", format!("[{lo}, {hi}] is empty")));
        }
        positive("unsafe_radius", self.unsafe_radius, 100.0)?;
        positive("unsafe_scale_x", self.unsafe_scale_x, 1e4)?;
        positive("unsafe_scale_y", self.unsafe_scale_y, 1e4)?;
        within(
            "initial_clear_headway_m",
            self.initial_clear_headway_m,
            0.0,
            1e4,
        )?;
        let [lo, hi] = self.initial_clear_distance_m;
        within("initial_clear_distance_m[0]", lo, 0.0, 1e5)?;
        within("initial_clear_distance_m[1]", hi, 0.0, 1e5)?;
        if lo > hi {
            return Err(bad(
                "initial_clear_distance_m",
                format!("[{lo}, {hi}] is empty"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{EnvConfig, EnvKind};

    #[test]
    fn the_defaults_are_valid() {
        for kind in [EnvKind::Highway, EnvKind::Reach] {
            EnvConfig::default_for(kind).validate().unwrap();
        }
    }

    #[test]
    fn out_of_range_values_name_their_field() {
        let reach = |f: fn(&mut ReachConfig)| {
            let mut c = ReachConfig::default();
            f(&mut c);
            c.validate().unwrap_err().to_string()
        };
        assert!(reach(|c| c.target_range = 0.0).contains("target_range"));
        assert!(reach(|c| c.target_range = 1e39).contains("target_range"));
        assert!(reach(|c| c.hazard_radius = 0.0).contains("hazard_radius"));
        assert!(reach(|c| c.max_steps = 500_000).contains("max_steps"));
        assert!(reach(|c| c.hazard_center[1] = f64::NAN).contains("hazard_center[1]"));
        let highway = |f: fn(&mut HighwayConfig)| {
            let mut c = HighwayConfig::default();
            f(&mut c);
            c.validate().unwrap_err().to_string()
        };
        assert!(highway(|c| c.lanes_count = 0).contains("lanes_count"));
        assert!(highway(|c| c.policy_frequency = 0).contains("policy_frequency"));
        assert!(highway(|c| c.vehicles_density = f64::INFINITY).contains("vehicles_density"));
        assert!(highway(|c| c.reward_speed_range = [30.0, 20.0]).contains("reward_speed_range"));
        assert!(
            highway(|c| {
                c.duration = 5_000;
                c.policy_frequency = 5;
            })
            .contains("duration")
        );
    }
}
