//! The simulation core: road, vehicles, one frame of `road.act()` + `road.step(dt)`.
//!
//! Every formula mirrors highway-env 1.12.1 (file and method named in each doc comment),
//! including the evaluation order of floating-point expressions, so that a scene stepped here
//! and in Python agrees to float64 rounding.

use std::f64::consts::PI;

use super::collision::{are_polygons_intersecting, polygon};
use super::scene::VehicleKind;

// --- vehicle/kinematics.py: Vehicle -------------------------------------------------------
/// `Vehicle.LENGTH` [m].
pub const LENGTH: f64 = 5.0;
/// `Vehicle.WIDTH` [m].
pub const WIDTH: f64 = 2.0;
/// `Vehicle.MAX_SPEED` [m/s].
pub const MAX_SPEED: f64 = 40.0;
/// `Vehicle.MIN_SPEED` [m/s].
pub const MIN_SPEED: f64 = -40.0;

// --- vehicle/controller.py: ControlledVehicle ---------------------------------------------
const TAU_HEADING: f64 = 0.2;
const TAU_LATERAL: f64 = 0.6;
const TAU_PURSUIT: f64 = 0.5 * TAU_HEADING;
const KP_HEADING: f64 = 1.0 / TAU_HEADING;
const KP_LATERAL: f64 = 1.0 / TAU_LATERAL;
const MAX_STEERING_ANGLE: f64 = PI / 3.0;

// --- vehicle/behavior.py: IDMVehicle -------------------------------------------------------
const ACC_MAX: f64 = 6.0;
const COMFORT_ACC_MAX: f64 = 3.0;
const COMFORT_ACC_MIN: f64 = -5.0;
const DISTANCE_WANTED: f64 = 5.0 + LENGTH;
const TIME_WANTED: f64 = 1.5;
/// `IDMVehicle.DELTA` before `randomize_behavior`.
pub const DEFAULT_DELTA: f64 = 4.0;
/// `IDMVehicle.DELTA_RANGE`.
pub const DELTA_RANGE: [f64; 2] = [3.5, 4.5];
const POLITENESS: f64 = 0.0;
const LANE_CHANGE_MIN_ACC_GAIN: f64 = 0.2;
const LANE_CHANGE_MAX_BRAKING_IMPOSED: f64 = 2.0;
/// `IDMVehicle.LANE_CHANGE_DELAY` [s].
pub const LANE_CHANGE_DELAY: f64 = 1.0;

// --- road/lane.py: AbstractLane -------------------------------------------------------------
/// `AbstractLane.DEFAULT_WIDTH`: also the unit of the observation's y range.
pub const DEFAULT_LANE_WIDTH: f64 = 4.0;
const LANE_VEHICLE_LENGTH: f64 = 5.0;

/// `utils.not_zero`.
#[inline]
pub fn not_zero(x: f64) -> f64 {
    const EPS: f64 = 1e-2;
    if x.abs() > EPS {
        x
    } else if x >= 0.0 {
        EPS
    } else {
        -EPS
    }
}

/// `utils.wrap_to_pi`: `((x + pi) % (2 pi)) - pi` with Python's floored modulo.
#[inline]
pub fn wrap_to_pi(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

// Exact shortcuts: IEEE 754 / C Annex F give f(+-0) = +-0 for these functions (glibc and
// numpy agree), so skipping the call on a zero argument changes no bit. Most traffic keeps
// its lane exactly (lateral offset 0, heading 0), where every controller term is zero.
#[inline]
fn asin0(x: f64) -> f64 {
    if x == 0.0 { x } else { x.asin() }
}
#[inline]
fn tan0(x: f64) -> f64 {
    if x == 0.0 { x } else { x.tan() }
}
#[inline]
fn atan0(x: f64) -> f64 {
    if x == 0.0 { x } else { x.atan() }
}
#[inline]
fn sin0(x: f64) -> f64 {
    if x == 0.0 { x } else { x.sin() }
}
/// `wrap_to_pi`, with `wrap_to_pi(+-0) = (pi % 2pi) - pi = +0` short-cut.
#[inline]
fn wrap0(x: f64) -> f64 {
    if x == 0.0 { 0.0 } else { wrap_to_pi(x) }
}

/// Python's builtin `min(a, b)`: `b` only if `b < a`.
#[inline]
fn py_min(a: f64, b: f64) -> f64 {
    if b < a { b } else { a }
}

/// Python's builtin `max(a, b)`: `b` only if `b > a`.
#[inline]
fn py_max(a: f64, b: f64) -> f64 {
    if b > a { b } else { a }
}

/// `np.clip(x, lo, hi)` = `minimum(maximum(x, lo), hi)`.
#[inline]
fn np_clip(x: f64, lo: f64, hi: f64) -> f64 {
    let m = if x < lo { lo } else { x };
    if m > hi { hi } else { m }
}

/// `RoadNetwork.straight_road_network`: `lanes_count` parallel `StraightLane`s, lane `i` from
/// `(0, i*width)` to `(length, i*width)`, all with heading 0.
#[derive(Debug, Clone, PartialEq)]
pub struct Road {
    pub lanes_count: usize,
    pub lane_width: f64,
    pub length: f64,
    pub speed_limit: f64,
}

impl Road {
    /// y of lane `i`'s centre line (`lane * DEFAULT_WIDTH` in highway-env).
    #[inline]
    pub fn lane_y(&self, i: usize) -> f64 {
        i as f64 * self.lane_width
    }

    /// `RoadNetwork.get_closest_lane_index(position, heading)`: argmin (first) over lanes of
    /// `distance_with_heading`, `|r| + max(s - L, 0) + max(0 - s, 0) + |wrap_to_pi(h - 0)|`.
    #[inline]
    pub fn closest_lane(&self, x: f64, y: f64, heading: f64) -> usize {
        // StraightLane.local_coordinates: s = x - 0, r = y - lane_y (exact for heading-0 lanes).
        let s = x;
        let a = py_max(s - self.length, 0.0);
        let b = py_max(0.0 - s, 0.0);
        let angle = wrap0(heading - 0.0).abs();
        let mut best = 0;
        let mut best_d = f64::INFINITY;
        for i in 0..self.lanes_count {
            let r = y - self.lane_y(i);
            let d = r.abs() + a + b + angle;
            // np.argmin: first minimum (a NaN would win at once; states are finite).
            if d < best_d || (i == 0) {
                best_d = d;
                best = i;
            }
        }
        best
    }

    /// `AbstractLane.on_lane(position, s, r, margin)`.
    #[inline]
    fn on_lane(&self, lane: usize, x: f64, y: f64, margin: f64) -> bool {
        let lat = y - self.lane_y(lane);
        lat.abs() <= self.lane_width / 2.0 + margin
            && -LANE_VEHICLE_LENGTH <= x
            && x < self.length + LANE_VEHICLE_LENGTH
    }

    /// `AbstractLane.on_lane(position)` with margin 0, used by `Vehicle.on_road`.
    #[inline]
    pub fn on_road(&self, lane: usize, x: f64, y: f64) -> bool {
        self.on_lane(lane, x, y, 0.0)
    }

    /// `AbstractLane.is_reachable_from(position)` (no lane is forbidden).
    #[inline]
    fn is_reachable_from(&self, lane: usize, x: f64, y: f64) -> bool {
        let lat = y - self.lane_y(lane);
        lat.abs() <= 2.0 * self.lane_width && 0.0 <= x && x < self.length + LANE_VEHICLE_LENGTH
    }
}

/// One vehicle: the ego (a plain kinematic `Vehicle`, as `ContinuousAction.vehicle_class`
/// creates) or an `IDMVehicle`.
#[derive(Debug, Clone, PartialEq)]
pub struct Veh {
    pub kind: VehicleKind,
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub speed: f64,
    /// `lane_index[2]` (the road is always ("0", "1")).
    pub lane: usize,
    /// `target_lane_index[2]` (IDM only).
    pub target_lane: usize,
    /// `target_speed` (IDM only; the plain ego Vehicle has none, IDM reads it as 0).
    pub target_speed: f64,
    /// `DELTA`, the IDM velocity exponent (IDM only).
    pub delta: f64,
    /// MOBIL `timer` (IDM only).
    pub timer: f64,
    /// `enable_lane_change` (IDM only).
    pub enable_lane_change: bool,
    pub crashed: bool,
    /// Pending `impact` translation, applied (and the vehicle crashed) at the next step.
    pub impact: Option<[f64; 2]>,
    /// The stored `action` dict: held across frames and mutated by `clip_actions`.
    pub acceleration: f64,
    pub steering: f64,
    /// Cached `cos(heading)`, `sin(heading)` (the `direction` property).
    pub cos_h: f64,
    pub sin_h: f64,
}

impl Veh {
    #[inline]
    pub fn is_idm(&self) -> bool {
        self.kind == VehicleKind::Idm
    }

    /// Refresh the cached direction after `heading` changed.
    #[inline]
    pub fn refresh_direction(&mut self) {
        self.cos_h = self.heading.cos();
        self.sin_h = self.heading.sin();
    }

    /// `velocity = speed * direction`.
    #[inline]
    pub fn velocity(&self) -> [f64; 2] {
        [self.speed * self.cos_h, self.speed * self.sin_h]
    }

    /// `IDMVehicle.step` (timer) + `Vehicle.clip_actions` + `Vehicle.step` + `on_state_update`.
    #[inline]
    fn step(&mut self, dt: f64, road: &Road) {
        if self.is_idm() {
            self.timer += dt;
        }
        // clip_actions (mutates the stored action).
        if self.crashed {
            self.steering = 0.0;
            self.acceleration = -self.speed; // -1.0 * speed
        }
        if self.speed > MAX_SPEED {
            self.acceleration = py_min(self.acceleration, 1.0 * (MAX_SPEED - self.speed));
        } else if self.speed < MIN_SPEED {
            self.acceleration = py_max(self.acceleration, 1.0 * (MIN_SPEED - self.speed));
        }
        let beta = atan0(0.5 * tan0(self.steering));
        let hb = self.heading + beta;
        let (c, s) = if hb.to_bits() == self.heading.to_bits() {
            (self.cos_h, self.sin_h)
        } else {
            (hb.cos(), hb.sin())
        };
        let vx = self.speed * c;
        let vy = self.speed * s;
        self.x += vx * dt;
        self.y += vy * dt;
        if let Some(imp) = self.impact.take() {
            self.x += imp[0];
            self.y += imp[1];
            self.crashed = true;
        }
        let old_heading = self.heading;
        self.heading += self.speed * sin0(beta) / (LENGTH / 2.0) * dt;
        self.speed += self.acceleration * dt;
        self.lane = road.closest_lane(self.x, self.y, self.heading);
        if self.heading.to_bits() != old_heading.to_bits() {
            self.refresh_direction();
        }
    }
}

/// `IDMVehicle` timer at construction: `(sum(position) * pi) % LANE_CHANGE_DELAY`.
pub fn initial_timer(x: f64, y: f64) -> f64 {
    ((x + y) * PI).rem_euclid(LANE_CHANGE_DELAY)
}

/// The road and its vehicles, plus reusable buffers for the per-frame neighbour index.
#[derive(Debug, Clone)]
pub struct Sim {
    pub road: Road,
    pub vehicles: Vec<Veh>,
    /// Index of the controlled vehicle in `vehicles`.
    pub ego: usize,
    /// `AbstractEnv.time` [s].
    pub time: f64,
    /// `AbstractEnv.steps`: frames simulated so far.
    pub frames: u64,
    // Neighbour index, rebuilt every frame without allocating.
    order: Vec<usize>,
    lane_members: Vec<Vec<usize>>,
    lane_xs: Vec<Vec<f64>>,
    pairs: Vec<(usize, usize)>,
}

impl Sim {
    pub fn new(road: Road, vehicles: Vec<Veh>, ego: usize, time: f64, frames: u64) -> Self {
        let n = vehicles.len();
        let lanes = road.lanes_count;
        Self {
            road,
            vehicles,
            ego,
            time,
            frames,
            order: (0..n).collect(),
            lane_members: (0..lanes).map(|_| Vec::with_capacity(n)).collect(),
            lane_xs: (0..lanes).map(|_| Vec::with_capacity(n)).collect(),
            pairs: Vec::with_capacity(16),
        }
    }

    /// Replace the scene, keeping (and resizing) the buffers.
    pub fn set_scene(
        &mut self,
        road: Road,
        vehicles: Vec<Veh>,
        ego: usize,
        time: f64,
        frames: u64,
    ) {
        let n = vehicles.len();
        self.lane_members
            .resize_with(road.lanes_count, || Vec::with_capacity(n));
        self.lane_xs
            .resize_with(road.lanes_count, || Vec::with_capacity(n));
        self.road = road;
        self.vehicles = vehicles;
        self.ego = ego;
        self.time = time;
        self.frames = frames;
        self.order.clear();
        self.order.extend(0..n);
    }

    /// One simulation frame: `road.act()` then `road.step(dt)`; the ego's action (already
    /// mapped to physical units) is forwarded first when given, as `AbstractEnv._simulate`.
    pub fn frame(&mut self, dt: f64, ego_action: Option<(f64, f64)>) {
        if let Some((acc, steer)) = ego_action {
            let ego = &mut self.vehicles[self.ego];
            ego.acceleration = acc;
            ego.steering = steer;
        }
        self.rebuild_index();
        // road.act(): in list order; IDM decisions of earlier vehicles are visible to later ones.
        for i in 0..self.vehicles.len() {
            if self.vehicles[i].is_idm() {
                self.idm_act(i);
            }
        }
        // road.step(dt)
        for v in &mut self.vehicles {
            v.step(dt, &self.road);
        }
        self.collisions(dt);
        self.frames += 1;
    }

    /// Sort vehicles by (x, index) and rebuild per-lane member lists: vehicle v is a member
    /// of lane l when `lane_l.on_lane(v.position, margin=1)`, the filter of
    /// `Road.neighbour_vehicles`.
    fn rebuild_index(&mut self) {
        self.rebuild_order_only();
        let vs = &self.vehicles;
        let order = &self.order;
        for l in 0..self.road.lanes_count {
            self.lane_members[l].clear();
            self.lane_xs[l].clear();
        }
        for &i in order.iter() {
            let v = &vs[i];
            for l in 0..self.road.lanes_count {
                if self.road.on_lane(l, v.x, v.y, 1.0) {
                    self.lane_members[l].push(i);
                    self.lane_xs[l].push(v.x);
                }
            }
        }
    }

    /// `Road.neighbour_vehicles(vehicle, lane_index)` from the index: the front vehicle has the
    /// smallest s >= s_ego (ties: the later one in the list), the rear one the largest s < s_ego
    /// (ties: the earlier one).
    #[inline]
    pub fn neighbours(&self, i: usize, lane: usize) -> (Option<usize>, Option<usize>) {
        let s = self.vehicles[i].x;
        let members = &self.lane_members[lane];
        let xs = &self.lane_xs[lane];
        let n = xs.len();
        let pos = xs.partition_point(|&x| x < s);
        let mut front = None;
        let mut k = pos;
        while k < n {
            let gx = xs[k];
            let mut end = k + 1;
            while end < n && xs[end] == gx {
                end += 1;
            }
            if let Some(m) = (k..end).rev().find(|&m| members[m] != i) {
                front = Some(members[m]);
                break;
            }
            k = end;
        }
        let rear = if pos > 0 {
            let gx = xs[pos - 1];
            let mut st = pos - 1;
            while st > 0 && xs[st - 1] == gx {
                st -= 1;
            }
            Some(members[st])
        } else {
            None
        };
        (front, rear)
    }

    /// The straightforward O(n) `Road.neighbour_vehicles`, for tests.
    #[cfg(test)]
    pub fn neighbours_naive(&self, i: usize, lane: usize) -> (Option<usize>, Option<usize>) {
        let s = self.vehicles[i].x;
        let (mut s_front, mut s_rear) = (None::<f64>, None::<f64>);
        let (mut v_front, mut v_rear) = (None, None);
        for (j, v) in self.vehicles.iter().enumerate() {
            if j == i || !self.road.on_lane(lane, v.x, v.y, 1.0) {
                continue;
            }
            let s_v = v.x;
            if s <= s_v && s_front.is_none_or(|f| s_v <= f) {
                s_front = Some(s_v);
                v_front = Some(j);
            }
            if s_v < s && s_rear.is_none_or(|r| s_v > r) {
                s_rear = Some(s_v);
                v_rear = Some(j);
            }
        }
        (v_front, v_rear)
    }

    /// Rebuild the neighbour index from the current state (tests).
    #[cfg(test)]
    pub fn refresh_index(&mut self) {
        self.rebuild_index();
    }

    /// `IDMVehicle.desired_gap(ego, front, projected=True)`.
    #[inline]
    fn desired_gap(&self, ego: usize, front: usize) -> f64 {
        let e = &self.vehicles[ego];
        let f = &self.vehicles[front];
        let ab = -COMFORT_ACC_MAX * COMFORT_ACC_MIN;
        let ev = e.velocity();
        let fv = f.velocity();
        let dv = (ev[0] - fv[0]) * e.cos_h + (ev[1] - fv[1]) * e.sin_h;
        DISTANCE_WANTED + e.speed * TIME_WANTED + e.speed * dv / (2.0 * ab.sqrt())
    }

    /// The free-road term of `IDMVehicle.acceleration` for `ego_vehicle` = `e`, as computed
    /// by the IDM vehicle whose exponent is `delta` (`self.DELTA` of the caller, not of
    /// `ego_vehicle`): `3 * (1 - (max(v, 0) / |not_zero(v0)|)^delta)`.
    #[inline]
    fn free_acceleration(&self, delta: f64, e: usize) -> f64 {
        let ev = &self.vehicles[e];
        // getattr(ego_vehicle, "target_speed", 0): the plain ego Vehicle has none.
        let target = if ev.is_idm() { ev.target_speed } else { 0.0 };
        let target = np_clip(target, 0.0, self.road.speed_limit);
        COMFORT_ACC_MAX * (1.0 - (py_max(ev.speed, 0.0) / not_zero(target).abs()).powf(delta))
    }

    /// `IDMVehicle.acceleration(ego_vehicle=e, front_vehicle)` given its free-road term.
    #[inline]
    fn acceleration_from(&self, free: f64, e: usize, front: Option<usize>) -> f64 {
        let mut acc = free;
        if let Some(f) = front {
            let d = self.vehicles[f].x - self.vehicles[e].x; // lane_distance_to, straight lane
            let r = self.desired_gap(e, f) / not_zero(d);
            acc -= COMFORT_ACC_MAX * (r * r);
        }
        acc
    }

    /// `ControlledVehicle.steering_control(target_lane_index)`.
    #[inline]
    fn steering_control(&self, i: usize, target_lane: usize) -> f64 {
        let v = &self.vehicles[i];
        let lat = v.y - self.road.lane_y(target_lane);
        let _lane_next_coords = v.x + v.speed * TAU_PURSUIT; // heading_at is constant (0)
        let lane_future_heading = 0.0;
        let lateral_speed_command = -KP_LATERAL * lat;
        let heading_command = asin0(np_clip(
            lateral_speed_command / not_zero(v.speed),
            -1.0,
            1.0,
        ));
        let heading_ref = lane_future_heading + np_clip(heading_command, -PI / 4.0, PI / 4.0);
        let heading_rate_command = KP_HEADING * wrap0(heading_ref - v.heading);
        let slip_angle = asin0(np_clip(
            LENGTH / 2.0 / not_zero(v.speed) * heading_rate_command,
            -1.0,
            1.0,
        ));
        let steering_angle = atan0(2.0 * tan0(slip_angle));
        np_clip(steering_angle, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)
    }

    /// `IDMVehicle.act()`.
    fn idm_act(&mut self, i: usize) {
        if self.vehicles[i].crashed {
            return;
        }
        // The free-road term depends on speed and target speed only: compute it once per act.
        let free = self.free_acceleration(self.vehicles[i].delta, i);
        // follow_road(): the straight road has no successor, next_lane returns the same lane.
        if self.vehicles[i].enable_lane_change {
            self.change_lane_policy(i, free);
        }
        let v = &self.vehicles[i];
        let (lane, target_lane) = (v.lane, v.target_lane);
        let steering = np_clip(
            self.steering_control(i, target_lane),
            -MAX_STEERING_ANGLE,
            MAX_STEERING_ANGLE,
        );
        let (front, _rear) = self.neighbours(i, lane);
        let mut acc = self.acceleration_from(free, i, front);
        if lane != target_lane {
            let (front, _rear) = self.neighbours(i, target_lane);
            let target_acc = self.acceleration_from(free, i, front);
            acc = py_min(acc, target_acc);
        }
        let acc = np_clip(acc, -ACC_MAX, ACC_MAX);
        let v = &mut self.vehicles[i];
        v.steering = steering;
        v.acceleration = acc;
    }

    /// `IDMVehicle.change_lane_policy()`.
    fn change_lane_policy(&mut self, i: usize, free: f64) {
        let me = &self.vehicles[i];
        if me.lane != me.target_lane {
            // Abort if another controlled vehicle is already changing into the same lane close
            // ahead (the plain ego Vehicle is not a ControlledVehicle).
            let target = me.target_lane;
            for (j, v) in self.vehicles.iter().enumerate() {
                if j != i && v.lane != target && v.is_idm() && v.target_lane == target {
                    let d = v.x - me.x;
                    let d_star = self.desired_gap(i, j);
                    if 0.0 < d && d < d_star {
                        self.vehicles[i].target_lane = self.vehicles[i].lane;
                        break;
                    }
                }
            }
            return;
        }
        // utils.do_every(LANE_CHANGE_DELAY, timer) is `LANE_CHANGE_DELAY < timer`.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(LANE_CHANGE_DELAY < me.timer) {
            return;
        }
        self.vehicles[i].timer = 0.0;
        let lane = self.vehicles[i].lane;
        // RoadNetwork.side_lanes: left (id - 1) first, then right (id + 1).
        let mut candidates = [None, None];
        if lane > 0 {
            candidates[0] = Some(lane - 1);
        }
        if lane + 1 < self.road.lanes_count {
            candidates[1] = Some(lane + 1);
        }
        for cand in candidates.into_iter().flatten() {
            let me = &self.vehicles[i];
            if !self.road.is_reachable_from(cand, me.x, me.y) {
                continue;
            }
            if me.speed.abs() < 1.0 {
                continue;
            }
            if self.mobil(i, cand, free) {
                self.vehicles[i].target_lane = cand;
            }
        }
    }

    /// `IDMVehicle.mobil(lane_index)` (no route: the route branch never runs).
    /// `free` is vehicle i's own free-road term; each follower's is computed once and reused
    /// (the same pure expression Python evaluates twice).
    fn mobil(&self, i: usize, cand: usize, free: f64) -> bool {
        let delta = self.vehicles[i].delta;
        let (new_preceding, new_following) = self.neighbours(i, cand);
        let (new_following_a, new_following_pred_a) = match new_following {
            None => (0.0, 0.0),
            Some(f) => {
                let ff = self.free_acceleration(delta, f);
                (
                    self.acceleration_from(ff, f, new_preceding),
                    self.acceleration_from(ff, f, Some(i)),
                )
            }
        };
        if new_following_pred_a < -LANE_CHANGE_MAX_BRAKING_IMPOSED {
            return false;
        }
        let (old_preceding, old_following) = self.neighbours(i, self.vehicles[i].lane);
        let self_pred_a = self.acceleration_from(free, i, new_preceding);
        let self_a = self.acceleration_from(free, i, old_preceding);
        let (old_following_a, old_following_pred_a) = match old_following {
            None => (0.0, 0.0),
            Some(f) => {
                let ff = self.free_acceleration(delta, f);
                (
                    self.acceleration_from(ff, f, Some(i)),
                    self.acceleration_from(ff, f, old_preceding),
                )
            }
        };
        let jerk = self_pred_a - self_a
            + POLITENESS
                * (new_following_pred_a - new_following_a + old_following_pred_a - old_following_a);
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        let accept = !(jerk < LANE_CHANGE_MIN_ACC_GAIN);
        accept
    }

    /// The pairwise loop of `Road.step`: `vehicles[i].handle_collisions(vehicles[j], dt)` for
    /// i < j in list order. Pairs whose longitudinal gap exceeds every possible spherical
    /// pre-check radius are skipped; the rest run the exact check in (i, j) order.
    fn collisions(&mut self, dt: f64) {
        let diag = (LENGTH * LENGTH + WIDTH * WIDTH).sqrt();
        let n = self.vehicles.len();
        if n < 2 {
            return;
        }
        self.rebuild_order_only();
        let max_reach = self
            .vehicles
            .iter()
            .map(|v| v.speed * dt)
            .fold(0.0f64, |a, b| if b > a { b } else { a });
        let bound = diag + max_reach + 1e-6;
        self.pairs.clear();
        for a in 0..n {
            let ia = self.order[a];
            let xa = self.vehicles[ia].x;
            for b in a + 1..n {
                let ib = self.order[b];
                if self.vehicles[ib].x - xa > bound {
                    break;
                }
                let (i, j) = if ia < ib { (ia, ib) } else { (ib, ia) };
                let (vi, vj) = (&self.vehicles[i], &self.vehicles[j]);
                let (dx, dy) = (vj.x - vi.x, vj.y - vi.y);
                // RoadObject._is_colliding fast spherical pre-check.
                if (dx * dx + dy * dy).sqrt() > (diag + diag) / 2.0 + vi.speed * dt {
                    continue;
                }
                self.pairs.push((i, j));
            }
        }
        if self.pairs.is_empty() {
            return;
        }
        self.pairs.sort_unstable();
        for k in 0..self.pairs.len() {
            let (i, j) = self.pairs[k];
            let (a, b) = (&self.vehicles[i], &self.vehicles[j]);
            let va = a.velocity();
            let vb = b.velocity();
            let (intersecting, will_intersect, translation) = are_polygons_intersecting(
                &polygon(a),
                &polygon(b),
                [va[0] * dt, va[1] * dt],
                [vb[0] * dt, vb[1] * dt],
            );
            if will_intersect {
                let t = translation;
                self.vehicles[i].impact = Some([t[0] / 2.0, t[1] / 2.0]);
                self.vehicles[j].impact = Some([-t[0] / 2.0, -t[1] / 2.0]);
            }
            if intersecting {
                self.vehicles[i].crashed = true;
                self.vehicles[j].crashed = true;
            }
        }
    }

    /// Sort `order` by (x, index): insertion sort, since the order is nearly sorted from one
    /// frame to the next.
    fn rebuild_order_only(&mut self) {
        let vs = &self.vehicles;
        let order = &mut self.order;
        let key_lt = |a: usize, b: usize| vs[a].x < vs[b].x || (vs[a].x == vs[b].x && a < b);
        for k in 1..order.len() {
            let cur = order[k];
            let mut j = k;
            while j > 0 && key_lt(cur, order[j - 1]) {
                order[j] = order[j - 1];
                j -= 1;
            }
            order[j] = cur;
        }
    }

    /// The naive all-pairs collision loop (tests): same result as [`Sim::collisions`].
    #[cfg(test)]
    pub fn collisions_naive(&mut self, dt: f64) {
        let diag = (LENGTH * LENGTH + WIDTH * WIDTH).sqrt();
        let n = self.vehicles.len();
        for i in 0..n {
            for j in i + 1..n {
                let (a, b) = (&self.vehicles[i], &self.vehicles[j]);
                let (dx, dy) = (b.x - a.x, b.y - a.y);
                if (dx * dx + dy * dy).sqrt() > (diag + diag) / 2.0 + a.speed * dt {
                    continue;
                }
                let va = a.velocity();
                let vb = b.velocity();
                let (intersecting, will, t) = are_polygons_intersecting(
                    &polygon(a),
                    &polygon(b),
                    [va[0] * dt, va[1] * dt],
                    [vb[0] * dt, vb[1] * dt],
                );
                if will {
                    self.vehicles[i].impact = Some([t[0] / 2.0, t[1] / 2.0]);
                    self.vehicles[j].impact = Some([-t[0] / 2.0, -t[1] / 2.0]);
                }
                if intersecting {
                    self.vehicles[i].crashed = true;
                    self.vehicles[j].crashed = true;
                }
            }
        }
    }

    /// Run the fast collision pass (tests).
    #[cfg(test)]
    pub fn collisions_fast(&mut self, dt: f64) {
        self.collisions(dt);
    }
}
