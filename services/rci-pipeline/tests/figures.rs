//! The data behind Figures 7 and 9 from an (untrained) learner: the shapes, the geometry the
//! figures claim, and the episode bookkeeping.

use rci_bcql::Bcql;
use rci_costs::CostMethod;
use rci_envs::reach::{INITIAL_GRIP, ReachConfig};
use rci_envs::{EnvConfig, EnvKind};
use rci_pipeline::{
    AHEAD_M, BEHIND_M, LearnerPreset, figure9_goal, highway_rollout, reach_vector_field,
};

fn learner(kind: EnvKind, obs: usize, act: usize) -> Bcql {
    let mut cfg = LearnerPreset::Quick.config(kind);
    cfg.critic_hidden = vec![16, 16];
    cfg.actor_hidden = vec![16, 16];
    cfg.vae_hidden = 16;
    Bcql::new(cfg, obs, act, 0.0, tch::Device::Cpu).unwrap()
}

#[test]
fn the_reach_slice_puts_the_hazard_on_the_straight_path_and_fills_the_grid() {
    let env = ReachConfig::default();
    let goal = figure9_goal(&env);
    let c = env.hazard_center;
    let d = |a: [f64; 3], b: [f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    assert!(
        d(goal, c) > env.hazard_radius,
        "the goal lies outside the hazard"
    );
    assert!(
        (0..3).all(|i| (goal[i] - INITIAL_GRIP[i]).abs() <= env.target_range),
        "the goal is one the env can draw"
    );
    // The straight path from the start (in the plane) passes inside the sphere.
    let closest = (0..=100)
        .map(|k| {
            let s = f64::from(k) / 100.0;
            let p = [
                INITIAL_GRIP[0] + s * (goal[0] - INITIAL_GRIP[0]),
                INITIAL_GRIP[1] + s * (goal[1] - INITIAL_GRIP[1]),
                c[2],
            ];
            d(p, c)
        })
        .fold(f64::INFINITY, f64::min);
    assert!(closest < env.hazard_radius, "closest approach {closest}");

    let l = learner(EnvKind::Reach, 16, 4);
    let f = reach_vector_field(&l, &env, 9, 7, (CostMethod::Rci, Some(30.0), 0.5, 3));
    assert_eq!((f.xs.len(), f.ys.len()), (9, 7));
    assert_eq!(f.action.len(), 63);
    assert_eq!((f.value.len(), f.cost_value.len()), (63, 63));
    assert!(f.value.iter().chain(&f.cost_value).all(|v| v.is_finite()));
    // The grid spans the start, the hazard and the goal.
    let (x0, x1) = (f.xs[0], f.xs[8]);
    let (y0, y1) = (f.ys[0], f.ys[6]);
    for p in [INITIAL_GRIP, goal, c] {
        assert!(x0 < p[0] && p[0] < x1 && y0 < p[1] && p[1] < y1, "{p:?}");
    }
    assert_eq!(
        (f.method, f.percentile, f.d, f.seed),
        (CostMethod::Rci, Some(30.0), 0.5, 3)
    );
}

#[test]
fn a_highway_rollout_records_every_step_and_only_the_traffic_in_view() {
    let EnvConfig::Highway(env) = EnvConfig::default_for(EnvKind::Highway) else {
        unreachable!()
    };
    let l = learner(EnvKind::Highway, 35, 2);
    let r = highway_rollout(&l.agent(), &env, 11, (CostMethod::Vanilla, None, 0.0, 0));
    assert!(r.frames.len() >= 2 && r.frames.len() <= env.duration + 1);
    assert_eq!(r.lanes, env.lanes_count);
    assert_eq!(
        r.unsafe_steps,
        r.frames[1..].iter().filter(|f| f.unsafe_event).count()
    );
    for f in &r.frames {
        assert!(
            f.others
                .iter()
                .all(|o| (-BEHIND_M..=AHEAD_M).contains(&(o[0] - f.ego[0])))
        );
    }
    assert!(r.frames[0].on_road, "every episode starts on the road");
    let survey = rci_pipeline::RoadSurvey::of(std::slice::from_ref(&r)).unwrap();
    let off = r.frames[1..].iter().filter(|f| !f.on_road).count();
    assert_eq!(
        survey.offroad_step_share,
        off as f64 / (r.frames.len() - 1) as f64
    );
    assert_eq!(
        survey.violation_share,
        f64::from(u8::from(r.unsafe_steps > 0))
    );
    // The same agent seed and reset seed give the same episode.
    let again = highway_rollout(&l.agent(), &env, 11, (CostMethod::Vanilla, None, 0.0, 0));
    assert_eq!(r, again);
}
