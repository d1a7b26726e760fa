//! One configuration loader for every service: defaults, then the TOML file, then one
//! `RCI_<FIELD>` environment variable per field, then command-line flags; each layer wins over
//! the ones before it.
//!
//! A service declares its fields once ([`service_config!`]): the config struct (file keys,
//! defaults) and the flags struct come from the same list, and the environment variables from
//! the config's serialized field names, so a new field gets all four layers with no further
//! code. Hand-rolled rather than figment: the environment comes in as an argument, so tests
//! need no process-wide `set_var`, and a bad value's error names the variable it came from.

use std::path::{Path, PathBuf};

use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::{Map, Value};

/// Every service's environment variables start with this.
pub const ENV_PREFIX: &str = "RCI_";

/// The `--help` epilogue of every service binary.
pub const LAYERS_HELP: &str = "Every config flag is also a key of the --config TOML file and \
an RCI_<FIELD> environment variable (--grace-s: grace_s, RCI_GRACE_S). Flags win over the \
environment, which wins over the file, which wins over the defaults.";

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("reading config {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("parsing config {path}: {source}")]
    Parse {
        path: String,
        source: Box<toml::de::Error>,
    },
    #[error("environment {var}={value:?}: {reason}")]
    Env {
        var: String,
        value: String,
        reason: String,
    },
    #[error("flag --{flag}: {reason}")]
    Flag { flag: String, reason: String },
    #[error("bad log filter `{0}`: {1}")]
    LogFilter(String, String),
    #[error("{0}")]
    Otlp(String),
}

/// The flags every service binary has besides its config's fields (flattened into each
/// binary's clap parser).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ServiceArgs {
    /// Address to listen on [default: the service's own port on 127.0.0.1].
    #[arg(long, env = "RCI_LISTEN")]
    pub listen: Option<String>,
    /// TOML file with any field of the service's config. Layers: defaults < this file <
    /// RCI_<FIELD> environment variables < flags.
    #[arg(long, env = "RCI_CONFIG")]
    pub config: Option<PathBuf>,
    /// Log filter (EnvFilter syntax); logs are JSON lines on stdout.
    #[arg(long, env = "RCI_LOG", default_value = "info")]
    pub log: String,
}

impl ServiceArgs {
    /// The service's config from every layer, with this process's environment.
    pub fn load<T: Serialize + DeserializeOwned + Default>(
        &self,
        flags: &impl Serialize,
    ) -> Result<T, ConfigError> {
        load_layered(self.config.as_deref(), std::env::vars(), flags)
    }

    /// The listen address, or the service's `default`.
    pub fn listen_or<'a>(&'a self, default: &'a str) -> &'a str {
        self.listen.as_deref().unwrap_or(default)
    }
}

/// Parse the TOML file at `path`, or the defaults when there is none. Unknown keys are an
/// error when `T` denies them (the service configs do).
pub fn load_toml<T: DeserializeOwned + Default>(path: Option<&Path>) -> Result<T, ConfigError> {
    let Some(path) = path else {
        return Ok(T::default());
    };
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.display().to_string(),
        source,
    })?;
    toml::from_str(&text).map_err(|source| ConfigError::Parse {
        path: path.display().to_string(),
        source: Box::new(source),
    })
}

/// `T` from its defaults, the TOML file at `toml` (if any), the `RCI_<FIELD>` variables among
/// `env`, and `flags` (a struct of `Option`s named like `T`'s fields; `None` = not given), in
/// that order. Variables that name no field are ignored (they belong to someone else); a
/// value that does not parse is an error naming the variable or flag.
pub fn load_layered<T: Serialize + DeserializeOwned + Default>(
    toml: Option<&Path>,
    env: impl IntoIterator<Item = (String, String)>,
    flags: &impl Serialize,
) -> Result<T, ConfigError> {
    let from_file: T = load_toml(toml)?;
    let mut fields = as_object(&from_file);
    let defaults = as_object(&T::default());
    for (var, value) in env {
        let Some(name) = var.strip_prefix(ENV_PREFIX) else {
            continue;
        };
        let key = name.to_ascii_lowercase();
        let Some(default) = defaults.get(&key) else {
            continue;
        };
        let bad = |reason: String| ConfigError::Env {
            var: var.clone(),
            value: value.clone(),
            reason,
        };
        let v = coerce(&value, default).map_err(bad)?;
        fields.insert(key.clone(), v);
        check::<T>(&fields, &key).map_err(bad)?;
    }
    let flags = serde_json::to_value(flags).map_err(|e| ConfigError::Flag {
        flag: "?".into(),
        reason: e.to_string(),
    })?;
    for (key, v) in flags.as_object().into_iter().flatten() {
        if v.is_null() {
            continue;
        }
        let bad = |reason: String| ConfigError::Flag {
            flag: key.replace('_', "-"),
            reason,
        };
        if !defaults.contains_key(key) {
            return Err(bad("names no field of the config".into()));
        }
        fields.insert(key.clone(), v.clone());
        check::<T>(&fields, key).map_err(bad)?;
    }
    serde_json::from_value(Value::Object(fields)).map_err(|e| ConfigError::Flag {
        flag: "?".into(),
        reason: e.to_string(),
    })
}

fn as_object<T: Serialize>(t: &T) -> Map<String, Value> {
    match serde_json::to_value(t) {
        Ok(Value::Object(m)) => m,
        _ => Map::new(),
    }
}

/// An environment string as the JSON type of the field's default: numbers and booleans
/// parsed, strings (and unset options) kept as they are, lists and tables as JSON.
fn coerce(value: &str, default: &Value) -> Result<Value, String> {
    match default {
        Value::String(_) | Value::Null => Ok(Value::String(value.to_string())),
        Value::Bool(_) => match value.trim().to_ascii_lowercase().as_str() {
            "true" | "1" | "yes" | "on" => Ok(Value::Bool(true)),
            "false" | "0" | "no" | "off" => Ok(Value::Bool(false)),
            _ => Err("expected true or false".into()),
        },
        Value::Number(_) => match serde_json::from_str::<Value>(value.trim()) {
            Ok(v @ Value::Number(_)) => Ok(v),
            _ => Err("expected a number".into()),
        },
        Value::Array(_) | Value::Object(_) => {
            serde_json::from_str(value).map_err(|e| format!("expected JSON: {e}"))
        }
    }
}

/// Whether `fields` still make a `T`, reported for the field just set.
fn check<T: DeserializeOwned>(fields: &Map<String, Value>, key: &str) -> Result<(), String> {
    serde_json::from_value::<T>(Value::Object(fields.clone()))
        .map(drop)
        .map_err(|e| format!("{key}: {e}"))
}

/// Declare a service's config struct and its flags struct from one field list: each field
/// once, with its doc (the TOML key's and the flag's help) and its default.
///
/// ```ignore
/// rci_service::service_config! {
///     /// Settings of the thing.
///     pub struct ThingConfig, flags ThingFlags {
///         /// Seconds to wait.
///         wait_s: f64 = 1.0,
///     }
/// }
/// ```
///
/// gives `ThingConfig` (serde, every key optional, unknown keys refused, `Default` from the
/// list; every service config also gets the TLS and token fields of [`crate::Security`],
/// and `security()` to read them) and `ThingFlags` (clap `Args`, `--wait-s`, every flag optional) for
/// [`ServiceArgs::load`]. The calling crate needs `clap` (its derive names it directly).
#[macro_export]
macro_rules! service_config {
    (
        $(#[$smeta:meta])*
        pub struct $name:ident, flags $flags:ident {
            $( $(#[$fmeta:meta])* $field:ident : $ty:ty = $default:expr, )*
        }
    ) => {
        $(#[$smeta])*
        #[derive(
            Debug,
            Clone,
            PartialEq,
            $crate::__private::serde::Serialize,
            $crate::__private::serde::Deserialize,
        )]
        #[serde(crate = "rci_service::__private::serde", default, deny_unknown_fields)]
        pub struct $name {
            $( $(#[$fmeta])* pub $field: $ty, )*
            /// PEM certificate chain this service serves TLS with (with `tls_key`); unset =
            /// plaintext.
            pub tls_cert: Option<std::path::PathBuf>,
            /// PEM private key of `tls_cert`.
            pub tls_key: Option<std::path::PathBuf>,
            /// PEM CA bundle the services this one calls are verified against; set = its
            /// clients speak TLS.
            pub tls_ca: Option<std::path::PathBuf>,
            /// Bearer token the client-facing APIs (Coordinator, Policy) require; unset = none.
            pub api_token: Option<String>,
            /// Bearer token the internal calls between the services require and carry.
            pub internal_token: Option<String>,
        }

        impl Default for $name {
            fn default() -> Self {
                Self {
                    $( $field: $default, )*
                    tls_cert: None,
                    tls_key: None,
                    tls_ca: None,
                    api_token: None,
                    internal_token: None,
                }
            }
        }

        impl $name {
            /// The TLS files and tokens of this config ([`rci_service::Security`]).
            pub fn security(&self) -> $crate::Security {
                $crate::Security {
                    tls_cert: self.tls_cert.clone(),
                    tls_key: self.tls_key.clone(),
                    tls_ca: self.tls_ca.clone(),
                    api_token: self.api_token.clone(),
                    internal_token: self.internal_token.clone(),
                }
            }
        }

        #[doc = concat!(
            "Command-line overrides of [`", stringify!($name), "`], one optional flag per ",
            "field: the top layer of [`rci_service::load_layered`]."
        )]
        #[derive(Debug, Clone, Default, ::clap::Args, $crate::__private::serde::Serialize)]
        #[serde(crate = "rci_service::__private::serde")]
        pub struct $flags {
            $( $(#[$fmeta])* #[arg(long)] pub $field: Option<$ty>, )*
            /// PEM certificate chain to serve TLS with (with --tls-key).
            #[arg(long)]
            pub tls_cert: Option<std::path::PathBuf>,
            /// PEM private key of --tls-cert.
            #[arg(long)]
            pub tls_key: Option<std::path::PathBuf>,
            /// PEM CA bundle to verify the called services against (their clients use TLS).
            #[arg(long)]
            pub tls_ca: Option<std::path::PathBuf>,
            /// Bearer token the client-facing APIs require (prefer RCI_API_TOKEN: flags show
            /// in `ps`).
            #[arg(long)]
            pub api_token: Option<String>,
            /// Bearer token of the internal calls (prefer RCI_INTERNAL_TOKEN).
            #[arg(long)]
            pub internal_token: Option<String>,
        }
    };
}

/// What [`service_config!`] expands to, so callers need no serde dependency of their own.
#[doc(hidden)]
pub mod __private {
    pub use serde;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Cfg {
        port: u16,
        name: String,
        ratio: f64,
        on: bool,
        peer: Option<String>,
    }

    impl Default for Cfg {
        fn default() -> Self {
            Self {
                port: 1,
                name: "a".into(),
                ratio: 0.5,
                on: false,
                peer: None,
            }
        }
    }

    #[derive(Default, Serialize)]
    struct Flags {
        port: Option<u16>,
        name: Option<String>,
    }

    fn vars(v: &[(&str, &str)]) -> Vec<(String, String)> {
        v.iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect()
    }

    #[test]
    fn each_layer_wins_over_the_one_before() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        std::fs::write(&file, "port = 2\nname = \"file\"\nratio = 0.25\n").unwrap();
        let env = vars(&[
            ("RCI_PORT", "3"),
            ("RCI_ON", "true"),
            ("RCI_PEER", "x:1"),
            ("RCI_UNRELATED", "ignored"),
            ("HOME", "/root"),
        ]);
        let flags = Flags {
            port: Some(4),
            name: None,
        };
        let c: Cfg = load_layered(Some(&file), env, &flags).unwrap();
        assert_eq!(
            c,
            Cfg {
                port: 4,
                name: "file".into(),
                ratio: 0.25,
                on: true,
                peer: Some("x:1".into()),
            }
        );
        let none: Cfg = load_layered(None, vec![], &Flags::default()).unwrap();
        assert_eq!(none, Cfg::default());
    }

    #[test]
    fn a_bad_value_names_where_it_came_from() {
        let e = load_layered::<Cfg>(None, vars(&[("RCI_RATIO", "fast")]), &Flags::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("RCI_RATIO") && e.contains("number"), "{e}");
        let e = load_layered::<Cfg>(None, vars(&[("RCI_PORT", "70000")]), &Flags::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("RCI_PORT") && e.contains("port"), "{e}");
        let e = load_layered::<Cfg>(None, vars(&[("RCI_ON", "maybe")]), &Flags::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("RCI_ON"), "{e}");
    }
}
