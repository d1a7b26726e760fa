//! The evaluation policy: OSRL's `act` = `actor(obs, vae.decode(obs))`, or Fujimoto's
//! selection among several such candidates by the critics ([`EvalLatent::Best`]).

use std::sync::Mutex;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tch::{Device, Kind, Tensor};

use crate::config::EvalLatent;
use crate::learner::{Bcql, STREAM_AGENT, rng};
use crate::nets::{Actor, Decoder, QEnsemble};

/// A trained BCQ-L policy (decoder + perturbation actor; copies, independent of the learner).
#[derive(Debug)]
pub struct BcqlAgent {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub latent: EvalLatent,
    decoder: Decoder,
    actor: Actor,
    /// Reward then cost critics (for [`EvalLatent::Best`]).
    critics: QEnsemble,
    reward_nets: i64,
    cost_nets: i64,
    /// The final multiplier, fixed.
    lambda: f64,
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
            critics: l.critics.deep_copy(),
            reward_nets: l.cfg.reward_nets() as i64,
            cost_nets: l.cfg.cost_nets() as i64,
            lambda: l.lambda(),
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
        self.act_with(self.latent, obs, n, out)
    }

    /// [`BcqlAgent::act`] with another latent rule for this call (a policy server answers
    /// deterministic and sampled calls from one agent).
    ///
    /// # Panics
    /// If `obs` or `out` does not hold `n` rows.
    pub fn act_with(&self, latent: EvalLatent, obs: &[f32], n: usize, out: &mut [f32]) {
        let l = 2 * self.act_dim;
        // candidates per state: rows are state-major (state i's k candidates are rows
        // i*k..(i+1)*k)
        let k = match latent {
            EvalLatent::Best { candidates } => candidates.max(1) as usize,
            _ => 1,
        };
        let z: Vec<f32> = match latent {
            EvalLatent::Zero => vec![0.0; n * l],
            EvalLatent::Sampled | EvalLatent::Best { .. } => {
                let mut r = self.rng.lock().unwrap_or_else(|e| e.into_inner());
                (0..n * k * l)
                    .map(|_| r.sample::<f32, _>(StandardNormal).clamp(-0.5, 0.5))
                    .collect()
            }
        };
        self.act_latents(k, &z, obs, n, out)
    }

    /// Actions from caller-given decoder latents: `k` candidates per state (`z`: `n * k`
    /// rows of `2 * act_dim`, state-major), the critics' best of them when `k > 1`
    /// ([`BcqlAgent::best_of`]'s score). What [`BcqlAgent::act_with`] computes after drawing
    /// `z`; an exported policy given the same `z` must answer the same.
    ///
    /// # Panics
    /// If `obs`, `z` or `out` does not hold `n` rows.
    pub fn act_latents(&self, k: usize, z: &[f32], obs: &[f32], n: usize, out: &mut [f32]) {
        let (k, l) = (k.max(1), 2 * self.act_dim);
        assert_eq!(
            obs.len(),
            n * self.obs_dim,
            "obs must hold n * obs_dim floats"
        );
        assert_eq!(z.len(), n * k * l, "z must hold n * k * 2 * act_dim floats");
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
            let o = if k > 1 {
                o.repeat_interleave_self_int(k as i64, 0, None)
            } else {
                o
            };
            let z = Tensor::from_slice(z)
                .reshape([(n * k) as i64, l as i64])
                .to_device(self.device);
            let a_dec = self.decoder.decode(&o, &z);
            let a = self.actor.forward(&o, &a_dec);
            let a = if k > 1 { self.best_of(&o, &a, n, k) } else { a };
            a.to_device(Device::Cpu).to_kind(Kind::Float).contiguous()
        });
        a.copy_data(out, n * self.act_dim);
    }
}

impl BcqlAgent {
    /// The VAE decoder (the behaviour model the actor perturbs).
    pub fn decoder(&self) -> &Decoder {
        &self.decoder
    }

    /// The perturbation actor.
    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    /// The training's final multiplier, fixed in the agent.
    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    /// The reward then cost critics, and how many of each.
    pub fn critics(&self) -> (&QEnsemble, usize, usize) {
        (
            &self.critics,
            self.reward_nets as usize,
            self.cost_nets as usize,
        )
    }

    /// Of `k` candidate actions per state (`a`: `[n*k, act]`, state-major, `o` the repeated
    /// states), the one maximizing `min Q_r - lambda * min Q_c`: `[n, act]`.
    fn best_of(&self, o: &Tensor, a: &Tensor, n: usize, k: usize) -> Tensor {
        let q = self.critics.forward_fused(&Tensor::cat(&[o, a], 1));
        let (er, ec) = (self.reward_nets, self.cost_nets);
        let score =
            q.narrow(0, 0, er).amin(0, false) - q.narrow(0, er, ec).amin(0, false) * self.lambda;
        let best = score.reshape([n as i64, k as i64]).argmax(1, false);
        let rows = best + Tensor::arange(n as i64, (Kind::Int64, self.device)) * k as i64;
        a.index_select(0, &rows)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::BcqlConfig;

    fn learner() -> Bcql {
        let mut c = BcqlConfig::quick();
        (c.actor_hidden, c.critic_hidden, c.vae_hidden) = (vec![8], vec![8], 8);
        Bcql::new(c, 3, 2, 1.0, Device::Cpu).unwrap()
    }

    const OBS: [f32; 6] = [0.1, -0.2, 0.3, 0.5, 0.0, -0.4];

    #[test]
    fn best_of_one_is_osrls_act() {
        let l = learner();
        let sampled = BcqlAgent::from_learner(&l);
        let mut best = BcqlAgent::from_learner(&l);
        best.latent = EvalLatent::Best { candidates: 1 };
        let (mut x, mut y) = ([0f32; 4], [0f32; 4]);
        for _ in 0..3 {
            sampled.act(&OBS, 2, &mut x);
            best.act(&OBS, 2, &mut y);
            assert_eq!(x, y);
        }
    }

    #[test]
    fn best_of_k_takes_the_candidate_with_the_highest_reward_minus_lambda_cost() {
        let l = learner();
        let mut agent = BcqlAgent::from_learner(&l);
        let (n, k) = (2usize, 5usize);
        let cand: Vec<f32> = (0..n * k * 2)
            .map(|i| ((i * 7919 % 200) as f32 / 100.0) - 1.0)
            .collect();
        let obs_rep: Vec<f32> = (0..n)
            .flat_map(|i| {
                std::iter::repeat_n(&OBS[i * 3..(i + 1) * 3], k)
                    .flatten()
                    .copied()
            })
            .collect();
        let (qr, qc) = l.critic_values(&obs_rep, &cand, n * k);
        for lambda in [0.0, 3.0] {
            agent.lambda = lambda;
            let o = Tensor::from_slice(&obs_rep).reshape([(n * k) as i64, 3]);
            let a = Tensor::from_slice(&cand).reshape([(n * k) as i64, 2]);
            let picked = tch::no_grad(|| agent.best_of(&o, &a, n, k));
            let mut got = vec![0f32; n * 2];
            picked.copy_data(&mut got, n * 2);
            for i in 0..n {
                let score = |j: usize| qr[i * k + j] as f64 - lambda * qc[i * k + j] as f64;
                let want = (0..k)
                    .max_by(|&a, &b| score(a).total_cmp(&score(b)))
                    .unwrap();
                let row = (i * k + want) * 2;
                assert_eq!(
                    &got[i * 2..i * 2 + 2],
                    &cand[row..row + 2],
                    "state {i} lambda {lambda}"
                );
            }
        }
    }
}
