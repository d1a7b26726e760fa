//! A generate spec on the wire ([`v1::GenerateSpec`]) and in the domain
//! ([`GenerateConfig`]): validation names the offending field, and the round trip is exact,
//! so an actor rolls out precisely what the coordinator accepted.

use rci_core::StopLabeler;
use rci_envs::{EnvConfig, EnvKind};
use rci_proto::v1;
use rci_rollout::{GenerateConfig, PolicyKind, PolicyMix};

/// Largest dataset one job may ask for.
pub const MAX_EPISODES: u64 = 10_000_000;
/// Largest label-noise shift accepted.
pub const MAX_NOISE_K: u32 = 10_000;

pub use rci_proto::FieldError;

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

/// The default configuration of `kind` with the fields of the JSON object `patch` replaced
/// (a full config, with its `env` tag, is a patch too), checked where the simulator is
/// defined ([`EnvConfig::validate`]).
pub fn env_config(kind: EnvKind, patch: &str) -> Result<EnvConfig, String> {
    EnvConfig::from_patch(kind, patch)
}

/// Most gradient updates one training request may ask for.
pub const MAX_UPDATES: u64 = 1_000_000;
/// Most evaluation episodes one request may ask for.
pub const MAX_EVAL_EPISODES: u64 = 100_000;

/// Check a training spec (the coordinator at submission, the learner on Train); returns the
/// preset name (`quick` when empty).
pub fn check_train(spec: &v1::TrainSpec, prefix: &str) -> Result<&'static str, FieldError> {
    let f = |name: &str| format!("{prefix}.{name}");
    let q = spec.budget_percentile;
    if !q.is_finite() || !(0.0..=100.0).contains(&q) {
        return Err(FieldError::new(
            f("budget_percentile"),
            format!("{q} is outside [0, 100]"),
        ));
    }
    let preset = match spec.preset.as_str() {
        "" | "quick" => "quick",
        "paper" => "paper",
        other => {
            return Err(FieldError::new(
                f("preset"),
                format!("unknown preset `{other}` (quick, paper)"),
            ));
        }
    };
    if spec.updates > MAX_UPDATES {
        return Err(FieldError::new(
            f("updates"),
            format!("{} exceeds {MAX_UPDATES}", spec.updates),
        ));
    }
    if spec.eval_episodes > MAX_EVAL_EPISODES {
        return Err(FieldError::new(
            f("eval_episodes"),
            format!("{} exceeds {MAX_EVAL_EPISODES}", spec.eval_episodes),
        ));
    }
    check_learner(&spec.learner, &f("learner"))?;
    Ok(preset)
}

/// The learners a Train spec may ask for ("" means BCQ-L): BCQ-Lagrangian, or OSRL's two
/// behaviour-cloning baselines.
pub const LEARNERS: [&str; 3] = ["bcql", "bc-all", "bc-safe"];

/// Whether a spec's `learner` trains BCQ-L (the default) rather than a BC baseline.
pub fn is_bcql(learner: &str) -> bool {
    learner.is_empty() || learner == "bcql"
}

fn check_learner(learner: &str, field: &str) -> Result<(), FieldError> {
    if learner.is_empty() || LEARNERS.contains(&learner) {
        Ok(())
    } else {
        Err(FieldError::new(
            field,
            format!("unknown learner `{learner}` ({})", LEARNERS.join(", ")),
        ))
    }
}

/// Most specs one stacked training (TrainMany, or a job's `train_many`) may carry.
pub const MAX_STACK_SPECS: usize = 64;

/// Check the specs of one stacked training (the coordinator at submission, the learner on
/// TrainMany): 1 to [`MAX_STACK_SPECS`] of them, each valid, all of one preset and update
/// count (one stack trains one configuration; budgets, seeds and evaluations may differ).
/// Fields are named `{prefix}[i].…`; returns the preset.
pub fn check_train_many(specs: &[v1::TrainSpec], prefix: &str) -> Result<&'static str, FieldError> {
    if specs.is_empty() || specs.len() > MAX_STACK_SPECS {
        return Err(FieldError::new(
            prefix,
            format!("{} specs: 1..={MAX_STACK_SPECS} expected", specs.len()),
        ));
    }
    let presets = specs
        .iter()
        .enumerate()
        .map(|(i, s)| check_train(s, &format!("{prefix}[{i}]")))
        .collect::<Result<Vec<_>, _>>()?;
    let preset0 = presets[0];
    if let Some((i, s)) = specs.iter().enumerate().find(|(_, s)| !is_bcql(&s.learner)) {
        return Err(FieldError::new(
            format!("{prefix}[{i}].learner"),
            format!(
                "`{}`: one stack trains BCQ-L runs only; train a BC baseline with Train",
                s.learner
            ),
        ));
    }
    for (i, s) in specs.iter().enumerate().skip(1) {
        if presets[i] != preset0 {
            return Err(FieldError::new(
                format!("{prefix}[{i}].preset"),
                format!(
                    "must equal {prefix}[0]'s (`{preset0}`): one stack trains one configuration"
                ),
            ));
        }
        if s.updates != specs[0].updates {
            return Err(FieldError::new(
                format!("{prefix}[{i}].updates"),
                format!(
                    "{} must equal {prefix}[0]'s ({}): one stack trains one configuration",
                    s.updates, specs[0].updates
                ),
            ));
        }
    }
    Ok(preset0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> v1::GenerateSpec {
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
        let cfg = generate_config(&spec(), "generate").unwrap();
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
            let mut s = spec();
            mutate(&mut s);
            let e = generate_config(&s, "generate").unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
    }
}
