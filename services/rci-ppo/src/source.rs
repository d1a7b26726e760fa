//! PPO checkpoints as a [`PolicySource`] for dataset generation.

use std::path::{Path, PathBuf};

use rci_envs::EnvKind;
use rci_rollout::{Builtin, Policy, PolicyKind, PolicySource};

use crate::{PpoError, PpoPolicy};

/// Built-in policies, plus [`PolicyKind::Ppo`] loaded from one checkpoint directory. Each
/// generation block loads its own instance (a policy is `Send`, not `Sync`), so the source
/// holds only the path.
#[derive(Debug, Clone)]
pub struct PpoSource {
    dir: PathBuf,
}

impl PpoSource {
    /// Checks the checkpoint once (it loads, and was trained on `env`), so a wrong path or env
    /// fails before any rollout.
    pub fn open(dir: &Path, env: EnvKind) -> Result<Self, PpoError> {
        let policy = PpoPolicy::load(dir)?;
        if policy.env() != env {
            return Err(PpoError::Mismatch(format!(
                "the PPO checkpoint in {} was trained on {}, not {env}",
                dir.display(),
                policy.env()
            )));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

impl PolicySource for PpoSource {
    fn build(
        &self,
        kind: PolicyKind,
        env: EnvKind,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Box<dyn Policy>, String> {
        if kind != PolicyKind::Ppo {
            return Builtin.build(kind, env, obs_dim, act_dim);
        }
        let p = PpoPolicy::load(&self.dir)
            .map_err(|e| format!("PPO checkpoint {}: {e}", self.dir.display()))?;
        Ok(Box::new(p))
    }
}
