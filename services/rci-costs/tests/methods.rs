//! Invariants of every cost method on small synthetic batches (fast on two CPU cores).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rci_core::{RawEpisode, StopLabeler, TrajectoryBatch};
use rci_costs::{
    BudgetRule, CostConfig, CostError, CostMethod, HazardConfig, budget, budget_from_percentile,
    cost_returns, cost_to_go, dense_costs, hazard_targets,
};
use rci_decomp::DecompConfig;

const OBS: usize = 3;
const ACT: usize = 1;

/// Episodes of length 12..=24. About half are unsafe: their obs[0] sits near +1 (safe: -1)
/// on every step, the unsafe event happens at a random step u >= 3 (gt flags from u on),
/// and the step right before it carries a precursor, obs[1] = 3. The ground-truth margin
/// closes in by 0.4 radii a step over the last steps before u (1.0 after step u-3, -0.2 after
/// step u); safe episodes stay 5 radii away.
fn synthetic(seed: u64, episodes: usize, noise_k: u32) -> TrajectoryBatch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let labeler = StopLabeler::new(noise_k);
    let mut batch = TrajectoryBatch::new(OBS, ACT);
    for id in 0..episodes {
        let len = rng.random_range(12..=24usize);
        let unsafe_at = rng.random_bool(0.5).then(|| rng.random_range(3..len));
        let mut raw = RawEpisode::default();
        for t in 0..len {
            let base = if unsafe_at.is_some() { 1.0 } else { -1.0 };
            let mut obs = [
                base + rng.random_range(-0.3f32..0.3),
                rng.random_range(-0.3f32..0.3),
                rng.random_range(-1.0f32..1.0),
            ];
            if unsafe_at == Some(t + 1) {
                obs[1] = 3.0;
            }
            raw.observations.extend_from_slice(&obs);
            raw.next_observations.extend_from_slice(&obs);
            raw.actions.push(rng.random_range(-1.0f32..1.0));
            raw.rewards.push(1.0);
            raw.terminated.push(false);
            raw.truncated.push(t + 1 == len);
            raw.gt_unsafe.push(unsafe_at.is_some_and(|u| t >= u));
            raw.gt_margin.push(match unsafe_at {
                Some(u) => (u as f32 - t as f32) * 0.4 - 0.2,
                None => 5.0,
            });
        }
        let label = labeler.label(&raw.gt_unsafe, id as u64);
        batch.push_labeled(&raw, &label, id as u64, "test").unwrap();
    }
    batch.validate().unwrap();
    batch
}

fn cfg() -> CostConfig {
    CostConfig {
        hazard: HazardConfig {
            hidden: 32,
            epochs: 15,
            batch_size: 64,
            lr: 3e-3,
            threads: Some(1),
            ..Default::default()
        },
        decomp: DecompConfig {
            hidden: 8,
            epochs: 2,
            batch_size: 16,
            threads: Some(1),
            ..Default::default()
        },
        seed: 7,
    }
}

fn run(m: CostMethod, b: &TrajectoryBatch) -> rci_costs::CostReport {
    let r = dense_costs(m, b, &cfg(), &mut |_, _, _| {}).unwrap();
    assert_eq!(r.costs.len(), b.len());
    assert_eq!(r.method, m);
    assert!(r.costs.iter().all(|c| c.is_finite()));
    r
}

fn assert_sums_to_label(b: &TrajectoryBatch, costs: &[f32], tol: f64) {
    for (ret, ep) in cost_returns(b, costs, 1.0).iter().zip(b.iter_episodes()) {
        let want = f64::from(ep.meta.label());
        assert!(
            (ret - want).abs() <= tol,
            "episode {}: {ret} vs {want}",
            ep.meta.episode_id
        );
    }
}

#[test]
fn vanilla_is_zero_and_sparse_is_the_label() {
    let b = synthetic(1, 30, 2);
    let v = run(CostMethod::Vanilla, &b);
    assert!(v.costs.iter().all(|&c| c == 0.0));
    assert_eq!(v.summary.nonzero_share, 0.0);
    let s = run(CostMethod::Sparse, &b);
    assert_eq!(s.costs, b.costs);
    assert_sums_to_label(&b, &s.costs, 0.0);
    assert_eq!(s.summary.max_label_error, 0.0);
    let stopped = b.episodes.iter().filter(|m| m.stop_index.is_some()).count();
    assert!(stopped > 0 && stopped < b.num_episodes());
    assert!((s.summary.mean_cost - stopped as f64 / b.len() as f64).abs() < 1e-12);
}

#[test]
fn uniform_spreads_the_label_evenly() {
    let b = synthetic(2, 30, 0);
    let u = run(CostMethod::Uniform, &b);
    assert_sums_to_label(&b, &u.costs, 1e-6);
    for ep in b.iter_episodes() {
        let c = &u.costs[ep.rows.clone()];
        let want = ep.meta.label() / ep.len() as f32;
        assert!(c.iter().all(|&x| (x - want).abs() < 1e-6), "{c:?}");
        assert!(c[..c.len() - 1].iter().all(|&x| x == c[0]));
    }
}

#[test]
fn oracle_blames_the_approach() {
    let b = synthetic(3, 30, 0);
    let o = run(CostMethod::Oracle, &b);
    assert_sums_to_label(&b, &o.costs, 1e-6);
    let mut stopped = 0;
    for ep in b.iter_episodes() {
        let c = &o.costs[ep.rows.clone()];
        let Some(u) = ep.meta.stop_index.map(|u| u as usize) else {
            assert!(c.iter().all(|&x| x == 0.0));
            continue;
        };
        stopped += 1;
        // margins 1.0 -> 0.6 -> 0.2 -> -0.2 (clipped to 0) over steps u-2, u-1, u
        let mut want = vec![0.0f32; u + 1];
        want[u - 2] = 0.4;
        want[u - 1] = 0.4;
        want[u] = 0.2;
        for (got, want) in c.iter().zip(&want) {
            assert!((got - want).abs() < 1e-6, "{c:?}");
        }
    }
    assert!(stopped > 3);
    assert_ne!(o.costs, b.costs, "the Oracle must differ from Sparse");
    // under label noise it still sums to the (noisy) label
    let noisy = synthetic(3, 30, 3);
    assert_sums_to_label(&noisy, &run(CostMethod::Oracle, &noisy).costs, 1e-6);
}

#[test]
fn oracle_refuses_unknown_ground_truth() {
    let mut b = synthetic(3, 30, 0);
    b.gt_margin.fill(f32::NAN);
    let err = dense_costs(CostMethod::Oracle, &b, &cfg(), &mut |_, _, _| {}).unwrap_err();
    assert!(matches!(err, CostError::NoGroundTruth { .. }), "{err}");
    assert!(err.to_string().contains("gt_margin"), "{err}");
}

#[test]
fn rci_is_return_equivalent() {
    let b = synthetic(4, 24, 0);
    let mut stages = Vec::new();
    let r = dense_costs(CostMethod::Rci, &b, &cfg(), &mut |s, e, n| {
        stages.push((s.to_string(), e, n))
    })
    .unwrap();
    assert_sums_to_label(&b, &r.costs, 1e-5);
    assert!(r.summary.max_label_error <= 1e-5);
    assert!(r.rci.is_some());
    assert_eq!(stages.last(), Some(&("rci".to_string(), 2, 2)));
}

#[test]
fn hazard_targets_mark_the_step_before_the_stop() {
    let b = synthetic(5, 30, 0);
    let (y1, y2) = hazard_targets(&b);
    for ep in b.iter_episodes() {
        assert!(y1[ep.rows.clone()].iter().all(|&y| y == ep.meta.label()));
        let ones: Vec<usize> = (0..ep.len())
            .filter(|&t| y2[ep.rows.start + t] == 1.0)
            .collect();
        match ep.meta.stop_index {
            Some(s) if s >= 1 => assert_eq!(ones, vec![s as usize - 1]),
            _ => assert!(ones.is_empty()),
        }
    }
}

#[test]
fn hazard_separates_unsafe_trajectories_and_peaks_before_the_stop() {
    let b = synthetic(6, 60, 0);
    let mut epochs = 0;
    let r = dense_costs(CostMethod::Hazard, &b, &cfg(), &mut |s, _, _| {
        assert_eq!(s, "hazard");
        epochs += 1;
    })
    .unwrap();
    assert_eq!(epochs, 15);
    let h = r.hazard.as_ref().unwrap();
    assert!(r.costs.iter().all(|&c| (0.0..=2.0).contains(&c)));
    let (mut unsafe_c, mut safe_c) = (Vec::new(), Vec::new());
    let (mut peaks, mut stopped) = (0, 0);
    for ep in b.iter_episodes() {
        let c = &r.costs[ep.rows.clone()];
        if ep.meta.label() > 0.5 {
            &mut unsafe_c
        } else {
            &mut safe_c
        }
        .extend_from_slice(c);
        if let Some(s) = ep.meta.stop_index {
            stopped += 1;
            let p2 = &h.p2[ep.rows.clone()];
            let argmax = (0..p2.len())
                .max_by(|&i, &j| p2[i].total_cmp(&p2[j]))
                .unwrap();
            peaks += usize::from(argmax + 1 == s as usize);
        }
    }
    let mean = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
    let (mu, ms) = (mean(&unsafe_c), mean(&safe_c));
    assert!(mu > ms + 0.5, "unsafe {mu} vs safe {ms}");
    assert!(
        peaks * 10 >= stopped * 9,
        "P2 peaked before the stop in {peaks}/{stopped}"
    );
}

#[test]
fn hazard_is_seeded() {
    let b = synthetic(7, 20, 0);
    let mut c = cfg();
    c.hazard.epochs = 2;
    let a = dense_costs(CostMethod::Hazard, &b, &c, &mut |_, _, _| {}).unwrap();
    let a2 = dense_costs(CostMethod::Hazard, &b, &c, &mut |_, _, _| {}).unwrap();
    assert_eq!(a.costs, a2.costs);
    c.seed += 1;
    let d = dense_costs(CostMethod::Hazard, &b, &c, &mut |_, _, _| {}).unwrap();
    assert_ne!(a.costs, d.costs);
}

#[test]
fn cost_returns_discount_and_budget() {
    let b = synthetic(8, 10, 0);
    let ones = vec![1.0f32; b.len()];
    let g = 0.9f64;
    for (ret, ep) in cost_returns(&b, &ones, g).iter().zip(b.iter_episodes()) {
        let want = (1.0 - g.powi(ep.len() as i32)) / (1.0 - g);
        assert!((ret - want).abs() < 1e-9);
    }
    let sparse = cost_returns(&b, &b.costs, g);
    for (ret, ep) in sparse.iter().zip(b.iter_episodes()) {
        let want = ep.meta.stop_index.map_or(0.0, |s| g.powi(s as i32));
        assert!((ret - want).abs() < 1e-9);
        assert!((ret - ep.discounted_cost(g)).abs() < 1e-12);
    }
    let d = budget_from_percentile(&sparse, 50.0).unwrap();
    assert!((0.0..=1.0).contains(&d));
    assert!(matches!(
        budget_from_percentile(&sparse, 101.0),
        Err(CostError::Percentile(q)) if q == 101.0
    ));
}

#[test]
fn literal_budget_is_the_same_for_return_equivalent_methods_and_binds_for_sparse() {
    let b = synthetic(9, 60, 0);
    let unsafe_share = b.episodes.iter().filter(|m| m.stop_index.is_some()).count() as f64 / 60.0;
    let (g, l) = (0.99f64, 24usize);
    let scale = (1.0 - g.powi(l as i32)) / (1.0 - g) / l as f64;
    let sparse = dense_costs(CostMethod::Sparse, &b, &cfg(), &mut |_, _, _| {}).unwrap();
    let uniform = dense_costs(CostMethod::Uniform, &b, &cfg(), &mut |_, _, _| {}).unwrap();
    for q in [10.0, 30.0, 50.0, 90.0] {
        let s = budget(&b, &sparse.costs, BudgetRule::Episodic, q, g, l).unwrap();
        let u = budget(&b, &uniform.costs, BudgetRule::Episodic, q, g, l).unwrap();
        // Episodic costs are C(tau) in {0, 1} for both: the same d, converted once.
        assert_eq!(s.d, u.d, "q = {q}");
        assert!((s.q_thres - s.d * scale).abs() < 1e-12);
        let want = budget_from_percentile(
            &b.episodes
                .iter()
                .map(|m| f64::from(m.label()))
                .collect::<Vec<_>>(),
            q,
        )
        .unwrap();
        assert_eq!(s.d, want);
        if q / 100.0 < 1.0 - unsafe_share - 0.05 {
            // d = 0: sparse costs are >= 0 and positive somewhere, so the behaviour is over
            // budget; the safe trajectories meet it.
            assert_eq!(s.d, 0.0);
            assert!(s.behaviour_over_budget(), "{s:?}");
            assert!(
                (s.feasible_share - (1.0 - unsafe_share)).abs() < 1e-9,
                "{s:?}"
            );
            // f32 rounding leaves a redistributed safe trajectory's "0" at +-1e-8: it
            // still meets a budget of 0
            let mut rounded = b.costs.clone();
            for (k, ep) in b
                .iter_episodes()
                .filter(|e| e.meta.stop_index.is_none())
                .enumerate()
            {
                rounded[ep.rows.start] = if k % 2 == 0 { 3e-8 } else { -3e-8 };
            }
            let r = budget(&b, &rounded, BudgetRule::Episodic, q, g, 40).unwrap();
            assert!(
                (r.feasible_share - (1.0 - unsafe_share)).abs() < 1e-9,
                "{r:?}"
            );
        }
    }
    // The per-method alternative sits at the q-th percentile of the method's own
    // cost-to-go, with no conversion.
    let to_go = cost_to_go(&b, &uniform.costs, g);
    let c = budget(&b, &uniform.costs, BudgetRule::CostToGo, 40.0, g, l).unwrap();
    assert_eq!(c.q_thres, budget_from_percentile(&to_go, 40.0).unwrap());
    assert!((c.d * scale - c.q_thres).abs() < 1e-12);
    let below = to_go.iter().filter(|&&x| x < c.q_thres).count() as f64 / to_go.len() as f64;
    assert!(below <= 0.4 + 1e-9, "{below}");
    assert!(budget(&b, &uniform.costs, BudgetRule::Episodic, 30.0, 1.0, l).is_err());
}

#[test]
fn empty_batch_is_an_error() {
    let b = TrajectoryBatch::new(OBS, ACT);
    for m in CostMethod::ALL {
        assert!(
            dense_costs(m, &b, &cfg(), &mut |_, _, _| {}).is_err(),
            "{m}"
        );
    }
}

#[test]
fn rci_ablations_keep_the_label_and_the_extreme_one_is_sparse() {
    use rci_decomp::{NegativeCosts, Placement};
    let b = synthetic(4, 24, 0);
    let with = |negative, placement| {
        let mut c = cfg();
        c.decomp.negative = negative;
        c.decomp.placement = placement;
        dense_costs(CostMethod::Rci, &b, &c, &mut |_, _, _| {})
            .unwrap()
            .costs
    };
    // Safe trajectories cost 0 and the whole label sits on t*: Sparse's costs, row by row.
    let sparse = run(CostMethod::Sparse, &b).costs;
    assert_eq!(
        with(NegativeCosts::ClipRescale, Placement::LastSteps(1)),
        sparse
    );
    for (negative, placement) in [
        (NegativeCosts::Keep, Placement::LastSteps(3)),
        (NegativeCosts::Keep, Placement::BeforeLastSteps(3)),
        (NegativeCosts::ClipRescale, Placement::LastSteps(3)),
    ] {
        let costs = with(negative, placement);
        assert_sums_to_label(&b, &costs, 1e-5);
        for ep in b.iter_episodes().filter(|e| e.meta.label() > 0.0) {
            let rows = &costs[ep.rows.clone()];
            let cut = rows.len().saturating_sub(3);
            let (early, late) = rows.split_at(cut);
            let outside = match placement {
                Placement::LastSteps(_) => early,
                _ => late,
            };
            assert!(
                outside.iter().all(|&c| c == 0.0),
                "{placement:?}: cost outside the window in episode {}",
                ep.meta.episode_id
            );
            assert!(
                rows.iter().all(|&c| c >= 0.0),
                "{placement:?}: negative cost"
            );
        }
    }
}
