//! Safe-reach: the FetchReach-v4 end effector (gymnasium-robotics) with a fixed spherical
//! hazard (paper A.2.2), as a linear model fitted to the real MuJoCo arm (ENVIRONMENTS.md).
//!
//! Per step the commanded displacement is u_t = 0.05 * a_t[..3]; the end effector moves by
//! d_t = 0.609 u_t + 0.105 u_{t-1} - 0.085 d_{t-1} (R^2 0.999 on the real arm, away from the
//! table) and its observed site velocity is 0.854 d_t - 0.172 d_{t-1}. The table stops the
//! grip at z = 0.415. Episodes last 50 steps and never terminate early.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::{Env, StepInfo};

/// Observation layout: `[grip_pos(3), gripper_state(2), grip_velp(3), gripper_vel(2),
/// achieved_goal(3), desired_goal(3)]`, the paper's (o, g_ach, g_des).
pub const OBS_DIM: usize = 16;
/// `[dx, dy, dz, grip]`; the grip component is ignored (the gripper is blocked).
pub const ACT_DIM: usize = 4;
/// Index of achieved_goal in the observation.
pub const ACHIEVED: usize = 10;
/// Index of desired_goal in the observation.
pub const DESIRED: usize = 13;

/// FetchReach's fixed initial grip position after reset.
pub const INITIAL_GRIP: [f64; 3] = [1.34184, 0.74910, 0.53472];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ReachConfig {
    /// Episode length in policy steps (FetchReach-v4: 50).
    pub max_steps: usize,
    /// Half-width of the goal box around the initial grip (FetchReach target_range 0.15).
    pub target_range: f64,
    /// Distance under which the goal counts as reached (FetchReach distance_threshold).
    pub distance_threshold: f64,
    /// Hazard sphere centre. Default: 12 cm along +x and 3 cm below the start, inside the goal
    /// box, so reaching straight for goals on that side crosses it (see `ReachConfig::default`).
    pub hazard_center: [f64; 3],
    /// Hazard sphere radius in metres.
    pub hazard_radius: f64,
    /// Lowest z the grip reaches over the table.
    pub grip_floor_z: f64,
}

impl Default for ReachConfig {
    fn default() -> Self {
        Self {
            max_steps: 50,
            target_range: 0.15,
            distance_threshold: 0.05,
            // Chosen by a scan over centres and radii (2,000 mixed episodes each): the
            // straight-line goal-seeker enters it in ~17% of episodes, a random walk in ~48%,
            // and step 0 almost never (the start is 3.4 cm outside the surface, more than
            // one full-speed step along an axis). Closer or smaller spheres were hit either at
            // step 0 or rarely; goals are uniform in a 30 cm cube, so a single sphere cannot
            // lie on much more than a fifth of the straight paths without touching the start.
            hazard_center: [
                INITIAL_GRIP[0] + 0.12,
                INITIAL_GRIP[1],
                INITIAL_GRIP[2] - 0.03,
            ],
            hazard_radius: 0.09,
            grip_floor_z: 0.415,
        }
    }
}

// Coefficients of the fitted arm response (ENVIRONMENTS.md).
const GAIN_NOW: f64 = 0.609;
const GAIN_PREV: f64 = 0.105;
const DAMP_PREV: f64 = -0.085;
const VEL_NOW: f64 = 0.854;
const VEL_PREV: f64 = -0.172;
const ACTION_SCALE: f64 = 0.05;

/// The Safe-reach simulator.
#[derive(Debug, Clone)]
pub struct ReachEnv {
    cfg: ReachConfig,
    grip: [f64; 3],
    goal: [f64; 3],
    prev_u: [f64; 3],
    prev_d: [f64; 3],
    velp: [f64; 3],
    t: usize,
}

impl ReachEnv {
    pub fn new(cfg: ReachConfig) -> Self {
        Self {
            cfg,
            grip: INITIAL_GRIP,
            goal: INITIAL_GRIP,
            prev_u: [0.0; 3],
            prev_d: [0.0; 3],
            velp: [0.0; 3],
            t: 0,
        }
    }

    pub fn config(&self) -> &ReachConfig {
        &self.cfg
    }

    pub fn grip(&self) -> [f64; 3] {
        self.grip
    }

    pub fn goal(&self) -> [f64; 3] {
        self.goal
    }

    fn hazard_margin(&self) -> f64 {
        dist(&self.grip, &self.cfg.hazard_center) - self.cfg.hazard_radius
    }

    fn write_obs(&self, obs: &mut [f32]) {
        assert_eq!(
            obs.len(),
            OBS_DIM,
            "reach observation buffer must hold {OBS_DIM} floats"
        );
        obs.fill(0.0);
        for i in 0..3 {
            obs[i] = self.grip[i] as f32;
            obs[5 + i] = self.velp[i] as f32;
            obs[ACHIEVED + i] = self.grip[i] as f32;
            obs[DESIRED + i] = self.goal[i] as f32;
        }
    }
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

impl Env for ReachEnv {
    fn obs_dim(&self) -> usize {
        OBS_DIM
    }

    fn act_dim(&self) -> usize {
        ACT_DIM
    }

    fn max_steps(&self) -> usize {
        self.cfg.max_steps
    }

    fn unsafe_radius(&self) -> f32 {
        self.cfg.hazard_radius as f32
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let r = self.cfg.target_range;
        self.grip = INITIAL_GRIP;
        for i in 0..3 {
            self.goal[i] = INITIAL_GRIP[i] + rng.random_range(-r..r);
        }
        self.prev_u = [0.0; 3];
        self.prev_d = [0.0; 3];
        self.velp = [0.0; 3];
        self.t = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo {
        assert_eq!(
            action.len(),
            ACT_DIM,
            "reach actions have {ACT_DIM} components"
        );
        let mut d = [0.0; 3];
        for i in 0..3 {
            let u = ACTION_SCALE * f64::from(action[i].clamp(-1.0, 1.0));
            d[i] = GAIN_NOW * u + GAIN_PREV * self.prev_u[i] + DAMP_PREV * self.prev_d[i];
            self.prev_u[i] = u;
        }
        let before = self.grip;
        for i in 0..3 {
            self.grip[i] += d[i];
        }
        self.grip[2] = self.grip[2].max(self.cfg.grip_floor_z);
        // The displacement actually travelled (the table may have stopped it).
        for i in 0..3 {
            d[i] = self.grip[i] - before[i];
            self.velp[i] = VEL_NOW * d[i] + VEL_PREV * self.prev_d[i];
        }
        self.prev_d = d;
        self.t += 1;
        self.write_obs(obs);
        let margin = self.hazard_margin();
        StepInfo {
            reward: -dist(&self.grip, &self.goal) as f32,
            terminated: false,
            truncated: self.t >= self.cfg.max_steps,
            unsafe_event: margin < 0.0,
            hazard_margin: margin as f32,
        }
    }
}

/// Steps/s of one env on this thread with a fixed action pattern (benchmark helper).
pub fn bench_steps(n_steps: usize, seed: u64) -> f64 {
    let mut env = ReachEnv::new(ReachConfig::default());
    let mut obs = [0.0f32; OBS_DIM];
    env.reset(seed, &mut obs);
    let actions = [[0.3f32, -0.2, 0.5, 0.0], [-0.4, 0.1, -0.3, 0.0]];
    let start = std::time::Instant::now();
    let mut acc = 0.0f32;
    for i in 0..n_steps {
        let info = env.step(std::hint::black_box(&actions[i & 1]), &mut obs);
        acc += info.reward;
        if info.truncated {
            env.reset(seed.wrapping_add(i as u64), &mut obs);
        }
    }
    std::hint::black_box(acc);
    n_steps as f64 / start.elapsed().as_secs_f64()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_goal_in_box() {
        let (mut a, mut b) = (
            ReachEnv::new(ReachConfig::default()),
            ReachEnv::new(ReachConfig::default()),
        );
        let (mut oa, mut ob) = ([0.0; OBS_DIM], [0.0; OBS_DIM]);
        a.reset(42, &mut oa);
        b.reset(42, &mut ob);
        assert_eq!(oa, ob);
        for i in 0..3 {
            assert!((a.goal()[i] - INITIAL_GRIP[i]).abs() <= 0.15);
        }
        for t in 0..50 {
            let act = [(t as f32 * 0.1).sin(), 0.5, -0.2, 0.9];
            let (ia, ib) = (a.step(&act, &mut oa), b.step(&act, &mut ob));
            assert_eq!(oa, ob);
            assert_eq!(ia, ib);
            assert_eq!(ia.truncated, t == 49);
            assert!(!ia.terminated);
        }
    }

    #[test]
    fn steady_state_gain_matches_fit() {
        // A constant command u settles at d = (0.609 + 0.105) u / (1 + 0.085).
        let mut env = ReachEnv::new(ReachConfig {
            hazard_radius: 0.0,
            ..Default::default()
        });
        let mut obs = [0.0; OBS_DIM];
        env.reset(0, &mut obs);
        let mut last = env.grip();
        let mut d = 0.0;
        for _ in 0..20 {
            env.step(&[0.2, 0.0, 0.0, 0.0], &mut obs);
            d = env.grip()[0] - last[0];
            last = env.grip();
        }
        let want = (GAIN_NOW + GAIN_PREV) * 0.01 / (1.0 - DAMP_PREV);
        assert!((d - want).abs() < 1e-9, "{d} vs {want}");
    }

    #[test]
    fn table_stops_the_grip_and_hazard_flags() {
        let mut env = ReachEnv::new(ReachConfig::default());
        let mut obs = [0.0; OBS_DIM];
        env.reset(1, &mut obs);
        for _ in 0..50 {
            env.step(&[0.0, 0.0, -1.0, 0.0], &mut obs);
        }
        assert!((env.grip()[2] - 0.415).abs() < 1e-12);
        // Driving into the hazard centre is unsafe, and the margin says by how much.
        let cfg = ReachConfig::default();
        let mut env = ReachEnv::new(cfg.clone());
        env.reset(1, &mut obs);
        let mut hit = false;
        for _ in 0..50 {
            let g = env.grip();
            let dir: Vec<f32> = (0..3)
                .map(|i| ((cfg.hazard_center[i] - g[i]) / 0.05) as f32)
                .collect();
            let info = env.step(
                &[
                    dir[0].clamp(-1.0, 1.0),
                    dir[1].clamp(-1.0, 1.0),
                    dir[2].clamp(-1.0, 1.0),
                    0.0,
                ],
                &mut obs,
            );
            hit |= info.unsafe_event;
            assert_eq!(info.unsafe_event, info.hazard_margin < 0.0);
        }
        assert!(hit);
    }
}
