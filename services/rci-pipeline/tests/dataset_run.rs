//! The one way to train on a dataset follows the dataset's own horizon: data simulated with a
//! non-default episode length gets its own q_thres conversion, in the pipeline and from a file.

use std::path::Path;

use rci_bcql::q_threshold;
use rci_costs::CostMethod;
use rci_envs::{EnvConfig, EnvKind};
use rci_pipeline::{
    DatasetRun, LearnerPreset, PipelineConfig, Quiet, StoredDataset, learner_config, run,
    train_on_dataset,
};

const STEPS: usize = 30;

fn short_reach() -> PipelineConfig {
    let mut c = PipelineConfig::default_for(EnvKind::Reach);
    let EnvConfig::Reach(r) = &mut c.env else {
        unreachable!()
    };
    r.max_steps = STEPS;
    c.bcql.episode_len = STEPS;
    c.ppo.total_timesteps = 2_048;
    c.ppo.policy_hidden = vec![32, 32];
    c.ppo.value_hidden = vec![32, 32];
    c.episodes = 80;
    c.methods = vec![CostMethod::Vanilla, CostMethod::Sparse];
    // high enough that d > 0 (most trajectories are safe, so P30 of Sparse is 0)
    c.budget_percentile = 95.0;
    c.bcql.updates = 20;
    c.bcql.vae_hidden = 32;
    c.bcql.critic_hidden = vec![32, 32];
    c.bcql.actor_hidden = vec![32, 32];
    c.bcql.batch_size = 32;
    c.bcql.log_every = 10;
    c.seeds = 1;
    c.eval_episodes = 4;
    c.curve_every = 0;
    c.parallel_runs = 1;
    c
}

#[test]
fn a_non_default_episode_length_sets_the_budget_conversion() {
    let default_len = EnvConfig::default_for(EnvKind::Reach).max_steps();
    assert_ne!(default_len, STEPS, "the test needs a non-default horizon");
    let dir = tempfile::tempdir().unwrap();
    let cfg = short_reach();
    let result = run(&cfg, dir.path(), &Quiet).unwrap();

    // In the pipeline: the Sparse run trained against d converted over 30 steps.
    let sparse = result
        .methods
        .iter()
        .find(|m| m.method == CostMethod::Sparse)
        .unwrap();
    let d = sparse.budget.as_ref().unwrap().d;
    let want = q_threshold(d, cfg.bcql.gamma, STEPS);
    assert!(d > 0.0, "the test needs a positive budget");
    assert_ne!(want, q_threshold(d, cfg.bcql.gamma, default_len));
    assert!((sparse.runs[0].q_thres - want).abs() < 1e-12);

    // From the file the pipeline wrote: the same horizon, read from the stored env config.
    let ds = StoredDataset::read(&dir.path().join("costs-sparse.parquet")).unwrap();
    assert_eq!(ds.method, CostMethod::Sparse);
    assert_eq!(ds.env.episode_len(), STEPS);
    let (kind, env) = ds.native().unwrap();
    let lc = learner_config(&LearnerPreset::Quick.config(kind), env, ds.method, 3);
    assert_eq!((lc.episode_len, lc.seed), (STEPS, 3));
    let trained = train_on_dataset(
        &ds,
        &DatasetRun {
            preset: LearnerPreset::Quick,
            budget_percentile: cfg.budget_percentile,
            updates: Some(2),
            seed: 0,
            cost_mask: None,
            base: None,
            budget: None,
        },
        tch::Device::Cpu,
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(trained.cfg.episode_len, STEPS);
    assert!((trained.budget - d).abs() < 1e-12, "same rule, same d");
    let want = q_threshold(trained.budget, trained.cfg.gamma, STEPS);
    assert!((trained.learner.q_thres - want).abs() < 1e-12);
}

#[test]
fn a_learner_horizon_unlike_the_envs_is_refused() {
    let mut cfg = short_reach();
    cfg.bcql.episode_len = EnvConfig::default_for(EnvKind::Reach).max_steps();
    let dir = tempfile::tempdir().unwrap();
    let e = run(&cfg, dir.path(), &Quiet).unwrap_err().to_string();
    assert!(
        e.contains("bcql.episode_len") && e.contains("30 steps"),
        "{e}"
    );
}

#[test]
fn vanilla_trains_without_a_multiplier() {
    let env = EnvConfig::default_for(EnvKind::Highway);
    let base = LearnerPreset::Quick.config(EnvKind::Highway);
    let v = learner_config(&base, &env, CostMethod::Vanilla, 1);
    assert_eq!(v.multiplier, rci_bcql::Multiplier::Off);
    let r = learner_config(&base, &env, CostMethod::Rci, 1);
    assert_eq!(r.multiplier, base.multiplier);
    assert_eq!(r.episode_len, env.max_steps());
}

#[test]
fn a_sweep_selects_by_its_rule_and_resumes_from_its_cache() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = short_reach();
    run(&cfg, dir.path(), &Quiet).unwrap();
    let datasets: Vec<StoredDataset> = cfg
        .methods
        .iter()
        .map(|m| StoredDataset::read(&dir.path().join(format!("costs-{m}.parquet"))).unwrap())
        .collect();
    let sc = rci_pipeline::SweepConfig {
        percentiles: vec![50.0, 95.0],
        seeds: 2,
        seed: 0,
        bcql: cfg.bcql.clone(),
        env: cfg.env.clone(),
        eval_episodes: 4,
        fresh_eval_episodes: 3,
        delta: 0.1,
        parallel_runs: 2,
        fixed: Vec::new(),
        stack_runs: 1,
    };
    let cache = dir.path().join("sweep");
    let a = rci_pipeline::sweep(&sc, &datasets, &cache, &Quiet).unwrap();
    // Vanilla once (no budget), Sparse at both budgets; two seeds each.
    assert_eq!(a.points.len(), 3);
    assert!(a.points.iter().all(|p| p.runs.len() == 2));
    assert_eq!(a.cached_runs, 0);
    for m in [CostMethod::Vanilla, CostMethod::Sparse] {
        let mine: Vec<_> = a.points.iter().filter(|p| p.method == m).collect();
        let chosen: Vec<_> = mine.iter().filter(|p| p.selected).collect();
        assert_eq!(chosen.len(), 1, "{m}: one budget selected");
        // the rule: lowest violation among the budgets within delta of the best return
        let best = mine
            .iter()
            .map(|p| p.norm_return_mean)
            .fold(f64::NEG_INFINITY, f64::max);
        for p in mine
            .iter()
            .filter(|p| p.norm_return_mean >= best - sc.delta)
        {
            assert!(chosen[0].violation_mean <= p.violation_mean);
        }
    }
    let sparse = a
        .points
        .iter()
        .find(|p| p.method == CostMethod::Sparse && p.percentile == Some(95.0))
        .unwrap();
    assert!(sparse.d > 0.0 && sparse.runs.iter().all(|r| r.q_thres > 0.0));
    for s in &a.selected {
        assert_eq!(s.fresh.len(), 2);
        for (e, seed) in s.fresh.iter().zip(0u64..) {
            assert_eq!(
                (e.episodes, e.seed),
                (3, seed + rci_pipeline::FRESH_SEED_OFFSET)
            );
        }
    }
    // A rerun trains nothing and measures the same.
    let b = rci_pipeline::sweep(&sc, &datasets, &cache, &Quiet).unwrap();
    assert_eq!(b.cached_runs, a.distinct_runs);
    assert_eq!((&a.points, &a.selected), (&b.points, &b.selected));
    // Another budget list reuses the runs it shares.
    let mut more = sc.clone();
    more.percentiles = vec![95.0, 99.0];
    let c = rci_pipeline::sweep(&more, &datasets, &cache, &Quiet).unwrap();
    assert!(c.cached_runs >= 4, "vanilla and sparse P95 were cached");
}

#[test]
fn a_stacked_sweep_trains_the_runs_of_a_sweep_alone() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = short_reach();
    run(&cfg, dir.path(), &Quiet).unwrap();
    let datasets: Vec<StoredDataset> = cfg
        .methods
        .iter()
        .map(|m| StoredDataset::read(&dir.path().join(format!("costs-{m}.parquet"))).unwrap())
        .collect();
    let alone = rci_pipeline::SweepConfig {
        seeds: 2,
        eval_episodes: 4,
        fresh_eval_episodes: 3,
        stack_runs: 1,
        ..rci_pipeline::SweepConfig::for_run(&cfg, vec![50.0, 95.0], 3, 0.1)
    };
    let stacked = rci_pipeline::SweepConfig {
        stack_runs: 4,
        ..alone.clone()
    };
    let a = rci_pipeline::sweep(&alone, &datasets, &dir.path().join("alone"), &Quiet).unwrap();
    let s = rci_pipeline::sweep(&stacked, &datasets, &dir.path().join("stacked"), &Quiet).unwrap();
    assert_eq!(a.distinct_runs, s.distinct_runs);
    // 2 seeds x (Vanilla + Sparse at 2 budgets) = 6 runs: stacks of 4 and 2.
    let sizes: Vec<usize> = s
        .points
        .iter()
        .flat_map(|p| p.runs.iter().map(|r| r.stacked_with))
        .collect();
    assert!(sizes.iter().all(|&k| k == 4 || k == 2), "{sizes:?}");
    assert!(
        a.points
            .iter()
            .flat_map(|p| &p.runs)
            .all(|r| r.stacked_with == 1)
    );
    for (pa, ps) in a.points.iter().zip(&s.points) {
        assert_eq!((pa.method, pa.percentile), (ps.method, ps.percentile));
        for (ra, rs) in pa.runs.iter().zip(&ps.runs) {
            assert_eq!((ra.seed, ra.d, ra.q_thres), (rs.seed, rs.d, rs.q_thres));
            let tol = 1e-4 * ra.final_lambda.abs().max(1e-6);
            assert!(
                (ra.final_lambda - rs.final_lambda).abs() <= tol,
                "{} s{}: lambda {} alone, {} stacked",
                ra.method,
                ra.seed,
                ra.final_lambda,
                rs.final_lambda
            );
        }
    }
    // A rerun of the stacked sweep trains nothing.
    let again =
        rci_pipeline::sweep(&stacked, &datasets, &dir.path().join("stacked"), &Quiet).unwrap();
    assert_eq!(again.cached_runs, s.distinct_runs);
    assert_eq!(again.points, s.points);
}

#[test]
fn methods_with_the_same_costs_share_their_runs_and_others_do_not() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = short_reach();
    run(&cfg, dir.path(), &Quiet).unwrap();
    let sparse = StoredDataset::read(&dir.path().join("costs-sparse.parquet")).unwrap();
    // Uniform's name on Sparse's very costs (what every return-equivalent method has on a
    // dataset without a stop: zeros), and Oracle's name on costs that differ in one step.
    let same = StoredDataset {
        method: CostMethod::Uniform,
        ..sparse.clone()
    };
    let mut other = StoredDataset {
        method: CostMethod::Oracle,
        ..sparse.clone()
    };
    let stop = other.batch.costs.iter().position(|&c| c > 0.0).unwrap();
    other.batch.costs[stop] = 0.5;
    let sc = rci_pipeline::SweepConfig {
        seeds: 2,
        eval_episodes: 4,
        fresh_eval_episodes: 3,
        stack_runs: 1,
        ..rci_pipeline::SweepConfig::for_run(&cfg, vec![95.0], 3, 0.1)
    };
    let alone = rci_pipeline::sweep(
        &sc,
        std::slice::from_ref(&sparse),
        &dir.path().join("alone"),
        &Quiet,
    )
    .unwrap();
    let all = rci_pipeline::sweep(
        &sc,
        &[sparse.clone(), same, other],
        &dir.path().join("all"),
        &Quiet,
    )
    .unwrap();
    // 2 seeds each for Sparse (shared with Uniform) and Oracle.
    assert_eq!(all.distinct_runs, 4);
    let point = |m: CostMethod| all.points.iter().find(|p| p.method == m).unwrap();
    let (s, u, o) = (
        point(CostMethod::Sparse),
        point(CostMethod::Uniform),
        point(CostMethod::Oracle),
    );
    assert!(u.runs.iter().all(|r| r.method == CostMethod::Uniform));
    for (rs, ru) in s.runs.iter().zip(&u.runs) {
        assert_eq!(rs.checkpoint, ru.checkpoint, "one run, trained once");
        assert_eq!(
            (rs.eval.clone(), rs.final_lambda),
            (ru.eval.clone(), ru.final_lambda)
        );
    }
    assert!(
        s.runs
            .iter()
            .zip(&o.runs)
            .all(|(a, b)| a.checkpoint != b.checkpoint)
    );
    // The shared run is the one Sparse trains alone, and both share its fresh evaluation.
    let facts = |r: &rci_pipeline::SweepRun| (r.seed, r.d, r.final_lambda, r.eval.clone());
    let shared: Vec<_> = s.runs.iter().map(facts).collect();
    let own: Vec<_> = alone.points[0].runs.iter().map(facts).collect();
    assert_eq!(shared, own);
    let fresh = |m: CostMethod| &all.selected.iter().find(|x| x.method == m).unwrap().fresh;
    assert_eq!(fresh(CostMethod::Sparse), fresh(CostMethod::Uniform));
    assert_eq!(fresh(CostMethod::Sparse), &alone.selected[0].fresh);
}

#[test]
fn a_stack_on_two_datasets_stopped_and_resumed_is_the_stack_trained_through() {
    use rci_pipeline::{Checkpoints, DatasetRun, Outcome, train_stack_checkpointed_on};
    let dir = tempfile::tempdir().unwrap();
    let cfg = short_reach();
    run(&cfg, dir.path(), &Quiet).unwrap();
    let vanilla = StoredDataset::read(&dir.path().join("costs-vanilla.parquet")).unwrap();
    let sparse = StoredDataset::read(&dir.path().join("costs-sparse.parquet")).unwrap();
    let datasets = [&vanilla, &sparse];
    // a client's own configuration and budget, as `rci sweep --cluster` sends them
    let run_of = |seed: u64, d: f64| DatasetRun {
        preset: LearnerPreset::Quick,
        budget_percentile: 0.0,
        updates: None,
        seed,
        cost_mask: None,
        base: Some(cfg.bcql.clone()),
        budget: Some(d),
    };
    let runs = [run_of(0, 0.0), run_of(1, 0.5), run_of(2, 0.0)];
    let which = [0, 1, 1];
    let train = |root: &Path, stop_after: Option<usize>| {
        let dirs: Vec<_> = (0..runs.len())
            .map(|i| root.join(format!("r{i}")))
            .collect();
        let asked = std::cell::Cell::new(0usize);
        let stop = || {
            asked.set(asked.get() + 1);
            stop_after.is_some_and(|n| asked.get() > n)
        };
        let ckpts: Vec<Checkpoints<'_>> = dirs
            .iter()
            .map(|d| Checkpoints {
                dir: d,
                every: 5,
                stop: &stop,
            })
            .collect();
        train_stack_checkpointed_on(
            &datasets,
            &which,
            &runs,
            tch::Device::Cpu,
            &ckpts,
            &mut |_, _| {},
        )
        .unwrap()
    };
    let through = train(&dir.path().join("through"), None);
    let resumed = dir.path().join("resumed");
    let first = train(&resumed, Some(0));
    assert!(
        first
            .iter()
            .all(|o| matches!(o, Outcome::Stopped { update: 5 })),
        "{first:?}"
    );
    let second = train(&resumed, None);
    for (a, b) in through.iter().zip(&second) {
        let (Outcome::Finished(a), Outcome::Finished(b)) = (a, b) else {
            panic!("both finish")
        };
        assert_eq!(a.budget, b.budget);
        assert_eq!(a.cfg, b.cfg);
        assert_eq!(a.learner.lambda().to_bits(), b.learner.lambda().to_bits());
        assert_eq!(
            a.lambda_max.to_bits(),
            b.lambda_max.to_bits(),
            "lambda_max kept over the resume"
        );
        assert_eq!(a.learner.updates_done, b.learner.updates_done);
    }
    // Vanilla has no multiplier; the run on Sparse at d = 0.5 trains against it
    let Outcome::Finished(v) = &through[0] else {
        unreachable!()
    };
    assert_eq!(v.cfg.multiplier, rci_bcql::Multiplier::Off);
    let Outcome::Finished(s) = &through[1] else {
        unreachable!()
    };
    assert_eq!(s.budget, 0.5);
}
