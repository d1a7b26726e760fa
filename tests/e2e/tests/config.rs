//! Service config files: every field optional (defaults fill the rest), unknown keys refused.

use rci_service::load_toml;

fn write(dir: &tempfile::TempDir, text: &str) -> std::path::PathBuf {
    let p = dir.path().join("svc.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn toml_configs_load_with_defaults_and_refuse_unknown_keys() {
    let dir = tempfile::tempdir().unwrap();
    let c: rci_coordinator::CoordinatorConfig = load_toml(Some(&write(
        &dir,
        "data_dir = \"/srv/rci\"\nlease_ttl_s = 3.5\nlearner = \"127.0.0.1:1\"\n",
    )))
    .unwrap();
    assert_eq!(c.data_dir, std::path::PathBuf::from("/srv/rci"));
    assert_eq!(c.lease_ttl_s, 3.5);
    assert_eq!(c.learner.as_deref(), Some("127.0.0.1:1"));
    assert_eq!(
        c.shard_episodes,
        rci_coordinator::CoordinatorConfig::default().shard_episodes
    );

    let a: rci_actor::ActorConfig =
        load_toml(Some(&write(&dir, "bulk_path = \"shm\"\nthreads = 2\n"))).unwrap();
    assert_eq!((a.bulk_path, a.threads), (rci_actor::BulkPath::Shm, 2));

    let r: rci_redistributor::RedistributorConfig =
        load_toml(Some(&write(&dir, "grace_s = 1.0\n"))).unwrap();
    assert_eq!(r.grace_s, 1.0);
    let l: rci_learner::LearnerConfig = load_toml(None).unwrap();
    assert_eq!(l, rci_learner::LearnerConfig::default());

    let bad = write(&dir, "lease_ttl = 3\n");
    let e = load_toml::<rci_coordinator::CoordinatorConfig>(Some(&bad)).unwrap_err();
    assert!(e.to_string().contains("lease_ttl"), "{e}");
    let missing = dir.path().join("nope.toml");
    assert!(load_toml::<rci_actor::ActorConfig>(Some(&missing)).is_err());
}
