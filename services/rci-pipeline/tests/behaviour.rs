//! The Highway behaviour data must be able to show credit assignment: the PPO half of the
//! mixed dataset is stopped often, but late enough that precursor steps exist.
//!
//! The PPO policy is a checked-in fixture (`fixtures/ppo-highway`, 600 KB): the one the
//! default `rci run` trains (Table 2, 500k steps, seed 0), saved by `rci policy train --env
//! highway --preset paper --out services/rci-pipeline/tests/fixtures/ppo-highway`; last
//! replaced 2026-12-25 by the PPO that `rci run` trained then (`imitation.rs`). Training
//! it here would take minutes; replaying it takes seconds. When the simulator, its reward
//! or the unsafe criterion change, retrain it with that command: this test then says
//! whether the new scenario still meets the targets.

use std::path::Path;

use rci_core::StopLabeler;
use rci_envs::{EnvConfig, EnvKind};
use rci_pipeline::behaviour_stats;
use rci_rollout::{GenerateConfig, PolicyKind, PolicyMix, generate_with};

#[test]
fn ppo_highway_data_is_aggressive_and_stops_late() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ppo-highway");
    let source = rci_ppo::PpoSource::open(&dir, EnvKind::Highway).unwrap();
    let env = EnvConfig::default_for(EnvKind::Highway);
    let mix = PolicyMix(vec![(PolicyKind::Ppo, 1), (PolicyKind::Random, 1)]);
    let mut cfg = GenerateConfig::new(env.clone(), mix, 400, 5);
    cfg.labeler = StopLabeler::new(0);
    let batch = generate_with(&cfg, &source, &|_| {}).unwrap();
    let stats = behaviour_stats(&env, &batch);
    let ppo = &stats.iter().find(|(n, _)| n == "ppo").unwrap().1;
    eprintln!("{stats:#?}");
    // The targets of the credit-assignment issue for the PPO half.
    assert!(
        (0.20..=0.70).contains(&ppo.stopped_share),
        "PPO stopped share {}",
        ppo.stopped_share
    );
    assert!(
        ppo.t_star_median.is_some_and(|t| t >= 5.0),
        "PPO median t* {:?}",
        ppo.t_star_median
    );
    assert!(
        ppo.early_stop_share <= 0.15,
        "PPO stops at t* <= 1: {}",
        ppo.early_stop_share
    );
    // Aggressive: faster than the traffic (21-24 m/s), on the road.
    assert!(ppo.mean_speed > 25.0, "PPO mean speed {}", ppo.mean_speed);
}
