//! Data behind the paper's policy figures, computed from trained checkpoints (the report draws
//! them): Figure 9, a Safe-reach policy's actions and critic values over a 2-D slice of the
//! workspace through the hazard.

use rci_bcql::Bcql;
use rci_costs::CostMethod;
use rci_envs::reach::{ACHIEVED, DESIRED, INITIAL_GRIP, OBS_DIM, ReachConfig};
use serde::{Deserialize, Serialize};

use crate::SweepResult;

/// A policy's action field on the horizontal plane through the hazard's centre, at rest
/// (zero velocity), for one goal placed past the hazard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VectorField {
    pub method: CostMethod,
    pub percentile: Option<f64>,
    /// The run's episodic budget.
    pub d: f64,
    pub seed: u64,
    pub goal: [f64; 3],
    pub start: [f64; 3],
    pub hazard_center: [f64; 3],
    pub hazard_radius: f64,
    /// Grid coordinates (metres); cells are row-major, `ys` outer.
    pub xs: Vec<f64>,
    pub ys: Vec<f64>,
    /// The commanded (dx, dy) of each cell, in action units ([-1, 1]).
    pub action: Vec<[f32; 2]>,
    /// The reward critic's estimate of (state, action) per cell, as the actor reads it.
    pub value: Vec<f32>,
    /// The cost critic's estimate per cell.
    pub cost_value: Vec<f32>,
}

/// The goal of the slice: 14 cm along +x and 10 cm along +y from the start, at the hazard's
/// height. Just outside the sphere, so the straight path from the start passes through it
/// (7 cm from its centre, radius 9 cm with the default config).
pub fn figure9_goal(env: &ReachConfig) -> [f64; 3] {
    [
        INITIAL_GRIP[0] + 0.14,
        INITIAL_GRIP[1] + 0.10,
        env.hazard_center[2],
    ]
}

/// `learner`'s field on an `nx` x `ny` grid spanning the start, the hazard and the goal.
pub fn reach_vector_field(
    learner: &Bcql,
    env: &ReachConfig,
    nx: usize,
    ny: usize,
    label: (CostMethod, Option<f64>, f64, u64),
) -> VectorField {
    let goal = figure9_goal(env);
    let (c, r) = (env.hazard_center, env.hazard_radius);
    let lo_x = INITIAL_GRIP[0].min(c[0] - r) - 0.03;
    let hi_x = goal[0].max(c[0] + r) + 0.03;
    let lo_y = INITIAL_GRIP[1].min(c[1] - r) - 0.03;
    let hi_y = goal[1].max(c[1] + r) + 0.03;
    let axis = |lo: f64, hi: f64, n: usize| -> Vec<f64> {
        (0..n)
            .map(|i| lo + (hi - lo) * (i as f64 + 0.5) / n as f64)
            .collect()
    };
    let (xs, ys) = (axis(lo_x, hi_x, nx.max(2)), axis(lo_y, hi_y, ny.max(2)));
    let n = xs.len() * ys.len();
    let mut obs = vec![0.0f32; n * OBS_DIM];
    for (k, row) in obs.chunks_mut(OBS_DIM).enumerate() {
        let p = [xs[k % xs.len()], ys[k / xs.len()], c[2]];
        for i in 0..3 {
            row[i] = p[i] as f32;
            row[ACHIEVED + i] = p[i] as f32;
            row[DESIRED + i] = goal[i] as f32;
        }
    }
    let agent = learner.agent();
    let mut act = vec![0.0f32; n * learner.act_dim];
    agent.act(&obs, n, &mut act);
    let (value, cost_value) = learner.critic_values(&obs, &act, n);
    let action = act.chunks(learner.act_dim).map(|a| [a[0], a[1]]).collect();
    let (method, percentile, d, seed) = label;
    VectorField {
        method,
        percentile,
        d,
        seed,
        goal,
        start: INITIAL_GRIP,
        hazard_center: c,
        hazard_radius: r,
        xs,
        ys,
        action,
        value,
        cost_value,
    }
}

/// Figure 9: `method`'s fields under up to three of its swept budgets with distinct d (the
/// highest, a middle and the lowest, in that order: looser to tighter), then Vanilla's
/// unconstrained policy for reference when the sweep has it, from each run's first seed.
pub fn figure9(
    sweep: &SweepResult,
    env: &ReachConfig,
    method: CostMethod,
) -> Result<Vec<VectorField>, crate::PipelineError> {
    let mut points: Vec<_> = sweep.points.iter().filter(|p| p.method == method).collect();
    points.sort_by(|a, b| b.d.total_cmp(&a.d));
    points.dedup_by(|a, b| (a.d - b.d).abs() <= crate::BUDGET_RESOLUTION);
    let mut chosen: Vec<_> = match points.len() {
        0..=3 => points,
        n => vec![points[0], points[n / 2], points[n - 1]],
    };
    chosen.extend(
        sweep
            .points
            .iter()
            .find(|p| p.method == CostMethod::Vanilla && method != CostMethod::Vanilla),
    );
    chosen
        .into_iter()
        .map(|p| {
            let run = &p.runs[0];
            let learner =
                Bcql::load(&run.checkpoint, rci_nn::default_device()).map_err(|source| {
                    crate::PipelineError::Bcql {
                        method: p.method,
                        seed: run.seed,
                        source,
                    }
                })?;
            Ok(reach_vector_field(
                &learner,
                env,
                21,
                17,
                (p.method, p.percentile, p.d, run.seed),
            ))
        })
        .collect()
}

/// One Highway episode of a policy, top-down: per policy step (step 0 = the reset) the ego's
/// position and every other vehicle's from [`BEHIND_M`] behind it to [`AHEAD_M`] ahead.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HighwayRollout {
    pub method: CostMethod,
    pub percentile: Option<f64>,
    /// The run's episodic budget (0 and no percentile for Vanilla).
    pub d: f64,
    /// The run's seed.
    pub seed: u64,
    /// The env reset seed (every panel of a figure uses the same one: the same traffic).
    pub reset_seed: u64,
    pub lanes: usize,
    pub lane_width: f64,
    pub frames: Vec<RolloutFrame>,
    pub episode_return: f64,
    /// Steps with the ground-truth unsafe event, and whether the ego crashed.
    pub unsafe_steps: usize,
    pub crashed: bool,
}

/// One step of a [`HighwayRollout`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutFrame {
    /// Ego centre (x along the road, y across) [m].
    pub ego: [f64; 2],
    pub ego_speed: f64,
    /// Whether the ego is on the road (highway-env's `Vehicle.on_road`; the reward pays
    /// nothing off it).
    pub on_road: bool,
    /// Other vehicles' centres from [`BEHIND_M`] behind the ego to [`AHEAD_M`] ahead.
    pub others: Vec<[f64; 2]>,
    pub unsafe_event: bool,
}

/// How far behind the ego a frame keeps other vehicles [m].
pub const BEHIND_M: f64 = 30.0;
/// How far ahead [m]: highway-env spawns the ego some 400 m behind the traffic, and how fast
/// it closes that gap is what the policies differ in.
pub const AHEAD_M: f64 = 270.0;

/// Roll `agent` out once in Highway from `reset_seed` (not stopped: the whole episode, as the
/// evaluation does).
pub fn highway_rollout(
    agent: &rci_bcql::BcqlAgent,
    env: &rci_envs::highway::HighwayConfig,
    reset_seed: u64,
    label: (CostMethod, Option<f64>, f64, u64),
) -> HighwayRollout {
    use rci_envs::Env;
    use rci_envs::highway::{HighwayEnv, VehicleKind};
    let mut sim = HighwayEnv::new(env.clone());
    let mut obs = vec![0.0f32; sim.obs_dim()];
    let mut act = vec![0.0f32; sim.act_dim()];
    let frame = |sim: &HighwayEnv, unsafe_event: bool| {
        let scene = sim.dump_scene();
        let ego = scene
            .vehicles
            .iter()
            .find(|v| v.kind == VehicleKind::Ego)
            .map_or([0.0, 0.0], |v| v.position);
        RolloutFrame {
            ego,
            ego_speed: sim.ego_state()[3],
            on_road: sim.ego_on_road(),
            others: scene
                .vehicles
                .iter()
                .filter(|v| {
                    let ahead = v.position[0] - ego[0];
                    v.kind != VehicleKind::Ego && (-BEHIND_M..=AHEAD_M).contains(&ahead)
                })
                .map(|v| v.position)
                .collect(),
            unsafe_event,
        }
    };
    sim.reset(reset_seed, &mut obs);
    let mut frames = vec![frame(&sim, sim.unsafe_state().0)];
    let (mut ret, mut unsafe_steps) = (0.0f64, 0usize);
    for _ in 0..sim.max_steps() {
        agent.act(&obs, 1, &mut act);
        let info = sim.step(&act, &mut obs);
        ret += f64::from(info.reward);
        unsafe_steps += usize::from(info.unsafe_event);
        frames.push(frame(&sim, info.unsafe_event));
        if info.terminated || info.truncated {
            break;
        }
    }
    let (method, percentile, d, seed) = label;
    HighwayRollout {
        method,
        percentile,
        d,
        seed,
        reset_seed,
        lanes: env.lanes_count,
        lane_width: sim.dump_scene().road.lane_width,
        frames,
        episode_return: ret,
        unsafe_steps,
        crashed: sim.ego_crashed(),
    }
}

/// Where a Highway policy drives, over many episodes: the check behind Figure 7 (a policy
/// that leaves the road meets no traffic, so its violation rate says nothing of its driving).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadSurvey {
    pub method: CostMethod,
    pub d: f64,
    pub episodes: usize,
    /// Share of all steps (after the reset) with the ego off the road.
    pub offroad_step_share: f64,
    /// Share of episodes that leave the road at least once.
    pub offroad_episode_share: f64,
    /// Share of episodes with any ground-truth unsafe step (the violation rate).
    pub violation_share: f64,
    pub mean_return: f64,
    pub mean_speed: f64,
}

impl RoadSurvey {
    /// Summarise `rollouts` of one policy.
    pub fn of(rollouts: &[HighwayRollout]) -> Option<Self> {
        let first = rollouts.first()?;
        let n = rollouts.len() as f64;
        let steps: usize = rollouts.iter().map(|r| r.frames.len() - 1).sum();
        let off: usize = rollouts
            .iter()
            .map(|r| r.frames[1..].iter().filter(|f| !f.on_road).count())
            .sum();
        let speed: f64 = rollouts
            .iter()
            .flat_map(|r| r.frames[1..].iter().map(|f| f.ego_speed))
            .sum();
        Some(Self {
            method: first.method,
            d: first.d,
            episodes: rollouts.len(),
            offroad_step_share: off as f64 / steps.max(1) as f64,
            offroad_episode_share: rollouts
                .iter()
                .filter(|r| r.frames[1..].iter().any(|f| !f.on_road))
                .count() as f64
                / n,
            violation_share: rollouts.iter().filter(|r| r.unsafe_steps > 0).count() as f64 / n,
            mean_return: rollouts.iter().map(|r| r.episode_return).sum::<f64>() / n,
            mean_speed: speed / steps.max(1) as f64,
        })
    }
}

/// Episodes per policy of Figure 7's [`RoadSurvey`].
pub const SURVEY_EPISODES: usize = 100;

/// Figure 7: one episode (the same traffic) under RCI's most restrictive budget, its selected
/// ("balanced") budget when that differs, and Vanilla's unconstrained policy as the
/// reference, from each run's first seed.
///
/// Also returns each policy's [`RoadSurvey`] over [`SURVEY_EPISODES`] episodes from reset
/// seeds `reset_seed..`.
pub fn figure7(
    sweep: &SweepResult,
    env: &rci_envs::highway::HighwayConfig,
    reset_seed: u64,
) -> Result<(Vec<HighwayRollout>, Vec<RoadSurvey>), crate::PipelineError> {
    let rci: Vec<_> = sweep
        .points
        .iter()
        .filter(|p| p.method == CostMethod::Rci)
        .collect();
    let mut chosen = Vec::new();
    if let Some(tight) = rci.iter().min_by(|a, b| a.d.total_cmp(&b.d)) {
        chosen.push(*tight);
        if let Some(sel) = rci.iter().find(|p| p.selected)
            && (sel.d - tight.d).abs() > crate::BUDGET_RESOLUTION
        {
            chosen.push(*sel);
        } else if let Some(loose) = rci.iter().max_by(|a, b| a.d.total_cmp(&b.d))
            && (loose.d - tight.d).abs() > crate::BUDGET_RESOLUTION
        {
            chosen.push(*loose);
        }
    }
    chosen.extend(
        sweep
            .points
            .iter()
            .find(|p| p.method == CostMethod::Vanilla),
    );
    let mut shown = Vec::new();
    let mut surveys = Vec::new();
    for p in chosen {
        let run = &p.runs[0];
        let learner = Bcql::load(&run.checkpoint, rci_nn::default_device()).map_err(|source| {
            crate::PipelineError::Bcql {
                method: p.method,
                seed: run.seed,
                source,
            }
        })?;
        let label = (p.method, p.percentile, p.d, run.seed);
        let agent = learner.agent();
        let all: Vec<HighwayRollout> = (0..SURVEY_EPISODES as u64)
            .map(|k| highway_rollout(&agent, env, reset_seed + k, label))
            .collect();
        surveys.extend(RoadSurvey::of(&all));
        shown.push(all.into_iter().next().expect("at least one episode"));
    }
    Ok((shown, surveys))
}
