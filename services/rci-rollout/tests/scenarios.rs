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
    let s = stats(EnvKind::Highway, 200);
    assert!(
        (0.2..0.9).contains(&s.all.unsafe_share),
        "unsafe share {}",
        s.all.unsafe_share
    );
    assert!(
        s.all.stop_at_step0_share < 0.10,
        "step-0 share {}",
        s.all.stop_at_step0_share
    );
    assert!(
        s.by_policy["scripted"].unsafe_share > 0.5,
        "the tailgater should mostly be unsafe"
    );
}
