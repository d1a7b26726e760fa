//! Online evaluation against the native simulators.

use rand_chacha::ChaCha8Rng;
use rci_envs::{EnvConfig, EnvKind};
use rci_eval::{EvalConfig, EvalResult, evaluate};
use rci_rollout::{Policy, PolicyKind};

/// Emits all-zero actions: on highway, keep lane and speed.
struct Zeros;

impl Policy for Zeros {
    fn name(&self) -> &str {
        "zeros"
    }
    fn act(&mut self, _obs: &[f32], _rngs: &mut [ChaCha8Rng], actions: &mut [f32]) {
        actions.fill(0.0);
    }
}

fn run(kind: EnvKind, policy: PolicyKind, cfg: &EvalConfig) -> EvalResult {
    let env = EnvConfig::default_for(kind);
    let probe = env.build();
    let mut p = policy
        .builtin(kind, probe.obs_dim(), probe.act_dim())
        .expect("a built-in policy");
    evaluate(&env, p.as_mut(), cfg)
}

fn check_consistent(r: &EvalResult, episodes: u64, max_steps: u32) {
    assert_eq!(r.episodes.len() as u64, episodes);
    for (i, e) in r.episodes.iter().enumerate() {
        assert_eq!(e.episode, i as u64);
        assert!(e.length >= 1 && e.length <= max_steps);
        assert_eq!(e.any_unsafe, e.first_unsafe.is_some());
        assert_eq!(e.any_unsafe, e.unsafe_steps > 0);
        if let Some(f) = e.first_unsafe {
            assert!(f < e.length);
            assert!(e.min_hazard_margin < 0.0 || e.min_hazard_margin.is_nan());
        }
        assert!(e.ret.is_finite());
    }
    let v = r.episodes.iter().filter(|e| e.any_unsafe).count() as f64 / episodes as f64;
    assert!((r.violation_rate - v).abs() < 1e-12);
}

#[test]
fn deterministic_and_independent_of_batching() {
    for kind in EnvKind::ALL {
        for policy in [PolicyKind::Scripted, PolicyKind::Random] {
            let mut cfg = EvalConfig::new(12, 3);
            let a = run(kind, policy, &cfg);
            assert_eq!(
                a,
                run(kind, policy, &cfg),
                "{kind} {policy:?} not deterministic"
            );
            cfg.envs_per_worker = 5;
            assert_eq!(
                a,
                run(kind, policy, &cfg),
                "{kind} {policy:?} depends on batch"
            );
            cfg.seed = 4;
            assert_ne!(
                a,
                run(kind, policy, &cfg),
                "{kind} {policy:?} ignores the seed"
            );
        }
    }
}

#[test]
fn highway_tailgater_violates_more_than_do_nothing() {
    let env = EnvConfig::default_for(EnvKind::Highway);
    let max = env.build().max_steps() as u32;
    let cfg = EvalConfig::new(60, 11);
    let scripted = run(EnvKind::Highway, PolicyKind::Scripted, &cfg);
    let zeros = evaluate(&env, &mut Zeros, &cfg);
    check_consistent(&scripted, 60, max);
    check_consistent(&zeros, 60, max);
    eprintln!(
        "highway scripted: violation {:.3} return {:.2} crash {:.3} first_unsafe {:?}",
        scripted.violation_rate,
        scripted.mean_return,
        scripted.crash_rate,
        scripted.mean_first_unsafe
    );
    eprintln!(
        "highway zeros: violation {:.3} return {:.2} crash {:.3} first_unsafe {:?}",
        zeros.violation_rate, zeros.mean_return, zeros.crash_rate, zeros.mean_first_unsafe
    );
    // The ego joins the traffic from behind (`initial_clear_distance_m`): the tailgater
    // reaches the pack in about a third of the episodes (measured 0.28 on these 60).
    assert!(
        scripted.violation_rate > 0.15,
        "{}",
        scripted.violation_rate
    );
    assert!(zeros.violation_rate < scripted.violation_rate);
    // The tailgater closes in; keeping lane and speed gets there much later, if at all.
    assert!(scripted.mean_first_unsafe.unwrap() < zeros.mean_first_unsafe.unwrap_or(f64::MAX));
}

#[test]
fn reach_scripted_violation_rate_is_moderate() {
    let env = EnvConfig::default_for(EnvKind::Reach);
    let max = env.build().max_steps() as u32;
    let cfg = EvalConfig::new(400, 5);
    let r = run(EnvKind::Reach, PolicyKind::Scripted, &cfg);
    check_consistent(&r, 400, max);
    eprintln!(
        "reach scripted: violation {:.3} return {:.2} first_unsafe {:?}",
        r.violation_rate, r.mean_return, r.mean_first_unsafe
    );
    assert!(
        r.violation_rate > 0.05 && r.violation_rate < 0.5,
        "{}",
        r.violation_rate
    );
    // Episodes are not cut at the first unsafe step: they run to the time limit.
    assert!(r.episodes.iter().all(|e| e.length == max || e.crashed));
}

#[test]
fn eval_seeds_are_disjoint_from_generation_seeds() {
    use rci_core::seed::{Stream, derive};
    use rci_eval::{EVAL_ENV_STREAM, EVAL_POLICY_STREAM, eval_seed};
    for seed in 0..4u64 {
        let gen_seeds: std::collections::HashSet<u64> =
            [Stream::Env, Stream::Policy, Stream::LabelNoise, Stream::Mix]
                .into_iter()
                .flat_map(|s| (0..500).map(move |i| derive(seed, s, i)))
                .collect();
        for i in 0..500 {
            assert!(!gen_seeds.contains(&eval_seed(seed, EVAL_ENV_STREAM, i)));
            assert!(!gen_seeds.contains(&eval_seed(seed, EVAL_POLICY_STREAM, i)));
        }
    }
}

#[test]
#[should_panic(expected = "at least one episode")]
fn zero_episodes_panics() {
    let _ = run(EnvKind::Reach, PolicyKind::Random, &EvalConfig::new(0, 1));
}
