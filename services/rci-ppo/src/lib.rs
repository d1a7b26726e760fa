//! PPO behaviour policies (safety-unaware: trained on the task reward only) on libtorch.
//!
//! CleanRL `ppo_continuous_action` style with the paper's Table 2 hyper-parameters
//! ([`PpoConfig::paper_highway`], [`PpoConfig::paper_reach`]): separate [256, 256] tanh
//! policy and value nets, a state-independent log-std, Gaussian actions clipped to [-1, 1]
//! by the env (the unclipped sample feeds the log-prob), GAE, clipped surrogate, advantage
//! normalization, gradient-norm clipping. Time-limit truncations bootstrap the value,
//! terminations do not. The env's unsafe flags are never read.
//!
//! * [`train`] / [`train_on`]: run PPO on an [`rci_envs::EnvConfig`], reporting a
//!   [`PpoLog`] after every update.
//! * [`PpoPolicy`]: the result, an [`rci_rollout::Policy`] (`name() == "ppo"`), stochastic or
//!   deterministic, saved as safetensors weights plus a JSON config.
//!
//! Everything random derives from [`PpoConfig::seed`] through ChaCha streams (weight init
//! included), so two CPU runs with one seed give identical weights.

mod config;
mod policy;
mod ppo;
mod source;

pub use config::PpoConfig;
pub use policy::{META_FILE, PpoMeta, PpoPolicy, WEIGHTS_FILE};
pub use ppo::{PpoLog, bench_env_steps_per_s, compute_gae, train, train_on};
pub use source::PpoSource;

/// Why training, saving or loading failed.
#[derive(Debug, thiserror::Error)]
pub enum PpoError {
    #[error("invalid PPO config: {0}")]
    InvalidConfig(String),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    #[error("{0}")]
    Mismatch(String),
}
