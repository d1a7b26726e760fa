//! The actor-critic nets and the trained [`PpoPolicy`] (a `rci_rollout::Policy`).

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rci_envs::EnvKind;
use rci_nn::Matmul;
use rci_rollout::Policy;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

use crate::{PpoConfig, PpoError};

/// File names inside a saved policy directory.
pub const WEIGHTS_FILE: &str = "ppo.safetensors";
pub const META_FILE: &str = "ppo.json";

/// Separate tanh MLPs for the action mean and the value, plus a state-independent log-std.
#[derive(Debug)]
pub(crate) struct ActorCritic {
    pub(crate) vs: nn::VarStore,
    actor: Vec<nn::Linear>,
    critic: Vec<nn::Linear>,
    pub(crate) log_std: Tensor,
    pub(crate) obs_dim: usize,
    pub(crate) act_dim: usize,
    mm: Matmul,
}

fn mlp(p: nn::Path, input: i64, hidden: &[i64], output: i64) -> Vec<nn::Linear> {
    let mut dims = vec![input];
    dims.extend_from_slice(hidden);
    dims.push(output);
    dims.windows(2)
        .enumerate()
        .map(|(i, w)| nn::linear(&p / format!("l{i}"), w[0], w[1], Default::default()))
        .collect()
}

fn forward(layers: &[nn::Linear], x: &Tensor, mm: Matmul) -> Tensor {
    let mut h = x.shallow_clone();
    for (i, l) in layers.iter().enumerate() {
        h = match &l.bs {
            Some(b) => mm.linear(&h, &l.ws, b),
            None => h.apply(l),
        };
        if i + 1 < layers.len() {
            h = h.tanh();
        }
    }
    h
}

/// A `rows x cols` matrix with orthonormal rows or columns (whichever are fewer), times `gain`,
/// drawn from `rng` (modified Gram-Schmidt on Gaussian vectors), row-major.
pub(crate) fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let (m, n) = (rows.min(cols), rows.max(cols));
    let mut vs: Vec<Vec<f64>> = Vec::with_capacity(m);
    while vs.len() < m {
        let mut v: Vec<f64> = (0..n).map(|_| rng.sample(StandardNormal)).collect();
        for u in &vs {
            let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(u).for_each(|(a, b)| *a -= d * b);
        }
        let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        if norm > 1e-6 {
            v.iter_mut().for_each(|a| *a /= norm);
            vs.push(v);
        }
    }
    let mut w = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let x = if rows <= cols { vs[r][c] } else { vs[c][r] };
            w[r * cols + c] = (gain * x) as f32;
        }
    }
    w
}

impl ActorCritic {
    /// Nets with CleanRL's orthogonal init (gain sqrt 2 hidden, 0.01 policy head, 1 value
    /// head, zero biases) drawn from `init_seed`, not from libtorch's global RNG.
    pub(crate) fn new(
        obs_dim: usize,
        act_dim: usize,
        cfg: &PpoConfig,
        device: Device,
        init_seed: u64,
    ) -> Self {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let actor = mlp(
            &root / "actor",
            obs_dim as i64,
            &cfg.policy_hidden,
            act_dim as i64,
        );
        let critic = mlp(&root / "critic", obs_dim as i64, &cfg.value_hidden, 1);
        let log_std = root.var(
            "log_std",
            &[act_dim as i64],
            nn::Init::Const(cfg.log_std_init),
        );
        let mut rng = ChaCha8Rng::seed_from_u64(init_seed);
        tch::no_grad(|| {
            for (layers, head_gain) in [(&actor, 0.01), (&critic, 1.0)] {
                for (i, l) in layers.iter().enumerate() {
                    let size = l.ws.size();
                    let (rows, cols) = (size[0] as usize, size[1] as usize);
                    let gain = if i + 1 < layers.len() {
                        2f64.sqrt()
                    } else {
                        head_gain
                    };
                    let w = orthogonal(rows, cols, gain, &mut rng);
                    let mut ws = l.ws.shallow_clone();
                    ws.copy_(&Tensor::from_slice(&w).reshape([rows as i64, cols as i64]));
                    if let Some(b) = &l.bs {
                        let _ = b.shallow_clone().zero_();
                    }
                }
            }
        });
        Self {
            vs,
            actor,
            critic,
            log_std,
            obs_dim,
            act_dim,
            mm: cfg.matmul.resolve(device),
        }
    }

    pub(crate) fn device(&self) -> Device {
        self.vs.device()
    }

    /// Action means, `[B, act_dim]`.
    pub(crate) fn mean(&self, obs: &Tensor) -> Tensor {
        forward(&self.actor, obs, self.mm)
    }

    /// State values, `[B]`.
    pub(crate) fn value(&self, obs: &Tensor) -> Tensor {
        forward(&self.critic, obs, self.mm).squeeze_dim(-1)
    }

    /// Upload a flat `rows * obs_dim` observation buffer.
    pub(crate) fn obs_tensor(&self, obs: &[f32]) -> Tensor {
        let rows = (obs.len() / self.obs_dim) as i64;
        Tensor::from_slice(obs)
            .reshape([rows, self.obs_dim as i64])
            .to_device(self.device())
    }

    /// Action means of a flat observation buffer, without gradients, as a flat vector.
    pub(crate) fn mean_vec(&self, obs: &[f32]) -> Vec<f32> {
        tch::no_grad(|| to_vec(&self.mean(&self.obs_tensor(obs))))
    }

    /// Values of a flat observation buffer, without gradients.
    pub(crate) fn value_vec(&self, obs: &[f32]) -> Vec<f32> {
        if obs.is_empty() {
            return Vec::new();
        }
        tch::no_grad(|| to_vec(&self.value(&self.obs_tensor(obs))))
    }

    pub(crate) fn std_vec(&self) -> Vec<f32> {
        tch::no_grad(|| to_vec(&self.log_std.exp()))
    }
}

pub(crate) fn to_vec(t: &Tensor) -> Vec<f32> {
    let t = t
        .to_device(Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous()
        .view([-1]);
    Vec::<f32>::try_from(&t).expect("float tensor converts to Vec<f32>")
}

/// Sample `mean + std * eps` per row with row `i`'s noise from `rngs[i]`; writes the raw
/// (unclipped) sample to `raw` when given and the [-1, 1]-clipped action to `actions`.
pub(crate) fn sample_actions(
    mean: &[f32],
    std: &[f32],
    rngs: &mut [ChaCha8Rng],
    mut raw: Option<&mut [f32]>,
    actions: &mut [f32],
) {
    let a = std.len();
    for (i, rng) in rngs.iter_mut().enumerate() {
        for j in 0..a {
            let eps: f32 = rng.sample(StandardNormal);
            let x = mean[i * a + j] + std[j] * eps;
            if let Some(raw) = raw.as_deref_mut() {
                raw[i * a + j] = x;
            }
            actions[i * a + j] = x.clamp(-1.0, 1.0);
        }
    }
}

/// What `save` writes beside the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PpoMeta {
    pub algorithm: String,
    pub env: EnvKind,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub config: PpoConfig,
}

/// A trained PPO policy. Stochastic by default (samples N(mu, std) from the caller's per-slot
/// rngs, clipped to [-1, 1]); [`PpoPolicy::set_deterministic`] switches to the mean action.
#[derive(Debug)]
pub struct PpoPolicy {
    net: ActorCritic,
    std: Vec<f32>,
    meta: PpoMeta,
    deterministic: bool,
}

impl PpoPolicy {
    pub(crate) fn from_net(net: ActorCritic, env: EnvKind, config: PpoConfig) -> Self {
        let std = net.std_vec();
        let meta = PpoMeta {
            algorithm: "ppo".to_string(),
            env,
            obs_dim: net.obs_dim,
            act_dim: net.act_dim,
            config,
        };
        Self {
            net,
            std,
            meta,
            deterministic: false,
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.meta.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.meta.act_dim
    }

    pub fn meta(&self) -> &PpoMeta {
        &self.meta
    }

    pub fn config(&self) -> &PpoConfig {
        &self.meta.config
    }

    pub fn env(&self) -> EnvKind {
        self.meta.env
    }

    /// The action std (exp of the learned log-std).
    pub fn action_std(&self) -> &[f32] {
        &self.std
    }

    pub fn is_deterministic(&self) -> bool {
        self.deterministic
    }

    /// Mean actions (clipped to [-1, 1]) instead of samples.
    pub fn set_deterministic(&mut self, deterministic: bool) {
        self.deterministic = deterministic;
    }

    /// Builder-style [`PpoPolicy::set_deterministic`].
    pub fn deterministic(mut self, deterministic: bool) -> Self {
        self.deterministic = deterministic;
        self
    }

    /// Unclipped action means of a flat `rows * obs_dim` buffer.
    pub fn mean_actions(&self, obs: &[f32]) -> Vec<f32> {
        self.net.mean_vec(obs)
    }

    /// Value estimates of a flat `rows * obs_dim` buffer.
    pub fn values(&self, obs: &[f32]) -> Vec<f32> {
        self.net.value_vec(obs)
    }

    /// Write `dir/ppo.safetensors` (all weights, value net included) and `dir/ppo.json`.
    pub fn save(&self, dir: &Path) -> Result<(), PpoError> {
        std::fs::create_dir_all(dir)?;
        self.net.vs.save(dir.join(WEIGHTS_FILE))?;
        std::fs::write(
            dir.join(META_FILE),
            serde_json::to_string_pretty(&self.meta)?,
        )?;
        Ok(())
    }

    /// Load a policy saved by [`PpoPolicy::save`] onto [`rci_nn::default_device`].
    pub fn load(dir: &Path) -> Result<Self, PpoError> {
        Self::load_on(dir, rci_nn::default_device())
    }

    pub fn load_on(dir: &Path, device: Device) -> Result<Self, PpoError> {
        let meta: PpoMeta = serde_json::from_str(&std::fs::read_to_string(dir.join(META_FILE))?)?;
        if meta.algorithm != "ppo" {
            return Err(PpoError::Mismatch(format!(
                "{} holds a `{}` policy, not ppo",
                dir.display(),
                meta.algorithm
            )));
        }
        let mut net = ActorCritic::new(meta.obs_dim, meta.act_dim, &meta.config, device, 0);
        net.vs.load(dir.join(WEIGHTS_FILE))?;
        let mut p = Self::from_net(net, meta.env, meta.config.clone());
        p.meta = meta;
        Ok(p)
    }
}

impl Policy for PpoPolicy {
    fn name(&self) -> &str {
        "ppo"
    }

    fn act(&mut self, obs: &[f32], rngs: &mut [ChaCha8Rng], actions: &mut [f32]) {
        let rows = rngs.len();
        assert_eq!(
            obs.len(),
            rows * self.obs_dim(),
            "obs buffer has the wrong size"
        );
        assert_eq!(
            actions.len(),
            rows * self.act_dim(),
            "actions buffer has the wrong size"
        );
        if rows == 0 {
            return;
        }
        let mean = self.net.mean_vec(obs);
        if self.deterministic {
            for (a, m) in actions.iter_mut().zip(&mean) {
                *a = m.clamp(-1.0, 1.0);
            }
        } else {
            sample_actions(&mean, &self.std, rngs, None, actions);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orthogonal_init_is_orthonormal_and_seeded() {
        for (rows, cols) in [(8, 3), (3, 8), (5, 5)] {
            let w = orthogonal(rows, cols, 1.0, &mut ChaCha8Rng::seed_from_u64(1));
            assert_eq!(
                w,
                orthogonal(rows, cols, 1.0, &mut ChaCha8Rng::seed_from_u64(1))
            );
            // The smaller side's vectors are orthonormal.
            let (m, n) = (rows.min(cols), rows.max(cols));
            let at = |v: usize, k: usize| {
                if rows <= cols {
                    w[v * cols + k]
                } else {
                    w[k * cols + v]
                }
            };
            for a in 0..m {
                for b in 0..m {
                    let d: f32 = (0..n).map(|k| at(a, k) * at(b, k)).sum();
                    let want = if a == b { 1.0 } else { 0.0 };
                    assert!((d - want).abs() < 1e-5, "{rows}x{cols}: <{a},{b}> = {d}");
                }
            }
        }
    }
}
