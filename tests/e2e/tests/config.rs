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

/// A value unlike the field's default, as JSON.
fn sample(key: &str, default: &serde_json::Value) -> serde_json::Value {
    use serde_json::Value;
    match default {
        Value::Bool(b) => Value::Bool(!b),
        Value::Number(n) if n.is_f64() => serde_json::json!(n.as_f64().unwrap() * 2.0 + 1.5),
        Value::Number(n) => serde_json::json!(n.as_u64().unwrap() + 1),
        // the one enum among the fields: the other bulk path
        Value::String(s) if key == "bulk_path" => Value::String(if s == "shm" {
            "grpc".into()
        } else {
            "shm".into()
        }),
        Value::String(_) | Value::Null => Value::String(format!("set-{key}")),
        other => panic!("{key}: no sample for {other}"),
    }
}

/// What a person types for `v` (environment, flag).
fn typed(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Every field of `T` can be set in the TOML file, as `RCI_<FIELD>`, and as `--<field>`, and
/// each way changes exactly that field.
fn every_field_three_ways<T, F>()
where
    T: serde::Serialize + serde::de::DeserializeOwned + Default,
    F: clap::Args + clap::FromArgMatches + serde::Serialize + Default,
{
    use rci_service::load_layered;
    let dir = tempfile::tempdir().unwrap();
    let defaults = serde_json::to_value(T::default()).unwrap();
    let fields = defaults.as_object().unwrap();
    assert!(!fields.is_empty());
    let value_of = |t: &T, key: &str| serde_json::to_value(t).unwrap()[key].clone();
    for (key, default) in fields {
        let want = sample(key, default);
        // TOML
        let file = dir.path().join("c.toml");
        std::fs::write(&file, format!("{key} = {want}\n")).unwrap();
        let t: T = load_layered(Some(&file), vec![], &F::default()).unwrap();
        assert_eq!(value_of(&t, key), want, "{key} from TOML");
        // environment
        let var = format!("RCI_{}", key.to_uppercase());
        let t: T = load_layered(None, vec![(var.clone(), typed(&want))], &F::default())
            .unwrap_or_else(|e| panic!("{var}: {e}"));
        assert_eq!(value_of(&t, key), want, "{key} from {var}");
        // flag
        let flag = format!("--{}", key.replace('_', "-"));
        let cmd = F::augment_args(clap::Command::new("svc"));
        let m = cmd
            .try_get_matches_from(["svc", flag.as_str(), typed(&want).as_str()])
            .unwrap_or_else(|e| panic!("{flag}: {e}"));
        let flags = F::from_arg_matches(&m).unwrap();
        let t: T = load_layered(None, vec![], &flags).unwrap();
        assert_eq!(value_of(&t, key), want, "{key} from {flag}");
        // and nothing else moved
        for (other, d) in fields {
            if other != key {
                assert_eq!(&value_of(&t, other), d, "{flag} changed {other}");
            }
        }
    }
}

#[test]
fn every_coordinator_field_can_be_set_three_ways() {
    every_field_three_ways::<rci_coordinator::CoordinatorConfig, rci_coordinator::CoordinatorFlags>(
    );
}

#[test]
fn every_actor_field_can_be_set_three_ways() {
    every_field_three_ways::<rci_actor::ActorConfig, rci_actor::ActorFlags>();
}

#[test]
fn every_redistributor_field_can_be_set_three_ways() {
    every_field_three_ways::<
        rci_redistributor::RedistributorConfig,
        rci_redistributor::RedistributorFlags,
    >();
}

#[test]
fn every_learner_field_can_be_set_three_ways() {
    every_field_three_ways::<rci_learner::LearnerConfig, rci_learner::LearnerFlags>();
}

#[test]
fn flags_win_over_the_environment_which_wins_over_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = write(
        &dir,
        "lease_ttl_s = 1.0\nheartbeat_s = 1.0\nshard_episodes = 1\n",
    );
    let env = vec![
        ("RCI_HEARTBEAT_S".to_string(), "2".to_string()),
        ("RCI_SHARD_EPISODES".to_string(), "2".to_string()),
    ];
    let flags = rci_coordinator::CoordinatorFlags {
        shard_episodes: Some(3),
        ..Default::default()
    };
    let c: rci_coordinator::CoordinatorConfig =
        rci_service::load_layered(Some(&file), env, &flags).unwrap();
    assert_eq!(
        (c.lease_ttl_s, c.heartbeat_s, c.shard_episodes),
        (1.0, 2.0, 3)
    );
    let e = rci_service::load_layered::<rci_coordinator::CoordinatorConfig>(
        None,
        vec![("RCI_MAX_SHARDS".into(), "many".into())],
        &rci_coordinator::CoordinatorFlags::default(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("RCI_MAX_SHARDS"), "{e}");
}
