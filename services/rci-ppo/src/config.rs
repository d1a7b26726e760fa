//! PPO hyper-parameters: the paper's Table 2 presets and a quick preset for CPU runs.

use rci_envs::EnvKind;
use serde::{Deserialize, Serialize};

use crate::PpoError;

/// Hyper-parameters of one PPO training run (CleanRL `ppo_continuous_action` / SB3 `PPO`).
///
/// Fixed design choices that are not fields: tanh activations, a state-independent log-std
/// parameter, actions sampled from N(mu, std) and clipped to [-1, 1] only when sent to the env
/// (the unclipped sample is stored for the log-prob), one Adam optimizer over both nets,
/// constant learning rate, reward only (the env's unsafe flags are ignored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PpoConfig {
    /// Hidden layer widths of the policy (mean) net. Table 2: [256, 256].
    pub policy_hidden: Vec<i64>,
    /// Hidden layer widths of the value net. Table 2: [256, 256].
    pub value_hidden: Vec<i64>,
    /// Adam learning rate (constant). Table 2: 5e-4 (Highway), 3e-4 (Reach).
    pub learning_rate: f64,
    /// Discount factor. Table 2: 0.80 (Highway), 0.98 (Reach).
    pub gamma: f64,
    /// GAE lambda. Table 2: 0.95.
    pub gae_lambda: f64,
    /// PPO ratio clip range. Table 2: 0.2.
    pub clip_range: f64,
    /// Entropy bonus coefficient. Table 2: 0.
    pub ent_coef: f64,
    /// Value loss coefficient (the value loss is the plain MSE, as in SB3). Table 2: 0.5.
    pub vf_coef: f64,
    /// Transitions per rollout summed over all envs (SB3's `n_steps` with one env), so each
    /// env runs `n_steps / num_envs` steps per rollout. Table 2: 1024.
    pub n_steps: usize,
    /// Minibatch size of the update. Table 2: 256.
    pub batch_size: usize,
    /// Passes over each rollout. Table 2: 10.
    pub n_epochs: usize,
    /// Total env steps of the run (rounded up to whole rollouts). Table 2: 5e5 (Highway),
    /// 3e5 (Reach).
    pub total_timesteps: usize,
    /// Vectorized envs stepped in lockstep. Not in Table 2; default 8.
    pub num_envs: usize,
    /// Run seed: weight init, env reset seeds, action sampling and minibatch order all derive
    /// from it. Not in Table 2; default 0.
    pub seed: u64,
    /// Global gradient-norm clip. Not in Table 2; SB3/CleanRL default 0.5.
    pub max_grad_norm: f64,
    /// Initial value of the log-std parameter. Not in Table 2; SB3 default 0.0 (Reach);
    /// Highway -1.5. Highway's steering is so sensitive (full lock turns the car through a
    /// circle in one 1 s step) that std-1 exploration spins the ego off the road in most
    /// episodes; from 0.0 a 500k-step PPO never learned to keep a lane (measured: return
    /// 18 of about 40, off the road in many episodes), from -1.5 it drives. The std is
    /// still learned.
    pub log_std_init: f64,
    /// Normalize advantages per minibatch. Not in Table 2; SB3/CleanRL default true.
    pub normalize_advantage: bool,
    /// Value clip range around the rollout's values; `None` disables value clipping. Not in
    /// Table 2; SB3 default `None`.
    pub clip_range_vf: Option<f64>,
    /// Adam epsilon. Not in Table 2; SB3/CleanRL use 1e-5.
    pub adam_eps: f64,
    /// Matmul operands of both nets ([`rci_nn::MatmulPrecision`]; f32 master weights and Adam
    /// state either way). Not in Table 2. Default f32; configs written before it read as f32.
    #[serde(default)]
    pub matmul: rci_nn::MatmulPrecision,
}

impl PpoConfig {
    /// Table 2, Highway: lr 5e-4, gamma 0.80, 5e5 steps.
    pub fn paper_highway() -> Self {
        Self {
            policy_hidden: vec![256, 256],
            value_hidden: vec![256, 256],
            learning_rate: 5e-4,
            gamma: 0.80,
            gae_lambda: 0.95,
            clip_range: 0.2,
            ent_coef: 0.0,
            vf_coef: 0.5,
            n_steps: 1024,
            batch_size: 256,
            n_epochs: 10,
            total_timesteps: 500_000,
            num_envs: 8,
            seed: 0,
            max_grad_norm: 0.5,
            log_std_init: -1.5,
            normalize_advantage: true,
            clip_range_vf: None,
            adam_eps: 1e-5,
            matmul: rci_nn::MatmulPrecision::F32,
        }
    }

    /// Table 2, Reach: lr 3e-4, gamma 0.98, 3e5 steps (everything else as Highway, but
    /// SB3's initial log-std 0).
    pub fn paper_reach() -> Self {
        Self {
            learning_rate: 3e-4,
            gamma: 0.98,
            total_timesteps: 300_000,
            log_std_init: 0.0,
            ..Self::paper_highway()
        }
    }

    /// Table 2 preset of `env`.
    pub fn paper(env: EnvKind) -> Self {
        match env {
            EnvKind::Highway => Self::paper_highway(),
            EnvKind::Reach => Self::paper_reach(),
        }
    }

    /// The paper preset of `env` with a short budget (Highway 30k, Reach 50k steps), same nets
    /// and update rule: a few minutes on 2 CPU cores. Measured on 2 heavily shared cores,
    /// training ran at 130-550 env steps/s (each 1024-step update's 40 minibatch steps take
    /// 1-7 s; the rollout itself is well under 1 s), i.e. about 1-4 min per preset; an idle
    /// machine is faster. For smoke runs and CI, not for the paper's datasets.
    pub fn quick(env: EnvKind) -> Self {
        let total_timesteps = match env {
            EnvKind::Highway => 30_000,
            EnvKind::Reach => 50_000,
        };
        Self {
            total_timesteps,
            ..Self::paper(env)
        }
    }

    /// Builder-style seed override.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Env steps each env runs per rollout.
    pub fn steps_per_env(&self) -> usize {
        self.n_steps / self.num_envs.max(1)
    }

    /// Rollouts the run performs (`total_timesteps` rounded up to whole rollouts, at least 1).
    pub fn num_updates(&self) -> usize {
        self.total_timesteps.div_ceil(self.n_steps.max(1)).max(1)
    }

    /// Reject configurations the trainer cannot run.
    pub fn validate(&self) -> Result<(), PpoError> {
        let bad = |m: &str| Err(PpoError::InvalidConfig(m.to_string()));
        if self.num_envs == 0 {
            return bad("num_envs must be positive");
        }
        if self.n_steps == 0 || !self.n_steps.is_multiple_of(self.num_envs) {
            return bad("n_steps must be a positive multiple of num_envs");
        }
        if self.batch_size == 0 || self.n_epochs == 0 {
            return bad("batch_size and n_epochs must be positive");
        }
        if self
            .policy_hidden
            .iter()
            .chain(&self.value_hidden)
            .any(|&h| h <= 0)
        {
            return bad("hidden widths must be positive");
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.gae_lambda) {
            return bad("gamma and gae_lambda must lie in [0, 1]");
        }
        if self.learning_rate.is_nan()
            || self.learning_rate <= 0.0
            || self.clip_range.is_nan()
            || self.clip_range <= 0.0
        {
            return bad("learning_rate and clip_range must be positive");
        }
        Ok(())
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self::paper_highway()
    }
}
