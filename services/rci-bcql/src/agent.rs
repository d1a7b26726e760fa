//! The evaluation policy: OSRL's `act` = `actor(obs, vae.decode(obs))`.

use std::sync::Mutex;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tch::{Device, Kind, Tensor};

use crate::config::EvalLatent;
use crate::learner::{Bcql, STREAM_AGENT, rng};
use crate::nets::{Actor, Decoder};

/// A trained BCQ-L policy (decoder + perturbation actor; copies, independent of the learner).
#[derive(Debug)]
pub struct BcqlAgent {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub latent: EvalLatent,
    decoder: Decoder,
    actor: Actor,
    device: Device,
    rng: Mutex<ChaCha8Rng>,
}

impl BcqlAgent {
    pub fn from_learner(l: &Bcql) -> Self {
        Self {
            obs_dim: l.obs_dim,
            act_dim: l.act_dim,
            latent: l.cfg.eval_latent,
            decoder: l.vae.decoder_detached().deep_copy(),
            actor: l.actor.deep_copy(),
            device: l.device,
            rng: Mutex::new(rng(l.cfg.seed, STREAM_AGENT)),
        }
    }

    /// Actions for `n` states (`obs`: `n * obs_dim` floats) into `out` (`n * act_dim`): one
    /// decoded action per state, perturbed by the actor, no argmax over Q (OSRL's `act`). With
    /// [`EvalLatent::Sampled`] the latent is drawn from the agent's seeded RNG (OSRL draws it
    /// from torch's), so the same agent answers the same sequence of calls identically; with
    /// [`EvalLatent::Zero`] each state's action is a pure function of the state.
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
        let l = 2 * self.act_dim;
        let z: Vec<f32> = match self.latent {
            EvalLatent::Zero => vec![0.0; n * l],
            EvalLatent::Sampled => {
                let mut r = self.rng.lock().unwrap_or_else(|e| e.into_inner());
                (0..n * l)
                    .map(|_| r.sample::<f32, _>(StandardNormal).clamp(-0.5, 0.5))
                    .collect()
            }
        };
        let a = tch::no_grad(|| {
            let o = Tensor::from_slice(obs)
                .reshape([n as i64, self.obs_dim as i64])
                .to_device(self.device);
            let z = Tensor::from_slice(&z)
                .reshape([n as i64, l as i64])
                .to_device(self.device);
            let a_dec = self.decoder.decode(&o, &z);
            self.actor
                .forward(&o, &a_dec)
                .to_device(Device::Cpu)
                .to_kind(Kind::Float)
                .contiguous()
        });
        a.copy_data(out, n * self.act_dim);
    }
}

/// The agent as a rollout policy, so the evaluator (or any rollout) drives it; one row per
/// environment, `rngs` unused (the agent draws its latents from its own seeded stream).
impl rci_rollout::Policy for BcqlAgent {
    fn name(&self) -> &str {
        "bcql"
    }

    fn act(&mut self, obs: &[f32], rngs: &mut [ChaCha8Rng], actions: &mut [f32]) {
        BcqlAgent::act(self, obs, rngs.len(), actions)
    }
}
