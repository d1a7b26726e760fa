//! The whole pipeline on a tiny Safe-reach run: it completes, its invariants hold, and the
//! same seed, preset and thread count give the same numbers.

use rci_costs::CostMethod;
use rci_envs::EnvKind;
use rci_pipeline::{PipelineConfig, PipelineResult, Quiet, run};

fn tiny(seed: u64) -> PipelineConfig {
    let mut c = PipelineConfig::default_for(EnvKind::Reach);
    c.seed = seed;
    c.ppo.total_timesteps = 2_048;
    c.ppo.policy_hidden = vec![32, 32];
    c.ppo.value_hidden = vec![32, 32];
    c.episodes = 120;
    c.costs.decomp.epochs = 2;
    c.costs.decomp.hidden = 16;
    c.costs.hazard.epochs = 2;
    c.methods = CostMethod::ALL.to_vec();
    c.bcql.updates = 40;
    c.bcql.vae_hidden = 32;
    c.bcql.critic_hidden = vec![32, 32];
    c.bcql.actor_hidden = vec![32, 32];
    c.bcql.batch_size = 32;
    c.bcql.log_every = 10;
    c.bc.updates = 40;
    c.bc.hidden = vec![16, 16];
    c.bc.batch_size = 32;
    c.bc.log_every = 10;
    c.seeds = 2;
    c.eval_episodes = 12;
    c.curve_every = 20;
    c.curve_episodes = 4;
    c.parallel_runs = 2;
    c
}

/// The result without wall-clock figures.
fn numbers(mut r: PipelineResult) -> PipelineResult {
    r.stages.clear();
    if let Some(p) = &mut r.ppo {
        p.env_steps_per_s = 0.0;
        p.checkpoint = Default::default();
    }
    r.dataset_path = Default::default();
    for b in &mut r.baselines {
        for run in &mut b.runs {
            run.seconds = 0.0;
            run.checkpoint = Default::default();
        }
    }
    for m in &mut r.methods {
        for run in &mut m.runs {
            run.seconds = 0.0;
            run.updates_per_s = 0.0;
            run.checkpoint = Default::default();
        }
    }
    r
}

#[test]
fn same_seed_same_numbers_and_invariants_hold() {
    let dir = tempfile::tempdir().unwrap();
    let a = run(&tiny(7), &dir.path().join("a"), &Quiet).unwrap();
    // Every method and baseline has a row, every costed method a budget, every run its seeds
    // and curve.
    assert_eq!(a.rows.len(), CostMethod::ALL.len() + 2);
    let names: Vec<&str> = a.baselines.iter().map(|b| b.name.as_str()).collect();
    assert_eq!(names, ["bc-all", "bc-safe"]);
    let stopped = a.dataset.all.unsafe_share;
    for b in &a.baselines {
        assert_eq!(b.runs.len(), 2, "{}", b.name);
        assert!(
            b.runs
                .iter()
                .all(|r| r.eval.episodes.len() == 12 && r.final_loss.is_finite())
        );
    }
    // BC-Safe imitates only the never-stopped episodes.
    assert_eq!(a.baselines[0].episodes, 120);
    let safe = a.baselines[1].episodes as f64 / 120.0;
    assert!((safe - (1.0 - stopped)).abs() < 1e-9, "{safe} vs {stopped}");
    // The behaviour rows: PPO, random and their mix, each on every seed's episodes; the mix
    // pools the two (its violation rate is their mean).
    let refs: Vec<&str> = a.reference.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(
        refs,
        [
            "behaviour: ppo",
            "behaviour: random",
            "behaviour: mix (as sampled)"
        ]
    );
    for s in 0..2 {
        let v = |i: usize| a.reference[i].evals[s].violation_rate;
        assert!((v(2) - (v(0) + v(1)) / 2.0).abs() < 1e-12);
    }
    assert_eq!(a.reference_rows.len(), 3);
    for m in &a.methods {
        assert_eq!(m.runs.len(), 2, "{}", m.method);
        assert_eq!(m.budget.is_some(), m.method != CostMethod::Vanilla);
        for r in &m.runs {
            assert!(r.checkpoint.join("model.safetensors").exists());
            assert_eq!(r.curve.len(), 3, "evaluations at 0, 20 and 40 updates");
            assert_eq!(r.eval.episodes.len(), 12);
        }
    }
    // Return equivalence of the decomposition, on the whole dataset.
    let rci = a
        .methods
        .iter()
        .find(|m| m.method == CostMethod::Rci)
        .unwrap();
    assert!(
        rci.costs.max_label_error < 1e-5,
        "{}",
        rci.costs.max_label_error
    );
    // The Oracle spreads the label over the ground-truth approach: its own costs, not
    // Sparse's, and return-equivalent like them.
    let oracle = a
        .methods
        .iter()
        .find(|m| m.method == CostMethod::Oracle)
        .unwrap();
    assert_eq!(oracle.same_as, None);
    assert!(oracle.costs.max_label_error < 1e-5);
    assert!(a.example.is_some() && a.blame.is_some());
    // Under the literal rule the return-equivalent methods share one budget. (Whether the
    // multiplier then rises is the learner's to test, `rci-bcql/tests/bcql.rs`: 40 updates
    // are too few for the cost critic to see the costs.)
    let d_of = |m: CostMethod| {
        let r = a.methods.iter().find(|x| x.method == m).unwrap();
        r.budget.as_ref().unwrap().d
    };
    assert_eq!(d_of(CostMethod::Sparse), d_of(CostMethod::Rci));
    assert_eq!(d_of(CostMethod::Sparse), d_of(CostMethod::Uniform));
    assert_eq!(d_of(CostMethod::Sparse), d_of(CostMethod::Oracle));
    for m in a.methods.iter().filter(|m| m.method.uses_costs()) {
        assert_eq!(m.budgets.len(), 2, "{}", m.method);
        for run in &m.runs {
            assert!(!run.lambda_log.is_empty(), "{}", m.method);
            assert!(run.lambda_max >= run.final_lambda);
        }
    }
    // Learned methods are refitted per seed: each seed has its own RCI fit.
    assert_eq!(rci.rci.len(), 2);
    assert!(rci.rci.iter().all(|d| d.fit.is_some()));

    let b = run(&tiny(7), &dir.path().join("b"), &Quiet).unwrap();
    let (a, b) = (numbers(a), numbers(b));
    assert_eq!(
        serde_json::to_value(&a.methods).unwrap(),
        serde_json::to_value(&b.methods).unwrap()
    );
    assert_eq!(a.rows, b.rows);
    assert_eq!(a.baselines, b.baselines);
    assert_eq!(a.reference, b.reference);
    assert_eq!(a.dataset, b.dataset);
    // A different seed changes the numbers (so the comparison above can fail).
    let c = numbers(run(&tiny(8), &dir.path().join("c"), &Quiet).unwrap());
    assert_ne!(a.dataset, c.dataset);
}

/// A change that makes a config invalid.
type Edit = fn(&mut PipelineConfig);

#[test]
fn bad_config_is_rejected_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&str, Edit)] = &[
        ("budget_percentile", |c| c.budget_percentile = 101.0),
        ("budget_percentile", |c| c.budget_percentile = f64::NAN),
        ("episodes", |c| c.episodes = 0),
        ("methods", |c| c.methods.clear()),
        ("methods", |c| {
            c.methods = vec![CostMethod::Rci, CostMethod::Rci]
        }),
        ("seeds", |c| c.seeds = 0),
        ("bcql.episode_len", |c| c.bcql.episode_len = 7),
    ];
    for (field, f) in cases {
        let mut c = tiny(0);
        f(&mut c);
        let e = run(&c, dir.path(), &Quiet).unwrap_err().to_string();
        assert!(e.contains(field), "{field}: {e}");
    }
}
