//! Native simulators for RCI behind one [`Env`] trait.
//!
//! * [`highway`]: a faithful port of highway-env 1.12.1 `highway-v0` with continuous actions.
//! * [`reach`]: the FetchReach end-effector model with a fixed spherical hazard (Safe-reach).
//!
//! Envs write observations into caller-owned slices so the rollout hot path never
//! allocates; [`VecEnv`] steps many of them in one thread (the throughput path).

pub mod highway;
mod limits;
pub mod reach;
mod vec_env;

pub use limits::MAX_EPISODE_STEPS;
pub use vec_env::{BatchEnv, VecEnv};

use serde::{Deserialize, Serialize};

/// What one environment step reports besides the observation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepInfo {
    /// Task reward of this step (safety-unaware).
    pub reward: f32,
    /// The episode ended inside the MDP (highway: crashed).
    pub terminated: bool,
    /// The time limit was reached.
    pub truncated: bool,
    /// Ground truth of the unsafe criterion after this step; labelers read it, learners never.
    pub unsafe_event: bool,
    /// Signed distance to the unsafe set, in the criterion's own units (< 0 inside):
    /// the raw geometry that plots and diagnostics want.
    pub hazard_margin: f32,
}

/// One simulator. Deterministic given the seed passed to [`Env::reset`].
pub trait Env: Send {
    /// Length of the flat observation vector.
    fn obs_dim(&self) -> usize;
    /// Length of the action vector; every component is clipped to [-1, 1].
    fn act_dim(&self) -> usize;
    /// Episode length limit in policy steps.
    fn max_steps(&self) -> usize;
    /// The unsafe criterion's radius in [`StepInfo::hazard_margin`]'s units, so that
    /// `hazard_margin / unsafe_radius()` reads alike on every env (datasets store that).
    fn unsafe_radius(&self) -> f32;
    /// Start a new episode from `seed` and write the first observation into `obs`.
    fn reset(&mut self, seed: u64, obs: &mut [f32]);
    /// Apply `action`, advance one policy step and write the next observation into `obs`.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo;
}

/// The two tasks of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvKind {
    Highway,
    Reach,
}

impl EnvKind {
    pub const ALL: [EnvKind; 2] = [EnvKind::Highway, EnvKind::Reach];

    pub fn name(self) -> &'static str {
        match self {
            EnvKind::Highway => "highway",
            EnvKind::Reach => "reach",
        }
    }
}

impl std::fmt::Display for EnvKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for EnvKind {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "highway" => Ok(EnvKind::Highway),
            "reach" => Ok(EnvKind::Reach),
            other => Err(EnvError::UnknownEnv(other.to_string())),
        }
    }
}

/// Configuration of either env, as stored in dataset metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "env", rename_all = "lowercase")]
pub enum EnvConfig {
    Highway(highway::HighwayConfig),
    Reach(reach::ReachConfig),
}

impl EnvConfig {
    /// Every value where the simulator is defined (finite, in range, episodes of at most
    /// [`MAX_EPISODE_STEPS`]); an error names the field.
    pub fn validate(&self) -> Result<(), EnvError> {
        match self {
            EnvConfig::Highway(c) => c.validate(),
            EnvConfig::Reach(c) => c.validate(),
        }
    }

    pub fn default_for(kind: EnvKind) -> Self {
        match kind {
            EnvKind::Highway => EnvConfig::Highway(highway::HighwayConfig::default()),
            EnvKind::Reach => EnvConfig::Reach(reach::ReachConfig::default()),
        }
    }

    pub fn kind(&self) -> EnvKind {
        match self {
            EnvConfig::Highway(_) => EnvKind::Highway,
            EnvConfig::Reach(_) => EnvKind::Reach,
        }
    }

    /// Episode length limit in policy steps: [`Env::max_steps`] of an env built from this
    /// configuration, without building one (the horizon of a dataset's budget conversion).
    pub fn max_steps(&self) -> usize {
        match self {
            EnvConfig::Highway(c) => c.duration * c.policy_frequency.max(1) as usize,
            EnvConfig::Reach(c) => c.max_steps,
        }
    }

    /// The default configuration of `kind` with the fields of the JSON object `patch`
    /// replaced (a full config, with its `env` tag, is a patch too), checked where the
    /// simulator is defined ([`EnvConfig::validate`]). The error says what is wrong.
    pub fn from_patch(kind: EnvKind, patch: &str) -> Result<EnvConfig, String> {
        let base = Self::default_for(kind);
        if patch.trim().is_empty() {
            return Ok(base);
        }
        let patch: serde_json::Value =
            serde_json::from_str(patch).map_err(|e| format!("not valid JSON: {e}"))?;
        let serde_json::Value::Object(patch) = patch else {
            return Err("must be a JSON object of config fields".into());
        };
        let mut value = serde_json::to_value(&base).expect("env configs serialize");
        let obj = value.as_object_mut().expect("configs serialize as objects");
        for (k, v) in patch {
            if k == "env" {
                if v.as_str() != Some(kind.name()) {
                    return Err(format!("`env` is {v}, not {kind}"));
                }
                continue;
            }
            if !obj.contains_key(&k) {
                return Err(format!("`{k}` is not a field of the {kind} config"));
            }
            obj.insert(k, v);
        }
        let cfg: EnvConfig = serde_json::from_value(value).map_err(|e| format!("{e}"))?;
        cfg.validate().map_err(|e| e.to_string())?;
        Ok(cfg)
    }

    /// Build one env of this configuration.
    pub fn build(&self) -> Box<dyn Env> {
        match self {
            EnvConfig::Highway(c) => Box::new(highway::HighwayEnv::new(c.clone())),
            EnvConfig::Reach(c) => Box::new(reach::ReachEnv::new(c.clone())),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown env `{0}` (expected one of: highway, reach)")]
    UnknownEnv(String),
    #[error("invalid scene: {0}")]
    InvalidScene(String),
    #[error("scene JSON: {0}")]
    SceneJson(#[from] serde_json::Error),
    #[error("{field}: {reason}")]
    InvalidConfig { field: String, reason: String },
    /// An env in another process failed or answered out of contract.
    #[error("remote env: {0}")]
    Remote(String),
}

impl Env for Box<dyn Env> {
    fn obs_dim(&self) -> usize {
        (**self).obs_dim()
    }
    fn act_dim(&self) -> usize {
        (**self).act_dim()
    }
    fn max_steps(&self) -> usize {
        (**self).max_steps()
    }
    fn unsafe_radius(&self) -> f32 {
        (**self).unsafe_radius()
    }
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        (**self).reset(seed, obs)
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo {
        (**self).step(action, obs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The config's episode length is the built env's, for the defaults and for a
    /// non-default length on either env.
    #[test]
    fn config_max_steps_matches_the_env() {
        let mut configs: Vec<EnvConfig> = EnvKind::ALL
            .iter()
            .map(|&k| EnvConfig::default_for(k))
            .collect();
        configs.push(EnvConfig::Highway(highway::HighwayConfig {
            duration: 25,
            policy_frequency: 2,
            ..Default::default()
        }));
        configs.push(EnvConfig::Reach(reach::ReachConfig {
            max_steps: 17,
            ..Default::default()
        }));
        let want = [40, 50, 50, 17];
        for (c, want) in configs.iter().zip(want) {
            assert_eq!(c.max_steps(), want, "{c:?}");
            assert_eq!(c.build().max_steps(), want, "{c:?}");
        }
    }
}
