//! The checks of a job's wire spec that need no learner or rollout type: limits, env
//! configs, training specs. Each refusal names the offending field. Turning a generate spec
//! into a rollout configuration lives with the rollout-facing code (`rci_env_rpc::spec`), so
//! this crate, which every service links, has no arrow into the learning layer (the
//! architecture test keeps it so).

use rci_envs::{EnvConfig, EnvKind};
use rci_proto::v1;

/// Largest dataset one job may ask for.
pub const MAX_EPISODES: u64 = 10_000_000;
/// Largest label-noise shift accepted.
pub const MAX_NOISE_K: u32 = 10_000;

pub use rci_proto::FieldError;

/// The default configuration of `kind` with the fields of the JSON object `patch` replaced
/// (a full config, with its `env` tag, is a patch too), checked where the simulator is
/// defined ([`EnvConfig::validate`]).
pub fn env_config(kind: EnvKind, patch: &str) -> Result<EnvConfig, String> {
    EnvConfig::from_patch(kind, patch)
}

/// Most gradient updates one training request may ask for.
pub const MAX_UPDATES: u64 = 1_000_000;
/// Longest `bcql_config_json` a training spec may carry (a whole config is about 1 KiB).
pub const MAX_CONFIG_JSON_BYTES: usize = 64 * 1024;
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
    if !spec.bcql_config_json.is_empty() {
        if !spec.preset.is_empty() {
            return Err(FieldError::new(
                f("preset"),
                "leave it empty when bcql_config_json gives the whole configuration",
            ));
        }
        if spec.bcql_config_json.len() > MAX_CONFIG_JSON_BYTES {
            return Err(FieldError::new(
                f("bcql_config_json"),
                format!(
                    "{} bytes exceed {MAX_CONFIG_JSON_BYTES}",
                    spec.bcql_config_json.len()
                ),
            ));
        }
        if !is_bcql(&spec.learner) {
            return Err(FieldError::new(
                f("bcql_config_json"),
                format!("configures BCQ-L, not `{}`", spec.learner),
            ));
        }
    }
    if let Some(d) = spec.budget
        && !(d.is_finite() && d >= 0.0)
    {
        return Err(FieldError::new(
            f("budget"),
            format!("{d} must be finite and >= 0"),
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
        if s.bcql_config_json != specs[0].bcql_config_json {
            return Err(FieldError::new(
                format!("{prefix}[{i}].bcql_config_json"),
                format!("must equal {prefix}[0]'s: one stack trains one configuration"),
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
