//! Bring your own environment over `rci.v1.Environment` (proto/rci/v1/environment.proto, in
//! the spirit of dm_env_rpc: one bidirectional stream is one session of lockstepped envs).
//!
//! * [`client`]: a session as an [`rci_envs::BatchEnv`], so `rci_rollout::generate_with`
//!   rolls out, labels and collects a remote env's episodes exactly as a native one's. Every
//!   answer is checked against the contract (slots, lengths, finite values) and against the
//!   [`RemoteSpec`] recorded when the job was accepted.
//! * [`server`]: rci's own simulators behind the same protocol (`rci env serve`), the
//!   reference server: a job on it gives the embedded path's dataset bit for bit.
//! * [`JobEnv`]: what a job rolls out, a native config or a remote env.
//! * [`eval`]: where a policy trained on stored data is evaluated (the data's own env, or a
//!   server the caller names), checked before training starts.
//! * [`spec`]: a job's generate spec from the wire to a rollout config (native or remote)
//!   and back, each refusal naming its field; the coordinator and the actors share it.
//!
//! No algorithm lives here, and the domain crates never see this one.

pub mod client;
pub mod eval;
pub mod server;
pub mod spec;

use std::time::Duration;

use rci_envs::{BatchEnv, EnvConfig, EnvError, EnvKind, MAX_EPISODE_STEPS};
use rci_rollout::EnvSource;
use serde::{Deserialize, Serialize};

pub use client::{Session, describe};
pub use server::NativeEnvs;

/// Most envs one session may hold.
pub const MAX_SLOTS: usize = 1024;
/// Longest observation or action vector a remote env may declare.
pub const MAX_DIM: usize = 65_536;
/// How long a client waits for any one answer before the session fails (a hung server
/// fails the shard, whose lease then goes to another attempt, instead of holding it).
pub const ANSWER_TIMEOUT: Duration = Duration::from_secs(60);

/// What an env server said about its envs when the job was accepted; every later session
/// must say the same, or it fails (a server swapped under a running job is an error, not a
/// dataset of two envs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RemoteSpec {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub max_steps: usize,
    pub reports_unsafe: bool,
    pub reports_margin: bool,
    pub unsafe_radius: f32,
    pub description: String,
}

impl RemoteSpec {
    /// Check a spec from the wire; the error names the field.
    pub fn from_wire(s: &rci_proto::v1::EnvSpec) -> Result<Self, String> {
        let dim = |name: &str, v: u32| {
            if v == 0 || v as usize > MAX_DIM {
                Err(format!("created.{name}: {v} is outside 1..={MAX_DIM}"))
            } else {
                Ok(v as usize)
            }
        };
        let obs_dim = dim("obs_dim", s.obs_dim)?;
        let act_dim = dim("act_dim", s.act_dim)?;
        if s.max_steps == 0 || s.max_steps as usize > MAX_EPISODE_STEPS {
            return Err(format!(
                "created.max_steps: {} is outside 1..={MAX_EPISODE_STEPS}",
                s.max_steps
            ));
        }
        if !s.unsafe_radius.is_finite() || s.unsafe_radius < 0.0 {
            return Err(format!(
                "created.unsafe_radius: {} is not a finite value >= 0",
                s.unsafe_radius
            ));
        }
        Ok(Self {
            obs_dim,
            act_dim,
            max_steps: s.max_steps as usize,
            reports_unsafe: s.reports_unsafe,
            reports_margin: s.reports_margin,
            unsafe_radius: s.unsafe_radius,
            description: s.description.chars().take(256).collect(),
        })
    }

    pub fn to_wire(&self) -> rci_proto::v1::EnvSpec {
        rci_proto::v1::EnvSpec {
            obs_dim: self.obs_dim as u32,
            act_dim: self.act_dim as u32,
            max_steps: self.max_steps as u32,
            reports_unsafe: self.reports_unsafe,
            reports_margin: self.reports_margin,
            unsafe_radius: self.unsafe_radius,
            description: self.description.clone(),
        }
    }
}

/// An env served by another process: where, what to create, and what the server said it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RemoteEnvConfig {
    /// `host:port` or a URI of the `rci.v1.Environment` server.
    pub address: String,
    /// What to create, in the server's terms (a Gymnasium id such as `highway-v0`).
    pub name: String,
    /// Settings passed on to the server verbatim (JSON object text; empty = its defaults).
    pub config_json: String,
    pub spec: RemoteSpec,
}

impl EnvSource for RemoteEnvConfig {
    fn dims(&self) -> (usize, usize) {
        (self.spec.obs_dim, self.spec.act_dim)
    }
    fn native_kind(&self) -> Option<EnvKind> {
        None
    }
    fn open(&self, slots: usize) -> Result<Box<dyn BatchEnv>, EnvError> {
        Ok(Box::new(Session::open(self, slots)?))
    }
}

/// What a job rolls out: one of rci's simulators, or envs served over `rci.v1.Environment`.
/// Untagged, so a native job's JSON is exactly the `EnvConfig` it always was (stored jobs
/// and dataset metadata read as before); a remote one is `{"remote": {...}}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum JobEnv {
    Native(EnvConfig),
    Remote { remote: RemoteEnvConfig },
}

impl JobEnv {
    /// The env name datasets record: `highway`, `reach`, or `remote`.
    pub fn name(&self) -> &'static str {
        match self {
            JobEnv::Native(c) => c.kind().name(),
            JobEnv::Remote { .. } => "remote",
        }
    }

    /// Episode length limit in steps.
    pub fn max_steps(&self) -> usize {
        match self {
            JobEnv::Native(c) => c.max_steps(),
            JobEnv::Remote { remote } => remote.spec.max_steps,
        }
    }

    pub fn native(&self) -> Option<&EnvConfig> {
        match self {
            JobEnv::Native(c) => Some(c),
            JobEnv::Remote { .. } => None,
        }
    }

    pub fn remote(&self) -> Option<&RemoteEnvConfig> {
        match self {
            JobEnv::Native(_) => None,
            JobEnv::Remote { remote } => Some(remote),
        }
    }
}

impl EnvSource for JobEnv {
    fn dims(&self) -> (usize, usize) {
        match self {
            JobEnv::Native(c) => c.dims(),
            JobEnv::Remote { remote } => remote.dims(),
        }
    }
    fn native_kind(&self) -> Option<EnvKind> {
        match self {
            JobEnv::Native(c) => Some(c.kind()),
            JobEnv::Remote { .. } => None,
        }
    }
    fn open(&self, slots: usize) -> Result<Box<dyn BatchEnv>, EnvError> {
        match self {
            JobEnv::Native(c) => c.open(slots),
            JobEnv::Remote { remote } => remote.open(slots),
        }
    }
}

/// Serve rci's own simulators over `rci.v1.Environment` on `listener` until `shutdown`
/// (`rci env serve`), with health and reflection like every service.
pub async fn serve(
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), tonic::transport::Error> {
    let (reporter, health, reflection) = rci_service::health_and_reflection();
    reporter
        .set_serving::<rci_proto::v1::environment_server::EnvironmentServer<NativeEnvs>>()
        .await;
    tracing::info!(addr = ?listener.local_addr().ok(), "native env server serving");
    let router = rci_service::server()
        .add_service(health)
        .add_service(reflection)
        .add_service(NativeEnvs.into_service());
    rci_service::serve_with_grace(listener, Duration::from_secs(2), shutdown, router).await
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A native job's JSON is the bare `EnvConfig`, so jobs stored before remote envs
    /// existed read back unchanged; a remote one round-trips too.
    #[test]
    fn job_env_json_keeps_the_native_form() {
        let native = EnvConfig::default_for(EnvKind::Reach);
        let j = serde_json::to_value(JobEnv::Native(native.clone())).unwrap();
        assert_eq!(j, serde_json::to_value(&native).unwrap());
        let back: JobEnv = serde_json::from_value(j).unwrap();
        assert_eq!(back, JobEnv::Native(native));
        let remote = JobEnv::Remote {
            remote: RemoteEnvConfig {
                address: "127.0.0.1:1".into(),
                name: "highway-v0".into(),
                config_json: "{}".into(),
                spec: RemoteSpec {
                    obs_dim: 25,
                    act_dim: 2,
                    max_steps: 40,
                    reports_unsafe: true,
                    reports_margin: false,
                    unsafe_radius: 0.2,
                    description: "test".into(),
                },
            },
        };
        let back: JobEnv = serde_json::from_value(serde_json::to_value(&remote).unwrap()).unwrap();
        assert_eq!(back, remote);
        assert_eq!(remote.name(), "remote");
        assert_eq!(remote.max_steps(), 40);
    }
}
