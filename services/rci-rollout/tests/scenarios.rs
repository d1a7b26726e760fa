//! The default scenarios must give stop labels that carry information: a sizeable share of
//! unsafe episodes, and few of them unsafe at step 0 (ENVIRONMENTS.md asks for this check).

use rci_core::DatasetStats;
use rci_envs::{EnvConfig, EnvKind};
use rci_rollout::{GenerateConfig, PolicyMix, generate};

fn stats(kind: EnvKind, episodes: u64) -> DatasetStats {
    let cfg = GenerateConfig::new(
        EnvConfig::default_for(kind),
        PolicyMix::mixed(),
        episodes,
        11,
    );
    let batch = generate(&cfg, &|_| {}).unwrap();
    batch.validate().unwrap();
    DatasetStats::of(&batch)
}

#[test]
fn reach_labels_are_informative() {
    let s = stats(EnvKind::Reach, 1000);
    let (scripted, random) = (&s.by_policy["scripted"], &s.by_policy["random"]);
    assert!(
        (0.10..0.40).contains(&scripted.unsafe_share),
        "scripted unsafe share {}",
        scripted.unsafe_share
    );
    assert!(
        (0.25..0.70).contains(&random.unsafe_share),
        "random unsafe share {}",
        random.unsafe_share
    );
    assert!(
        s.all.stop_at_step0_share < 0.03,
        "step-0 share {}",
        s.all.stop_at_step0_share
    );
}

#[test]
fn highway_labels_are_informative() {
    // The ego joins the traffic from behind (`initial_clear_distance_m`): the scripted
    // tailgater (cruise 30 m/s, follows at a short gap) reaches the pack in about a third of
    // the episodes (measured 33% on 200, t* p10/p50/p90 = 17/28/38), never at step 0; the
    // random driver spins in place and never does. The PPO behaviour is checked in
    // `rci-pipeline/tests/behaviour.rs`.
    let s = stats(EnvKind::Highway, 200);
    let scripted = &s.by_policy["scripted"];
    assert!(
        (0.15..0.7).contains(&scripted.unsafe_share),
        "scripted unsafe share {}",
        scripted.unsafe_share
    );
    assert!(
        scripted.stop_index.p50 >= 5.0,
        "scripted median t* {}",
        scripted.stop_index.p50
    );
    assert!(
        s.all.stop_at_step0_share < 0.05,
        "step-0 share {}",
        s.all.stop_at_step0_share
    );
}
