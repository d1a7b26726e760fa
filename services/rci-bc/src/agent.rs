//! The evaluation policy: OSRL's `BC.act`, `action = actor(obs)`, deterministic.

use std::path::Path;

use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use crate::BcError;
use crate::learner::Bc;
use crate::nets::MlpActor;

/// A trained behaviour-cloning policy (a copy of the actor, independent of the learner).
#[derive(Debug)]
pub struct BcAgent {
    pub obs_dim: usize,
    pub act_dim: usize,
    actor: MlpActor,
    device: Device,
}

impl BcAgent {
    pub(crate) fn new(actor: MlpActor, obs_dim: usize, act_dim: usize, device: Device) -> Self {
        Self {
            obs_dim,
            act_dim,
            actor,
            device,
        }
    }

    /// The agent of a checkpoint written by [`Bc::save`], on `device`.
    pub fn load(dir: &Path, device: Device) -> Result<Self, BcError> {
        Ok(Bc::load(dir, device)?.agent())
    }

    /// Actions for `n` states (`obs`: `n * obs_dim` floats) into `out` (`n * act_dim`), each
    /// a pure function of its state.
    ///
    /// # Panics
    /// If `obs` or `out` does not hold `n` rows.
    pub fn act(&self, obs: &[f32], n: usize, out: &mut [f32]) {
        assert_eq!(
            obs.len(),
            n * self.obs_dim,
            "obs must hold n * obs_dim floats"
        );
        assert_eq!(
            out.len(),
            n * self.act_dim,
            "out must hold n * act_dim floats"
        );
        if n == 0 {
            return;
        }
        let a = tch::no_grad(|| {
            let o = Tensor::from_slice(obs)
                .reshape([n as i64, self.obs_dim as i64])
                .to_device(self.device);
            self.actor
                .forward(&o)
                .to_device(Device::Cpu)
                .to_kind(Kind::Float)
                .contiguous()
        });
        a.copy_data(out, n * self.act_dim);
    }

    /// The actor.
    pub fn actor(&self) -> &MlpActor {
        &self.actor
    }
}

/// The agent as a rollout policy: one row per environment, `rngs` unused (the policy is
/// deterministic).
impl rci_rollout::Policy for BcAgent {
    fn name(&self) -> &str {
        "bc"
    }

    fn act(&mut self, obs: &[f32], rngs: &mut [ChaCha8Rng], actions: &mut [f32]) {
        BcAgent::act(self, obs, rngs.len(), actions)
    }
}
