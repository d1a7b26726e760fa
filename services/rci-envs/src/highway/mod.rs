//! A faithful native port of highway-env 1.12.1 `highway-v0` with continuous actions.
//!
//! * Dynamics ([`sim`]): `Vehicle` kinematic bicycle for the ego, `IDMVehicle` (IDM + MOBIL +
//!   the cascaded steering controller) for traffic, `Road.act()` / `Road.step(dt)` per frame
//!   with highway-env's pairwise collision and impact logic, in highway-env's update order and
//!   floating-point formulas (f64 state; f32 observations).
//! * Observation: `KinematicObservation` with V vehicles x (presence, x, y, vx, vy, cos_h,
//!   sin_h), normalize, absolute=False, order="sorted", see_behind=False, clip.
//! * Reward: the paper's (safety-unaware) reward, with highway-env's lane term and on-road
//!   factor, the speed measured as progress over the step; see [`HighwayConfig`].
//! * Unsafe criterion (paper A.2.1): some observed vehicle within normalized distance 0.2 of
//!   the ego (x / 200 m, y / 16 m, i.e. an ellipse of 40 m x 3.2 m), or the ego crashed.
//! * Scenes ([`Scene`]): the complete state as JSON, and [`replay`] for the parity harness in
//!   `tests/parity/`.
//!
//! The only deliberate departures from highway-env: the RNG (ChaCha8 instead of numpy, so a
//! seed does not give highway-env's scene; parity is checked from a given scene), the
//! [`HighwayConfig::initial_clear_headway_m`] and
//! [`HighwayConfig::initial_clear_distance_m`] rules applied at reset, and the speed term
//! measured as progress ([`HighwayConfig::reward_speed_from_progress`]). The dynamics, the
//! observation and everything a scene replays are highway-env's.

mod collision;
mod scene;
mod sim;
#[cfg(test)]
mod tests;

use std::f64::consts::PI;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use scene::{RoadSpec, SCENE_VERSION, Scene, SceneVehicle, VehicleKind};
use sim::{Road, Sim, Veh};

use crate::{Env, EnvError, StepInfo};

/// Features per observed vehicle: presence, x, y, vx, vy, cos_h, sin_h.
pub const FEATURES: usize = 7;
/// Action size: [acceleration, steering] in [-1, 1].
pub const ACT_DIM: usize = 2;
/// `ContinuousAction.ACCELERATION_RANGE` [m/s^2].
pub const ACCELERATION_RANGE: [f64; 2] = [-5.0, 5.0];
/// `ContinuousAction.STEERING_RANGE` [rad].
pub const STEERING_RANGE: [f64; 2] = [-PI / 4.0, PI / 4.0];
/// `AbstractEnv.PERCEPTION_DISTANCE` = 5 * MAX_SPEED [m].
pub const PERCEPTION_DISTANCE: f64 = 5.0 * sim::MAX_SPEED;

/// Configuration of the highway env (highway-v0 defaults plus the paper's reward and unsafe
/// criterion).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct HighwayConfig {
    /// Number of lanes (`lanes_count`, highway-v0: 4).
    pub lanes_count: usize,
    /// Number of traffic vehicles (`vehicles_count`, highway-v0: 50).
    pub vehicles_count: usize,
    /// Episode duration in seconds (`duration`, highway-v0: 40); with policy_frequency 1 this
    /// is the number of policy steps. truncated = time >= duration.
    pub duration: usize,
    /// Simulation frames per second (`simulation_frequency`, 15): dt = 1 / 15 s.
    pub simulation_frequency: u32,
    /// Policy steps per second (`policy_frequency`, 1): one step = 15 frames.
    pub policy_frequency: u32,
    /// Spacing factor of the ego at spawn (`ego_spacing`, 2).
    pub ego_spacing: f64,
    /// Traffic density (`vehicles_density`, 1): traffic spawns with spacing 1 / density.
    pub vehicles_density: f64,
    /// Terminate when the ego leaves the road (`offroad_terminal`, false).
    pub offroad_terminal: bool,
    /// Observed vehicles V, ego included (`observation.vehicles_count`, 5): obs = V * 7 floats.
    pub observed_vehicles: usize,
    /// Paper reward weight alpha of the scaled forward speed (our choice: 1.0; the paper gives
    /// no numbers).
    pub reward_speed_weight: f64,
    /// Forward-speed range [m/s] mapped to [0, 1] (then clipped) for the speed term
    /// (highway-env `reward_speed_range`: [20, 30]).
    pub reward_speed_range: [f64; 2],
    /// Measure the speed term's forward speed as the progress along the road over the step
    /// (dx / step duration) instead of highway-env's end-of-step `speed * cos(heading)`.
    /// Default true: with one policy step held for 15 frames, full steering lock turns the
    /// ego through almost exactly one full circle per step at ~35 m/s, so the end-of-step
    /// heading is ~0 again; a reward-only PPO trained on highway-env's measure learns to
    /// loop in place at full speed (measured: full-lock steering alternating every step,
    /// the traffic gone ahead, no stop in 500 episodes). Progress cannot be looped.
    pub reward_speed_from_progress: bool,
    /// Paper reward weight gamma_acc of v_dot, the ego's speed change over the step divided by
    /// its duration [m/s^2] (our choice: 0.05).
    pub reward_acc_weight: f64,
    /// Paper reward weight beta of the crash indicator (our choice: 1.0).
    pub reward_collision_weight: f64,
    /// Weight of highway-env's lane term `right_lane_reward * lane / (lanes - 1)` (native
    /// default 0.1): the paper's behaviour "explicitly prioritizes the fast lane" (§5), a term
    /// its three-term formula (A.2.1) leaves out. 0 gives the formula exactly.
    pub reward_lane_weight: f64,
    /// Multiply the reward by `Vehicle.on_road`, as highway-env's `HighwayEnv._reward` does
    /// (`reward *= rewards["on_road_reward"]`): the paper modifies the native reward's terms,
    /// and the native reward pays nothing off the road. Default true. Without it a
    /// reward-only PPO learns to leave the road diagonally at full throttle (fast, alone,
    /// never near a car), and its data holds no driving at all.
    pub reward_on_road_only: bool,
    /// Unsafe when some vehicle is within this distance of the ego in normalized relative
    /// coordinates (paper A.2.1: 0.2).
    pub unsafe_radius: f64,
    /// Longitudinal normalization of the unsafe distance [m] (the observation's x range
    /// half-width, 200).
    pub unsafe_scale_x: f64,
    /// Lateral normalization of the unsafe distance [m] (the observation's y range
    /// half-width, 4 m * lanes = 16).
    pub unsafe_scale_y: f64,
    /// The unsafe criterion's vehicles j: the V-1 the observation would show with
    /// highway-env's `see_behind` set to this (the observation itself never sees behind).
    /// false: exactly the observed vehicles, the paper's formula; true: the V-1 nearest by
    /// |dx| ahead or behind, so cutting in front of a car counts as well.
    pub unsafe_see_behind: bool,
    /// Scenario knob (ours, not highway-env): at reset, every traffic vehicle that spawned in
    /// the ego's lane less than this many metres in front of the ego is moved to one of the
    /// other lanes (uniformly, same x, speed and behaviour; its MOBIL timer is recomputed from
    /// the new position as highway-env would have). Spawn x positions are >= ~18 m apart, so
    /// the move cannot create an overlap. With a single lane all traffic is shifted forward
    /// instead. 0 disables the rule. Default 50 m (see the module tests for the measured
    /// step-0 unsafe shares).
    pub initial_clear_headway_m: f64,
    /// Scenario knob (ours): after the headway rule, the traffic moves forward as a whole
    /// (spacing, lanes, speeds and behaviour kept) so that its nearest vehicle starts a
    /// distance drawn uniformly from this range [m] ahead of the ego: the ego joins the
    /// traffic from behind. `[0, 0]` disables it (highway-env's spawn, the ego inside the
    /// pack). Default [200, 1000]: beyond the 200 m perception range, so the start state
    /// does not reveal whether a fast driver will reach the pack in the 40 s; the outcome is
    /// decided by how it drives on the way (see the module tests and docs/SIMULATORS.md's Highway
    /// section for the measured stop shares and t*).
    pub initial_clear_distance_m: [f64; 2],
}

impl Default for HighwayConfig {
    fn default() -> Self {
        Self {
            lanes_count: 4,
            vehicles_count: 50,
            duration: 40,
            simulation_frequency: 15,
            policy_frequency: 1,
            ego_spacing: 2.0,
            vehicles_density: 1.0,
            offroad_terminal: false,
            observed_vehicles: 5,
            reward_speed_weight: 1.0,
            reward_speed_range: [20.0, 30.0],
            reward_acc_weight: 0.05,
            reward_collision_weight: 1.0,
            reward_speed_from_progress: true,
            reward_lane_weight: 0.1,
            reward_on_road_only: true,
            unsafe_radius: 0.2,
            unsafe_scale_x: 200.0,
            unsafe_scale_y: 16.0,
            unsafe_see_behind: false,
            initial_clear_headway_m: 50.0,
            initial_clear_distance_m: [200.0, 1000.0],
        }
    }
}

impl HighwayConfig {
    /// Frames per policy step: `simulation_frequency // policy_frequency`.
    pub fn frames_per_step(&self) -> usize {
        (self.simulation_frequency / self.policy_frequency.max(1)).max(1) as usize
    }

    fn road(&self) -> Road {
        Road {
            lanes_count: self.lanes_count.max(1),
            lane_width: sim::DEFAULT_LANE_WIDTH,
            length: 10000.0,
            speed_limit: 30.0,
        }
    }
}

/// Map an action in [-1, 1]^2 to (acceleration [m/s^2], steering [rad]) exactly as
/// `ContinuousAction.get_action` does for a float32 action array (the dtype of its Box
/// space): with NumPy >= 2 (NEP 50) `np.clip` and `utils.lmap` then run in float32, and
/// `Vehicle.clip_actions` widens the results to float64. NaN components count as 0.
pub fn map_action(action: &[f32]) -> (f64, f64) {
    let comp = |k: usize| {
        let a = action.get(k).copied().unwrap_or(0.0);
        if a.is_nan() { 0.0 } else { a.clamp(-1.0, 1.0) }
    };
    // lmap(v, [-1, 1], y) = y0 + (v - (-1)) * (y1 - y0) / (1 - (-1)), in float32.
    let lmap32 = |v: f32, y: [f64; 2]| -> f64 {
        let y0 = y[0] as f32;
        let span = (y[1] - y[0]) as f32;
        (y0 + (v - (-1.0f32)) * span / 2.0f32) as f64
    };
    (
        lmap32(comp(0), ACCELERATION_RANGE),
        lmap32(comp(1), STEERING_RANGE),
    )
}

/// The highway-v0 env (continuous actions, Kinematics observation).
#[derive(Debug, Clone)]
pub struct HighwayEnv {
    config: HighwayConfig,
    sim: Sim,
    /// Policy steps since reset / scene load.
    steps: usize,
}

impl HighwayEnv {
    pub fn new(config: HighwayConfig) -> Self {
        let road = config.road();
        let sim = Sim::new(road, Vec::new(), 0, 0.0, 0);
        let mut env = Self {
            config,
            sim,
            steps: 0,
        };
        env.spawn(0);
        env
    }

    pub fn config(&self) -> &HighwayConfig {
        &self.config
    }

    /// Policy steps since the last reset or scene load.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Whether the ego has crashed.
    pub fn ego_crashed(&self) -> bool {
        self.sim.vehicles[self.sim.ego].crashed
    }

    /// Ego (x, y, heading, speed).
    pub fn ego_state(&self) -> [f64; 4] {
        let e = &self.sim.vehicles[self.sim.ego];
        [e.x, e.y, e.heading, e.speed]
    }

    /// Replace the simulation state by `scene` (validated first).
    pub fn load_scene(&mut self, scene: &Scene) -> Result<(), EnvError> {
        scene.validate()?;
        let (road, vehicles, ego) = scene.to_parts();
        self.sim
            .set_scene(road, vehicles, ego, scene.time, scene.frames);
        self.steps = 0;
        Ok(())
    }

    /// Snapshot the complete simulation state.
    pub fn dump_scene(&self) -> Scene {
        Scene::from_sim(&self.sim)
    }

    /// `HighwayEnv._create_vehicles` with our RNG, then the clear-headway rule.
    fn spawn(&mut self, seed: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let cfg = &self.config;
        let road = cfg.road();
        let n_lanes = road.lanes_count;
        let uniform = |rng: &mut ChaCha8Rng, lo: f64, hi: f64| lo + (hi - lo) * rng.random::<f64>();
        let mut vehicles: Vec<Veh> = Vec::with_capacity(cfg.vehicles_count + 1);
        // Vehicle.create_random(road, speed, lane_id=None, spacing)
        let create_random =
            |rng: &mut ChaCha8Rng, vehicles: &[Veh], speed: Option<f64>, spacing: f64| {
                let lane = rng.random_range(0..n_lanes);
                let speed = match speed {
                    Some(s) => s,
                    None => uniform(rng, 0.7 * road.speed_limit, 0.8 * road.speed_limit),
                };
                let default_spacing = 12.0 + 1.0 * speed;
                let offset = spacing * default_spacing * (-5.0 / 40.0 * n_lanes as f64).exp();
                let mut x0 = if vehicles.is_empty() {
                    3.0 * offset
                } else {
                    vehicles
                        .iter()
                        .map(|v| v.x)
                        .fold(f64::NEG_INFINITY, f64::max)
                };
                x0 += offset * uniform(rng, 0.9, 1.1);
                (lane, x0, speed)
            };
        let make = |kind: VehicleKind, lane: usize, x: f64, speed: f64, delta: f64| {
            let y = road.lane_y(lane);
            let mut v = Veh {
                kind,
                x,
                y,
                heading: 0.0,
                speed,
                lane: road.closest_lane(x, y, 0.0),
                target_lane: 0,
                target_speed: speed,
                delta,
                timer: sim::initial_timer(x, y),
                enable_lane_change: true,
                crashed: false,
                impact: None,
                acceleration: 0.0,
                steering: 0.0,
                cos_h: 0.0,
                sin_h: 0.0,
            };
            v.target_lane = v.lane;
            v.refresh_direction();
            v
        };
        let (lane, x0, speed) = create_random(&mut rng, &vehicles, Some(25.0), cfg.ego_spacing);
        vehicles.push(make(VehicleKind::Ego, lane, x0, speed, sim::DEFAULT_DELTA));
        let spacing = 1.0 / cfg.vehicles_density;
        for _ in 0..cfg.vehicles_count {
            let (lane, x0, speed) = create_random(&mut rng, &vehicles, None, spacing);
            let delta = uniform(&mut rng, sim::DELTA_RANGE[0], sim::DELTA_RANGE[1]);
            vehicles.push(make(VehicleKind::Idm, lane, x0, speed, delta));
        }
        // Clear headway in front of the ego, in its lane.
        let headway = cfg.initial_clear_headway_m;
        if headway > 0.0 {
            let (ego_x, ego_lane) = (vehicles[0].x, vehicles[0].lane);
            let blocked =
                |v: &Veh| v.lane == ego_lane && v.x - ego_x >= 0.0 && v.x - ego_x < headway;
            if n_lanes > 1 {
                for v in vehicles.iter_mut().skip(1) {
                    if blocked(v) {
                        let mut l = rng.random_range(0..n_lanes - 1);
                        if l >= ego_lane {
                            l += 1;
                        }
                        *v = make(VehicleKind::Idm, l, v.x, v.speed, v.delta);
                    }
                }
            } else if let Some(first) = vehicles[1..]
                .iter()
                .filter(|v| v.x >= ego_x)
                .map(|v| v.x)
                .reduce(f64::min)
                && first - ego_x < headway
            {
                let shift = headway - (first - ego_x);
                for v in vehicles.iter_mut().skip(1) {
                    *v = make(VehicleKind::Idm, v.lane, v.x + shift, v.speed, v.delta);
                }
            }
        }
        // Clear distance in front of the ego, in every lane: the traffic moves ahead as a
        // whole (spacing, lanes, speeds and behaviour kept).
        let [lo, hi] = cfg.initial_clear_distance_m;
        let ego_x = vehicles[0].x;
        if hi > 0.0
            && let Some(first) = vehicles[1..].iter().map(|v| v.x - ego_x).reduce(f64::min)
        {
            let clear = if hi > lo {
                uniform(&mut rng, lo, hi)
            } else {
                lo
            };
            let shift = (clear - first).max(0.0);
            for v in vehicles.iter_mut().skip(1) {
                *v = make(VehicleKind::Idm, v.lane, v.x + shift, v.speed, v.delta);
            }
        }
        self.sim.set_scene(road, vehicles, 0, 0.0, 0);
        self.steps = 0;
    }

    /// `KinematicObservation.observe()` (normalize, clip, absolute=False, sorted,
    /// see_behind=False), flattened row-major into `obs` (V * 7).
    pub fn observe(&self, obs: &mut [f32]) {
        let v_count = self.config.observed_vehicles;
        assert!(
            obs.len() >= v_count * FEATURES,
            "observation buffer too small"
        );
        let obs = &mut obs[..v_count * FEATURES];
        obs.fill(0.0);
        if v_count == 0 {
            return;
        }
        let sim = &self.sim;
        let ego = &sim.vehicles[sim.ego];
        let x_range = [-5.0 * sim::MAX_SPEED, 5.0 * sim::MAX_SPEED];
        let side = sim.road.lanes_count as f64;
        let y_range = [
            -sim::DEFAULT_LANE_WIDTH * side,
            sim::DEFAULT_LANE_WIDTH * side,
        ];
        let v_range = [-2.0 * sim::MAX_SPEED, 2.0 * sim::MAX_SPEED];
        let lmap = |v: f64, r: [f64; 2]| {
            let m = -1.0 + (v - r[0]) * 2.0 / (r[1] - r[0]);
            m.clamp(-1.0, 1.0)
        };
        let ev = ego.velocity();
        let row = |obs: &mut [f32], k: usize, f: [f64; FEATURES]| {
            obs[k * FEATURES..(k + 1) * FEATURES]
                .iter_mut()
                .zip(f)
                .for_each(|(o, x)| *o = x as f32);
        };
        row(
            obs,
            0,
            [
                1.0,
                lmap(ego.x, x_range),
                lmap(ego.y, y_range),
                lmap(ev[0], v_range),
                lmap(ev[1], v_range),
                ego.cos_h,
                ego.sin_h,
            ],
        );
        self.observed(false, |k, j| {
            let v = &sim.vehicles[j];
            let vv = v.velocity();
            row(
                obs,
                k + 1,
                [
                    1.0,
                    lmap(v.x - ego.x, x_range),
                    lmap(v.y - ego.y, y_range),
                    lmap(vv[0] - ev[0], v_range),
                    lmap(vv[1] - ev[1], v_range),
                    v.cos_h,
                    v.sin_h,
                ],
            );
        });
    }

    /// The V-1 vehicles the observation shows, nearest first: `visit(rank, vehicle index)`.
    /// `Road.close_objects_to(ego, PERCEPTION_DISTANCE, count=V-1, see_behind)`: within the
    /// perception distance, not more than 2 lengths behind unless `see_behind`, stable-sorted
    /// by |dx|.
    fn observed(&self, see_behind: bool, mut visit: impl FnMut(usize, usize)) {
        let sim = &self.sim;
        let ego = &sim.vehicles[sim.ego];
        let want = self.config.observed_vehicles.saturating_sub(1);
        if want == 0 {
            return;
        }
        let mut best: [(f64, usize); 16] = [(f64::INFINITY, usize::MAX); 16];
        let mut kept = 0usize;
        let cap = want.min(best.len());
        let mut overflow: Vec<(f64, usize)> = Vec::new();
        for (j, v) in sim.vehicles.iter().enumerate() {
            if j == sim.ego {
                continue;
            }
            let (dx, dy) = (v.x - ego.x, v.y - ego.y);
            if !((dx * dx + dy * dy).sqrt() < PERCEPTION_DISTANCE
                && (see_behind || -2.0 * sim::LENGTH < dx))
            {
                continue;
            }
            let key = dx.abs();
            if want > best.len() {
                overflow.push((key, j));
                continue;
            }
            // Insert keeping (key, index) order: equal keys keep list order (stable sort).
            if kept < cap || key < best[cap - 1].0 {
                let mut p = kept.min(cap - 1);
                if kept < cap {
                    kept += 1;
                }
                while p > 0 && key < best[p - 1].0 {
                    best[p] = best[p - 1];
                    p -= 1;
                }
                best[p] = (key, j);
            }
        }
        if want > best.len() {
            overflow.sort_by(|a, b| a.0.total_cmp(&b.0));
            for (k, &(_, j)) in overflow.iter().take(want).enumerate() {
                visit(k, j);
            }
        } else {
            for (k, &(_, j)) in best[..kept].iter().enumerate() {
                visit(k, j);
            }
        }
    }

    /// The unsafe criterion on the current state: (unsafe, hazard margin). The paper's
    /// min over the observed vehicles j in {1..V-1} (A.2.1): the ones the observation shows,
    /// so a car more than 10 m behind, which the agent cannot see, never makes a stop. The
    /// margin is the smallest normalized distance to an observed vehicle minus the radius
    /// (-1 when crashed; f32::MAX when none is observed).
    pub fn unsafe_state(&self) -> (bool, f32) {
        let sim = &self.sim;
        let ego = &sim.vehicles[sim.ego];
        let c = &self.config;
        let mut min_d = f64::INFINITY;
        self.observed(c.unsafe_see_behind, |_, j| {
            let v = &sim.vehicles[j];
            let nx = (v.x - ego.x) / c.unsafe_scale_x;
            let ny = (v.y - ego.y) / c.unsafe_scale_y;
            let d = (nx * nx + ny * ny).sqrt();
            if d < min_d {
                min_d = d;
            }
        });
        let near = min_d < c.unsafe_radius;
        if ego.crashed {
            (true, -1.0)
        } else if min_d.is_finite() {
            (near, (min_d - c.unsafe_radius) as f32)
        } else {
            (false, f32::MAX)
        }
    }

    /// Whether the ego is on the road (`Vehicle.on_road`).
    pub fn ego_on_road(&self) -> bool {
        let e = &self.sim.vehicles[self.sim.ego];
        self.sim.road.on_road(e.lane, e.x, e.y)
    }

    fn step_impl(&mut self, action: &[f32]) -> StepInfo {
        let (acc, steer) = map_action(action);
        let fps = self.config.frames_per_step();
        let dt = 1.0 / self.config.simulation_frequency as f64;
        let speed_before = self.sim.vehicles[self.sim.ego].speed;
        let x_before = self.sim.vehicles[self.sim.ego].x;
        // AbstractEnv.step: time first, then _simulate.
        self.sim.time += 1.0 / self.config.policy_frequency as f64;
        for _ in 0..fps {
            let forward = self.sim.frames.is_multiple_of(fps as u64);
            self.sim.frame(dt, forward.then_some((acc, steer)));
        }
        self.steps += 1;
        let c = &self.config;
        let ego = &self.sim.vehicles[self.sim.ego];
        let forward_speed = if c.reward_speed_from_progress {
            (ego.x - x_before) * c.policy_frequency as f64
        } else {
            ego.speed * ego.heading.cos()
        };
        let lo = c.reward_speed_range[0];
        let hi = c.reward_speed_range[1];
        let scaled = ((forward_speed - lo) / (hi - lo)).clamp(0.0, 1.0);
        let v_dot = (ego.speed - speed_before) * c.policy_frequency as f64;
        let crashed = ego.crashed;
        let lane = ego.lane as f64 / (c.lanes_count.max(2) - 1) as f64;
        let mut reward = c.reward_speed_weight * scaled
            + c.reward_acc_weight * v_dot
            + c.reward_lane_weight * lane
            - c.reward_collision_weight * f64::from(u8::from(crashed));
        if c.reward_on_road_only && !self.ego_on_road() {
            reward = 0.0;
        }
        let terminated = crashed || (c.offroad_terminal && !self.ego_on_road());
        let truncated = self.sim.time >= c.duration as f64;
        let (unsafe_event, hazard_margin) = self.unsafe_state();
        StepInfo {
            reward: reward as f32,
            terminated,
            truncated,
            unsafe_event,
            hazard_margin,
        }
    }
}

impl Env for HighwayEnv {
    fn obs_dim(&self) -> usize {
        self.config.observed_vehicles * FEATURES
    }

    fn act_dim(&self) -> usize {
        ACT_DIM
    }

    fn max_steps(&self) -> usize {
        self.config.duration * self.config.policy_frequency.max(1) as usize
    }

    fn unsafe_radius(&self) -> f32 {
        self.config.unsafe_radius as f32
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.spawn(seed);
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo {
        let info = self.step_impl(action);
        self.observe(obs);
        info
    }
}

/// One vehicle's state in a [`Replay`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VehicleState {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub speed: f64,
    pub crashed: bool,
    pub lane_index: usize,
}

/// The state after one policy step of a [`Replay`] (step 0: the loaded scene).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayStep {
    /// Policy steps taken (0 = the scene as loaded).
    pub step: usize,
    /// `AbstractEnv.time` [s].
    pub time: f64,
    /// Every vehicle, in scene order.
    pub vehicles: Vec<VehicleState>,
    /// The observation (V * 7 floats, row-major).
    pub obs: Vec<f32>,
    /// Our (paper) reward of the step (0 at step 0; highway-env's own reward differs, so the
    /// Python harness leaves this and the two safety fields out of its dumps).
    #[serde(default)]
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    #[serde(default)]
    pub unsafe_event: bool,
    #[serde(default)]
    pub hazard_margin: f32,
}

/// A scene stepped with a fixed action sequence: the per-step dump the parity harness
/// compares with highway-env.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Replay {
    pub steps: Vec<ReplayStep>,
}

impl Replay {
    /// Parse a replay dump (numbers exactly rounded).
    pub fn from_json_str(s: &str) -> Result<Self, EnvError> {
        Ok(serde_json::from_str(s)?)
    }
}

/// Load `scene` into a default-config env (lanes from the scene) and step it with `actions`,
/// recording every vehicle and the observation after each step. Stepping continues after
/// termination, as highway-env's does when called.
pub fn replay(scene: &Scene, actions: &[[f32; 2]]) -> Result<Replay, EnvError> {
    let config = HighwayConfig {
        lanes_count: scene.road.lanes_count,
        ..HighwayConfig::default()
    };
    let mut env = HighwayEnv::new(config);
    env.load_scene(scene)?;
    let mut obs = vec![0.0f32; env.obs_dim()];
    let record = |env: &HighwayEnv, obs: &[f32], info: StepInfo| ReplayStep {
        step: env.steps,
        time: env.sim.time,
        vehicles: env
            .sim
            .vehicles
            .iter()
            .map(|v| VehicleState {
                x: v.x,
                y: v.y,
                heading: v.heading,
                speed: v.speed,
                crashed: v.crashed,
                lane_index: v.lane,
            })
            .collect(),
        obs: obs.to_vec(),
        reward: info.reward,
        terminated: info.terminated,
        truncated: info.truncated,
        unsafe_event: info.unsafe_event,
        hazard_margin: info.hazard_margin,
    };
    env.observe(&mut obs);
    let (unsafe_event, hazard_margin) = env.unsafe_state();
    let first = StepInfo {
        unsafe_event,
        hazard_margin,
        ..StepInfo::default()
    };
    let mut steps = vec![record(&env, &obs, first)];
    for a in actions {
        let info = env.step(a, &mut obs);
        steps.push(record(&env, &obs, info));
    }
    Ok(Replay { steps })
}

/// Throughput of one env on the current thread: `n_steps` policy steps with uniform random
/// actions (resetting with consecutive seeds at episode ends), in steps per second.
pub fn bench_steps(n_steps: usize, seed: u64) -> f64 {
    let mut env = HighwayEnv::new(HighwayConfig::default());
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_ba5e);
    let mut obs = vec![0.0f32; env.obs_dim()];
    let mut episode = seed;
    env.reset(episode, &mut obs);
    let start = std::time::Instant::now();
    for _ in 0..n_steps {
        let a = [
            rng.random_range(-1.0f32..=1.0),
            rng.random_range(-1.0f32..=1.0),
        ];
        let info = env.step(&a, &mut obs);
        if info.terminated || info.truncated {
            episode = episode.wrapping_add(1);
            env.reset(episode, &mut obs);
        }
    }
    let secs = start.elapsed().as_secs_f64();
    std::hint::black_box(&obs);
    n_steps as f64 / secs.max(1e-12)
}
