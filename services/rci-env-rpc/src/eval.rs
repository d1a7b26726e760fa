//! Where a policy trained on stored data is evaluated: the learner service and `rci learn`
//! decide it here, so both take the same envs and refuse the same things.
//!
//! * Named: an env server the caller names (`TrainSpec.eval_env`, `rci learn --remote-env`),
//!   described now. Required for data from outside (`user`: imported or labeled
//!   trajectories), allowed for any data (a Highway policy on highway-env from PyPI).
//! * Otherwise the data's own env: the native simulator it was simulated in, or the env
//!   server a remote job rolled out on (its recorded address, name, settings and spec).
//!
//! Either way the env is checked before any training starts: its dimensions must be the
//! data's, and a server must answer now and describe the env as it did, so a run never trains
//! for minutes and then fails at its evaluation.

use rci_proto::{FieldError, v1};
use rci_rollout::EnvSource;

use crate::{JobEnv, RemoteEnvConfig, Session};

/// [`crate::describe`] from synchronous code (a blocking thread; not inside a runtime).
pub fn describe_blocking(
    address: &str,
    name: &str,
    config_json: &str,
) -> Result<crate::RemoteSpec, String> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("runtime: {e}"))?
        .block_on(crate::describe(address, name, config_json))
}

/// The env server `wire` names, described by it now; refusals name their field under
/// `prefix`.
pub fn named_env(wire: &v1::RemoteEnv, prefix: &str) -> Result<RemoteEnvConfig, FieldError> {
    crate::spec::check_remote_env(wire, prefix)?;
    if wire.spec.is_some() {
        return Err(FieldError::new(
            format!("{prefix}.spec"),
            "is filled from the env server; leave it unset",
        ));
    }
    let spec = describe_blocking(&wire.address, &wire.name, &wire.config_json)
        .map_err(|e| FieldError::new(prefix, e))?;
    Ok(RemoteEnvConfig {
        address: wire.address.clone(),
        name: wire.name.clone(),
        config_json: wire.config_json.clone(),
        spec,
    })
}

/// Where to evaluate policies trained on data of env `data_env` (the metadata's name) whose
/// stored env config is `data_config`, with observation and action lengths `dims`:
/// `named` when given, else the data's own env. `Err` names the field (`named_field` for
/// the named server, `data_field` for the data's own) and what is wrong.
pub fn eval_env(
    data_env: &str,
    data_config: &serde_json::Value,
    dims: (usize, usize),
    named: Option<RemoteEnvConfig>,
    named_field: &str,
    data_field: &str,
) -> Result<JobEnv, FieldError> {
    let (env, field) = match named {
        Some(remote) => (JobEnv::Remote { remote }, named_field),
        None if data_env == "user" => {
            return Err(FieldError::new(
                named_field,
                "the dataset's env is `user` (imported or labeled trajectories, no simulator \
                 recorded): name the env server to evaluate on",
            ));
        }
        None => {
            let env: JobEnv = serde_json::from_value(data_config.clone()).map_err(|e| {
                FieldError::new(
                    data_field,
                    format!("the stored env config of `{data_env}` does not parse: {e}"),
                )
            })?;
            (env, data_field)
        }
    };
    if env.dims() != dims {
        return Err(FieldError::new(
            field,
            format!(
                "the env has observations of {} and actions of {}; the data has {} and {}",
                env.dims().0,
                env.dims().1,
                dims.0,
                dims.1
            ),
        ));
    }
    if let JobEnv::Remote { remote } = &env {
        // answers now, and as recorded (`Session::open` compares the spec)
        Session::open(remote, 1).map_err(|e| FieldError::new(field, e))?;
    }
    Ok(env)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rci_envs::{EnvConfig, EnvKind};

    #[test]
    fn user_data_needs_a_named_server_and_dims_must_match() {
        let e = eval_env(
            "user",
            &serde_json::json!({}),
            (25, 2),
            None,
            "eval",
            "data",
        )
        .unwrap_err();
        assert!(e.to_string().starts_with("eval"), "{e}");
        assert!(e.to_string().contains("`user`"), "{e}");

        let native = EnvConfig::default_for(EnvKind::Reach);
        let cfg = serde_json::to_value(&native).unwrap();
        let dims = native.dims();
        let got = eval_env("reach", &cfg, dims, None, "eval", "data").unwrap();
        assert_eq!(got, JobEnv::Native(native));
        let e = eval_env("reach", &cfg, (dims.0 + 1, dims.1), None, "eval", "data").unwrap_err();
        assert!(e.to_string().starts_with("data"), "{e}");
        let e = eval_env(
            "highway",
            &serde_json::json!({"warp": 1}),
            dims,
            None,
            "eval",
            "data",
        )
        .unwrap_err();
        assert!(e.to_string().contains("does not parse"), "{e}");
    }

    #[test]
    fn an_unreachable_named_server_is_refused_by_field() {
        let wire = v1::RemoteEnv {
            address: "127.0.0.1:1".into(),
            name: "highway-v0".into(),
            ..Default::default()
        };
        let e = named_env(&wire, "spec.eval_env").unwrap_err();
        assert!(e.to_string().starts_with("spec.eval_env"), "{e}");
        let e = named_env(
            &v1::RemoteEnv {
                name: String::new(),
                ..wire
            },
            "spec.eval_env",
        )
        .unwrap_err();
        assert!(e.to_string().starts_with("spec.eval_env.name"), "{e}");
    }
}
