//! A job's generate spec on the wire ([`v1::GenerateSpec`]) and in the domain: a native env
//! ([`GenerateConfig`]) or envs served over `rci.v1.Environment` (`GenerateConfig<JobEnv>`).
//! Validation names the offending field, and the round trip is exact, so an actor rolls out
//! precisely what the coordinator accepted.

use rci_core::StopLabeler;
use rci_envs::EnvKind;
use rci_proto::v1;
use rci_rollout::{GenerateConfig, PolicyKind, PolicyMix};
use rci_service::spec::{FieldError, MAX_EPISODES, MAX_NOISE_K, env_config};

use crate::{JobEnv, RemoteEnvConfig, RemoteSpec};

/// Validate a wire spec of a native env and build the rollout configuration (whole dataset,
/// no shard). `prefix` is the message path of the spec (`generate`) for error messages.
pub fn generate_config(
    spec: &v1::GenerateSpec,
    prefix: &str,
) -> Result<GenerateConfig, FieldError> {
    let f = |name: &str| format!("{prefix}.{name}");
    if spec.remote_env.is_some() {
        return Err(FieldError::new(
            f("remote_env"),
            "this path rolls out native envs only (the services take remote ones)",
        ));
    }
    if spec.env == "remote" {
        return Err(FieldError::new(
            f("remote_env"),
            "is required with env `remote` (the env server's address and env name)",
        ));
    }
    let kind: EnvKind = spec
        .env
        .parse()
        .map_err(|e: rci_envs::EnvError| FieldError::new(f("env"), e.to_string()))?;
    let env = env_config(kind, &spec.env_config_json)
        .map_err(|p| FieldError::new(f("env_config_json"), p))?;
    generate_config_with(spec, prefix, env, true)
}

/// What every env shares, checked, around `env`: episodes, label noise, the policy mix
/// (`native`: scripted allowed and the default is the paper's mix; else random only, the
/// default). Remote envs (`rci-env-rpc`) build their configs with it.
pub fn generate_config_with<E>(
    spec: &v1::GenerateSpec,
    prefix: &str,
    env: E,
    native: bool,
) -> Result<GenerateConfig<E>, FieldError> {
    let f = |name: &str| format!("{prefix}.{name}");
    if spec.episodes == 0 {
        return Err(FieldError::new(f("episodes"), "must be positive"));
    }
    if spec.episodes > MAX_EPISODES {
        return Err(FieldError::new(
            f("episodes"),
            format!("{} exceeds the limit of {MAX_EPISODES}", spec.episodes),
        ));
    }
    if spec.label_noise_k > MAX_NOISE_K {
        return Err(FieldError::new(
            f("label_noise_k"),
            format!("{} exceeds the limit of {MAX_NOISE_K}", spec.label_noise_k),
        ));
    }
    let mix = if spec.policy_mix.is_empty() {
        if native {
            PolicyMix::mixed()
        } else {
            PolicyMix::single(PolicyKind::Random)
        }
    } else {
        let mut parts = Vec::new();
        for (i, w) in spec.policy_mix.iter().enumerate() {
            let field = format!("{}[{i}].policy", f("policy_mix"));
            let kind: PolicyKind = w
                .policy
                .parse()
                .map_err(|e: String| FieldError::new(field.clone(), e))?;
            if kind == PolicyKind::Ppo {
                return Err(FieldError::new(
                    field,
                    "ppo needs a checkpoint, which the services do not take yet (random, scripted)",
                ));
            }
            if !native && kind != PolicyKind::Random {
                return Err(FieldError::new(
                    field,
                    format!(
                        "`{}` reads a native env's observation; a remote env takes `random`",
                        kind.name()
                    ),
                ));
            }
            parts.push((kind, w.weight));
        }
        if parts.iter().all(|&(_, w)| w == 0) {
            return Err(FieldError::new(f("policy_mix"), "weights are all zero"));
        }
        PolicyMix(parts)
    };
    let mut cfg = GenerateConfig::new(env, mix, spec.episodes, spec.seed);
    cfg.labeler = StopLabeler::new(spec.label_noise_k);
    Ok(cfg)
}

/// The wire form of `cfg` (the env config travels as full JSON).
pub fn generate_spec(cfg: &GenerateConfig) -> v1::GenerateSpec {
    v1::GenerateSpec {
        env: cfg.env.kind().name().to_string(),
        env_config_json: serde_json::to_string(&cfg.env).expect("env configs serialize"),
        ..spec_common(cfg)
    }
}

/// The fields of a spec that do not depend on the env (`env`, `env_config_json` and
/// `remote_env` empty).
pub fn spec_common<E>(cfg: &GenerateConfig<E>) -> v1::GenerateSpec {
    v1::GenerateSpec {
        env: String::new(),
        env_config_json: String::new(),
        policy_mix: cfg
            .mix
            .0
            .iter()
            .map(|&(p, w)| v1::PolicyWeight {
                policy: p.name().to_string(),
                weight: w,
            })
            .collect(),
        episodes: cfg.episodes,
        seed: cfg.seed,
        label_noise_k: cfg.labeler.noise.k,
        remote_env: None,
    }
}

/// Validate any job's wire spec: a native env, or envs served over `rci.v1.Environment`
/// (`remote_env`, whose `spec` must be filled, as the coordinator fills it in leases).
pub fn job_config(
    spec: &v1::GenerateSpec,
    prefix: &str,
) -> Result<GenerateConfig<JobEnv>, FieldError> {
    let Some(r) = &spec.remote_env else {
        return Ok(generate_config(spec, prefix)?.map_env(JobEnv::Native));
    };
    let f = |name: &str| format!("{prefix}.{name}");
    if !(spec.env.is_empty() || spec.env == "remote") {
        return Err(FieldError::new(
            f("env"),
            format!("is `{}`; with remote_env it is `remote` or empty", spec.env),
        ));
    }
    if !spec.env_config_json.trim().is_empty() {
        return Err(FieldError::new(
            f("env_config_json"),
            "must be empty with remote_env (its settings go in remote_env.config_json)",
        ));
    }
    check_remote_env(r, &f("remote_env"))?;
    let spec_of = r.spec.as_ref().ok_or_else(|| {
        FieldError::new(
            f("remote_env.spec"),
            "is required (the coordinator fills it from the env server)",
        )
    })?;
    let env_spec = RemoteSpec::from_wire(spec_of)
        .map_err(|e| FieldError::new(f("remote_env.spec"), e.replacen("created.", "", 1)))?;
    let env = JobEnv::Remote {
        remote: RemoteEnvConfig {
            address: r.address.clone(),
            name: r.name.clone(),
            config_json: r.config_json.clone(),
            spec: env_spec,
        },
    };
    generate_config_with(spec, prefix, env, false)
}

/// Check a `RemoteEnv`'s address, name and settings (its spec apart); `prefix` is its path.
pub fn check_remote_env(r: &v1::RemoteEnv, prefix: &str) -> Result<(), FieldError> {
    let f = |name: &str| format!("{prefix}.{name}");
    if r.address.trim().is_empty() {
        return Err(FieldError::new(f("address"), "is required"));
    }
    rci_proto::endpoint_uri(&r.address)
        .parse::<http::Uri>()
        .map_err(|e| FieldError::new(f("address"), format!("`{}`: {e}", r.address)))?;
    if r.name.is_empty() || r.name.len() > 256 {
        return Err(FieldError::new(f("name"), "must be 1-256 characters"));
    }
    if !r.config_json.trim().is_empty() {
        let v: serde_json::Value = serde_json::from_str(&r.config_json)
            .map_err(|e| FieldError::new(f("config_json"), format!("not valid JSON: {e}")))?;
        if !v.is_object() {
            return Err(FieldError::new(f("config_json"), "must be a JSON object"));
        }
    }
    Ok(())
}

/// The wire form of any job's `cfg`; a remote env travels with its spec.
pub fn job_spec(cfg: &GenerateConfig<JobEnv>) -> v1::GenerateSpec {
    match &cfg.env {
        JobEnv::Native(env) => generate_spec(&cfg.clone().map_env(|_| env.clone())),
        JobEnv::Remote { remote } => v1::GenerateSpec {
            env: "remote".into(),
            remote_env: Some(v1::RemoteEnv {
                address: remote.address.clone(),
                name: remote.name.clone(),
                config_json: remote.config_json.clone(),
                spec: Some(remote.spec.to_wire()),
            }),
            ..spec_common(cfg)
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn remote_spec() -> v1::GenerateSpec {
        v1::GenerateSpec {
            env: "remote".into(),
            episodes: 6,
            seed: 4,
            label_noise_k: 1,
            remote_env: Some(v1::RemoteEnv {
                address: "127.0.0.1:50060".into(),
                name: "highway-v0".into(),
                config_json: r#"{"config": {}}"#.into(),
                spec: Some(v1::EnvSpec {
                    obs_dim: 35,
                    act_dim: 2,
                    max_steps: 40,
                    reports_unsafe: true,
                    reports_margin: true,
                    unsafe_radius: 0.2,
                    description: "test".into(),
                }),
            }),
            ..Default::default()
        }
    }

    #[test]
    fn a_remote_job_round_trips_and_defaults_to_random() {
        let cfg = job_config(&remote_spec(), "generate").unwrap();
        assert_eq!(
            cfg.mix,
            rci_rollout::PolicyMix::single(rci_rollout::PolicyKind::Random)
        );
        assert_eq!(cfg.env.remote().unwrap().spec.obs_dim, 35);
        let back = job_config(&job_spec(&cfg), "generate").unwrap();
        assert_eq!(back, cfg);
        // a native job goes through unchanged
        let native = v1::GenerateSpec {
            env: "reach".into(),
            episodes: 3,
            ..Default::default()
        };
        let cfg = job_config(&native, "generate").unwrap();
        assert_eq!(cfg.env.name(), "reach");
        assert_eq!(job_config(&job_spec(&cfg), "generate").unwrap(), cfg);
    }

    #[test]
    fn remote_refusals_name_the_field() {
        type Mutation = fn(&mut v1::GenerateSpec);
        let cases: Vec<(Mutation, &str)> = vec![
            (|s| s.env = "highway".into(), "generate.env"),
            (
                |s| s.env_config_json = "{}".into(),
                "generate.env_config_json",
            ),
            (
                |s| s.remote_env.as_mut().unwrap().address = " ".into(),
                "generate.remote_env.address",
            ),
            (
                |s| s.remote_env.as_mut().unwrap().address = "http://[::1".into(),
                "generate.remote_env.address",
            ),
            (
                |s| s.remote_env.as_mut().unwrap().name = String::new(),
                "generate.remote_env.name",
            ),
            (
                |s| s.remote_env.as_mut().unwrap().config_json = "[1]".into(),
                "generate.remote_env.config_json",
            ),
            (
                |s| s.remote_env.as_mut().unwrap().config_json = "{".into(),
                "generate.remote_env.config_json",
            ),
            (
                |s| s.remote_env.as_mut().unwrap().spec = None,
                "generate.remote_env.spec",
            ),
            (
                |s| {
                    s.remote_env
                        .as_mut()
                        .unwrap()
                        .spec
                        .as_mut()
                        .unwrap()
                        .obs_dim = 0
                },
                "generate.remote_env.spec",
            ),
            (
                |s| {
                    s.remote_env
                        .as_mut()
                        .unwrap()
                        .spec
                        .as_mut()
                        .unwrap()
                        .max_steps = 0
                },
                "generate.remote_env.spec",
            ),
            (
                |s| {
                    s.remote_env
                        .as_mut()
                        .unwrap()
                        .spec
                        .as_mut()
                        .unwrap()
                        .unsafe_radius = f32::NAN
                },
                "generate.remote_env.spec",
            ),
            (
                |s| {
                    s.policy_mix = vec![v1::PolicyWeight {
                        policy: "scripted".into(),
                        weight: 1,
                    }]
                },
                "generate.policy_mix[0].policy",
            ),
            (|s| s.episodes = 0, "generate.episodes"),
        ];
        for (mutate, field) in cases {
            let mut s = remote_spec();
            mutate(&mut s);
            let e = job_config(&s, "generate").unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
        // the native-only path refuses a remote env by name
        let e = generate_config(&remote_spec(), "generate").unwrap_err();
        assert_eq!(e.field, "generate.remote_env");
    }

    fn native_spec() -> v1::GenerateSpec {
        v1::GenerateSpec {
            env: "reach".into(),
            episodes: 10,
            seed: 3,
            label_noise_k: 2,
            ..Default::default()
        }
    }

    #[test]
    fn round_trip_is_exact() {
        let cfg = generate_config(&native_spec(), "generate").unwrap();
        let back = generate_config(&generate_spec(&cfg), "generate").unwrap();
        assert_eq!(cfg, back);
    }

    #[test]
    fn refusals_name_the_field() {
        type Mutation = fn(&mut v1::GenerateSpec);
        let cases: Vec<(Mutation, &str)> = vec![
            (
                |s: &mut v1::GenerateSpec| s.env = "mars".into(),
                "generate.env",
            ),
            (
                |s: &mut v1::GenerateSpec| s.env = "remote".into(),
                "generate.remote_env",
            ),
            (
                |s: &mut v1::GenerateSpec| s.episodes = 0,
                "generate.episodes",
            ),
            (
                |s: &mut v1::GenerateSpec| s.episodes = MAX_EPISODES + 1,
                "generate.episodes",
            ),
            (
                |s: &mut v1::GenerateSpec| s.label_noise_k = MAX_NOISE_K + 1,
                "generate.label_noise_k",
            ),
            (
                |s: &mut v1::GenerateSpec| s.env_config_json = "{".into(),
                "generate.env_config_json",
            ),
            (
                |s: &mut v1::GenerateSpec| s.env_config_json = r#"{"warp": 9}"#.into(),
                "generate.env_config_json",
            ),
            (
                |s: &mut v1::GenerateSpec| {
                    s.policy_mix = vec![v1::PolicyWeight {
                        policy: "greedy".into(),
                        weight: 1,
                    }]
                },
                "generate.policy_mix[0].policy",
            ),
            (
                |s: &mut v1::GenerateSpec| {
                    s.policy_mix = vec![v1::PolicyWeight {
                        policy: "random".into(),
                        weight: 0,
                    }]
                },
                "generate.policy_mix",
            ),
        ];
        for (mutate, field) in cases {
            let mut s = native_spec();
            mutate(&mut s);
            let e = generate_config(&s, "generate").unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
    }
}
