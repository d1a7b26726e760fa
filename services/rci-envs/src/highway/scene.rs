//! Scenes: the complete simulation state as JSON, to reproduce (and cross-check) a
//! highway-env rollout from any point.

use serde::{Deserialize, Serialize};

use super::sim::{self, Road, Sim, Veh};
use crate::EnvError;

/// Current scene format version.
pub const SCENE_VERSION: u32 = 1;

/// Largest magnitude of any vehicle number in a scene (metres, m/s, radians, seconds).
const MAX_SCENE_MAGNITUDE: f64 = 1e6;

fn scene_version() -> u32 {
    SCENE_VERSION
}
fn default_delta() -> f64 {
    sim::DEFAULT_DELTA
}
fn default_true() -> bool {
    true
}

/// Which class a vehicle has in highway-env.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VehicleKind {
    /// The controlled vehicle: a plain kinematic `Vehicle` (`ContinuousAction.vehicle_class`).
    Ego,
    /// Traffic: `IDMVehicle` (IDM longitudinal control, MOBIL lane changes).
    Idm,
}

/// The road: `RoadNetwork.straight_road_network(lanes_count, length=length,
/// speed_limit=speed_limit)` with lanes `lane_width` apart.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadSpec {
    /// Number of parallel lanes (lane 0 at y = 0, lane i at y = i * lane_width).
    pub lanes_count: usize,
    /// Lane width [m] (highway-env: `StraightLane.DEFAULT_WIDTH` = 4).
    pub lane_width: f64,
    /// Lane length [m] (highway-env: 10000).
    pub length: f64,
    /// Speed limit of every lane [m/s] (highway-v0: 30); IDM target speeds are clipped to it.
    pub speed_limit: f64,
}

impl Default for RoadSpec {
    fn default() -> Self {
        Self {
            lanes_count: 4,
            lane_width: sim::DEFAULT_LANE_WIDTH,
            length: 10000.0,
            speed_limit: 30.0,
        }
    }
}

/// One vehicle of a scene. IDM-only fields are ignored for the ego and may be omitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneVehicle {
    /// Vehicle class.
    pub kind: VehicleKind,
    /// World position of the centre [m].
    pub position: [f64; 2],
    /// Heading [rad] (not wrapped, as in highway-env).
    pub heading: f64,
    /// Speed along the heading [m/s].
    pub speed: f64,
    /// `lane_index[2]`: the closest lane as last computed by `on_state_update`.
    pub lane_index: usize,
    /// IDM: `target_lane_index[2]` (default: `lane_index`).
    #[serde(default)]
    pub target_lane_index: Option<usize>,
    /// IDM: `target_speed` [m/s] (default: `speed`).
    #[serde(default)]
    pub target_speed: Option<f64>,
    /// IDM: `DELTA`, the velocity exponent (default 4).
    #[serde(default = "default_delta")]
    pub delta: f64,
    /// IDM: MOBIL `timer` [s] (default: `(x + y) * pi % 1`, highway-env's initial value).
    #[serde(default)]
    pub timer: Option<f64>,
    /// IDM: `enable_lane_change` (default true).
    #[serde(default = "default_true")]
    pub enable_lane_change: bool,
    /// `crashed`.
    #[serde(default)]
    pub crashed: bool,
    /// Pending `impact` translation [m] from a predicted collision, applied at the next frame.
    #[serde(default)]
    pub impact: Option<[f64; 2]>,
    /// The stored `action` dict `[acceleration, steering]`. Only matters for the ego when a
    /// scene is taken between frames of a policy step; IDM actions are recomputed each frame.
    #[serde(default)]
    pub action: [f64; 2],
}

/// Everything needed to continue a highway-v0 simulation exactly. `route` is always None in
/// highway-v0 (so `follow_road` is a no-op) and IDMVehicle has no `speed_index`, so neither is
/// stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// Format version ([`SCENE_VERSION`]).
    #[serde(default = "scene_version")]
    pub version: u32,
    /// The road geometry.
    #[serde(default)]
    pub road: RoadSpec,
    /// `AbstractEnv.time` [s] (policy steps / policy_frequency).
    #[serde(default)]
    pub time: f64,
    /// `AbstractEnv.steps`: frames simulated so far (the ego's action is forwarded at frames
    /// that are multiples of simulation_frequency / policy_frequency).
    #[serde(default)]
    pub frames: u64,
    /// `road.vehicles` in list order (the order of act, step and collision checks).
    pub vehicles: Vec<SceneVehicle>,
}

impl Scene {
    /// Parse and validate a scene.
    pub fn from_json_str(s: &str) -> Result<Self, EnvError> {
        // Exactly rounded numbers (serde_json alone may be 1 ULP off on 17-digit floats).
        let scene: Scene = serde_json::from_str(s)?;
        scene.validate()?;
        Ok(scene)
    }

    /// Pretty JSON of the scene (floats round-trip exactly).
    pub fn to_json_string(&self) -> Result<String, EnvError> {
        self.validate()?;
        Ok(serde_json::to_string_pretty(self)?)
    }

    /// Index of the ego in `vehicles`.
    pub fn ego_index(&self) -> Option<usize> {
        self.vehicles
            .iter()
            .position(|v| v.kind == VehicleKind::Ego)
    }

    /// Check that the scene can be simulated: finite numbers of plausible magnitude, lane
    /// indices in range, exactly one ego.
    pub fn validate(&self) -> Result<(), EnvError> {
        let bad = |m: String| Err(EnvError::InvalidScene(m));
        if self.version != SCENE_VERSION {
            return bad(format!(
                "unsupported scene version {} (expected {SCENE_VERSION})",
                self.version
            ));
        }
        let r = &self.road;
        // the bounds of a config's, so that a scene file cannot size the road (found by the
        // fuzzer: 466,666,666 lanes asked for an 11 GB allocation)
        if !(1..=crate::limits::MAX_LANES).contains(&r.lanes_count) {
            return bad(format!(
                "road.lanes_count {} is outside 1..={}",
                r.lanes_count,
                crate::limits::MAX_LANES
            ));
        }
        if self.vehicles.len() > crate::limits::MAX_VEHICLES + 1 {
            return bad(format!(
                "{} vehicles exceed the limit of {} and the ego",
                self.vehicles.len(),
                crate::limits::MAX_VEHICLES
            ));
        }
        if !(r.lane_width > 0.0 && r.lane_width <= 100.0) {
            return bad(format!(
                "road.lane_width must be in (0, 100], got {}",
                r.lane_width
            ));
        }
        if !(r.length > 0.0 && r.length <= MAX_SCENE_MAGNITUDE) {
            return bad(format!("road.length must be in (0, 1e6], got {}", r.length));
        }
        if !(r.speed_limit >= 0.0 && r.speed_limit <= 1000.0) {
            return bad(format!(
                "road.speed_limit must be in [0, 1000], got {}",
                r.speed_limit
            ));
        }
        if !(self.time >= 0.0 && self.time <= MAX_SCENE_MAGNITUDE) {
            return bad(format!("time must be in [0, 1e6], got {}", self.time));
        }
        let egos = self
            .vehicles
            .iter()
            .filter(|v| v.kind == VehicleKind::Ego)
            .count();
        if egos != 1 {
            return bad(format!(
                "a scene needs exactly one ego vehicle, found {egos}"
            ));
        }
        for (i, v) in self.vehicles.iter().enumerate() {
            let mut nums = vec![
                ("position[0]", v.position[0]),
                ("position[1]", v.position[1]),
                ("heading", v.heading),
                ("speed", v.speed),
                ("delta", v.delta),
                ("action[0]", v.action[0]),
                ("action[1]", v.action[1]),
            ];
            if let Some(t) = v.target_speed {
                nums.push(("target_speed", t));
            }
            if let Some(t) = v.timer {
                nums.push(("timer", t));
            }
            if let Some(im) = v.impact {
                nums.push(("impact[0]", im[0]));
                nums.push(("impact[1]", im[1]));
            }
            for (name, x) in nums {
                if !x.is_finite() {
                    return bad(format!("vehicle {i}: {name} is not finite ({x})"));
                }
                // finite is not enough: a speed of 2e45 m/s overflows the kinematics to NaN
                // (found by the fuzzer); nothing on a highway comes near this
                if x.abs() > MAX_SCENE_MAGNITUDE {
                    return bad(format!(
                        "vehicle {i}: {name} is {x}, beyond +-{MAX_SCENE_MAGNITUDE:e}"
                    ));
                }
            }
            if v.lane_index >= r.lanes_count {
                return bad(format!(
                    "vehicle {i}: lane_index {} out of range (lanes_count {})",
                    v.lane_index, r.lanes_count
                ));
            }
            if let Some(t) = v.target_lane_index
                && t >= r.lanes_count
            {
                return bad(format!(
                    "vehicle {i}: target_lane_index {t} out of range (lanes_count {})",
                    r.lanes_count
                ));
            }
        }
        Ok(())
    }

    /// Build the simulation state (the scene must be valid).
    pub(crate) fn to_parts(&self) -> (Road, Vec<Veh>, usize) {
        let road = Road {
            lanes_count: self.road.lanes_count,
            lane_width: self.road.lane_width,
            length: self.road.length,
            speed_limit: self.road.speed_limit,
        };
        let vehicles = self
            .vehicles
            .iter()
            .map(|v| {
                let (x, y) = (v.position[0], v.position[1]);
                let mut veh = Veh {
                    kind: v.kind,
                    x,
                    y,
                    heading: v.heading,
                    speed: v.speed,
                    lane: v.lane_index,
                    target_lane: v.target_lane_index.unwrap_or(v.lane_index),
                    target_speed: v.target_speed.unwrap_or(v.speed),
                    delta: v.delta,
                    timer: v.timer.unwrap_or_else(|| sim::initial_timer(x, y)),
                    enable_lane_change: v.enable_lane_change,
                    crashed: v.crashed,
                    impact: v.impact,
                    acceleration: v.action[0],
                    steering: v.action[1],
                    cos_h: 0.0,
                    sin_h: 0.0,
                };
                veh.refresh_direction();
                veh
            })
            .collect();
        (road, vehicles, self.ego_index().unwrap_or(0))
    }

    /// Snapshot a simulation.
    pub(crate) fn from_sim(sim: &Sim) -> Self {
        let r = &sim.road;
        Scene {
            version: SCENE_VERSION,
            road: RoadSpec {
                lanes_count: r.lanes_count,
                lane_width: r.lane_width,
                length: r.length,
                speed_limit: r.speed_limit,
            },
            time: sim.time,
            frames: sim.frames,
            vehicles: sim
                .vehicles
                .iter()
                .map(|v| {
                    let idm = v.is_idm();
                    SceneVehicle {
                        kind: v.kind,
                        position: [v.x, v.y],
                        heading: v.heading,
                        speed: v.speed,
                        lane_index: v.lane,
                        target_lane_index: idm.then_some(v.target_lane),
                        target_speed: idm.then_some(v.target_speed),
                        delta: v.delta,
                        timer: idm.then_some(v.timer),
                        enable_lane_change: v.enable_lane_change,
                        crashed: v.crashed,
                        impact: v.impact,
                        action: [v.acceleration, v.steering],
                    }
                })
                .collect(),
        }
    }
}
