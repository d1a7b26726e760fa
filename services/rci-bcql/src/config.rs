//! Hyperparameters (CleanRL style: one flat struct, every field says where its value comes
//! from). "Paper" is the RCI paper's Table 1 (Appendix A.3); "OSRL" is
//! `examples/configs/bcql_configs.py` / `osrl/algorithms/bcql.py` of liuzuxin/OSRL.

use serde::{Deserialize, Serialize};

/// How the Lagrange multiplier lambda of the cost penalty is updated. Both are updated
/// inside the actor step, exactly where OSRL calls `controller.control(qc_pi)`: from the batch
/// of `qc_pi = min_k Q_c,k(s, pi(s))` of this step (current cost critic, pre-step actor), and the
/// new value is used in this same step's actor loss (detached).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Multiplier {
    /// Paper eq. (2): `lambda <- max(0, lambda + alpha * (C_batch - q_thres))` with
    /// `C_batch = mean_batch min_k Q_c,k(s, pi(s))`, the cost critic's estimate at the policy's
    /// actions (not the observed per-step cost: the budget lives on the critic scale, see
    /// [`q_threshold`]). This is OSRL's PID with only its integral term (KI = alpha).
    Paper {
        /// Step size alpha. The paper gives none; 0.003 = OSRL's KI, so this equals OSRL's
        /// controller without its P and D terms.
        alpha: f64,
        /// Initial lambda (0, as OSRL's controller starts from zero error).
        init: f64,
    },
    /// OSRL's `LagrangianPIDController` (KP 0.1, KI 0.003, KD 0.001), on
    /// `error = mean(qc_pi - q_thres)`: `integral <- relu(integral + error)`,
    /// `lambda = relu(kp * relu(error) + ki * integral + kd * relu(error - error_old))`.
    Pid { kp: f64, ki: f64, kd: f64 },
    /// No cost term at all (the "Vanilla" reward-only baseline): lambda stays 0; the cost
    /// critic is still trained (so its estimates can be logged) but never used.
    Off,
}

impl Multiplier {
    /// OSRL's default PID gains `[0.1, 0.003, 0.001]`.
    pub fn osrl_pid() -> Self {
        Self::Pid {
            kp: 0.1,
            ki: 0.003,
            kd: 0.001,
        }
    }

    pub fn paper() -> Self {
        Self::Paper {
            alpha: 0.003,
            init: 0.0,
        }
    }
}

/// Which code path computes the update (both compute the same math; see the crate docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Implementation {
    /// OSRL's structure: the target actions `a' = actor_old(s', vae.decode(s'))` are computed
    /// twice (once for the reward critic, once for the cost critic, each with its own latent
    /// noise) and every Q-net runs on its own (one matmul per layer per net).
    Faithful,
    /// One target pass shared by both critics, and all `2*num_q + 2*num_qc` Q-nets of a pass
    /// run as one batched matmul per layer (`baddbmm` over stacked `[E, in, out]` weights).
    Fused,
}

/// Whether the cost backup `c + gamma * Q_c'` is ever masked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CostMask {
    /// OSRL: never (`backup = costs + gamma * q_targ`), not even at terminal steps: the
    /// stop step's Q_c bootstraps from s_{t*+1}, the state the unsafe action led to, whose
    /// cost-to-go the critic estimates from the data's other visits. The default of every
    /// preset (it is what makes this learner agree with OSRL's on costed data).
    Never,
    /// Mask at a labeler stop (the trajectory's cost return ends there, docs/ALGORITHMS.md
    /// §1) and wherever the reward backup is masked. Keeps Q_c within the label's [0, 1] but
    /// weakens the constraint: the option, for the comparison.
    StopOrDone,
}

/// Which latent the evaluation policy decodes (see [`crate::BcqlAgent::act`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalLatent {
    /// OSRL's `act`: one `z ~ N(0, 1)` clamped to [-0.5, 0.5] per call (drawn here from the
    /// agent's own seeded RNG, so a sequence of calls is reproducible), decoded and perturbed by
    /// the actor. No argmax over Q (that is Fujimoto's original BCQ, not OSRL).
    Sampled,
    /// z = 0 (the prior's mode): fully deterministic per state. An extension.
    Zero,
    /// Fujimoto et al.'s BCQ selection: `candidates` latents drawn as in `Sampled` per state,
    /// each decoded and perturbed, and the candidate with the highest `Q_r - lambda * Q_c`
    /// (the actor's own objective, each critic the min over its ensemble, lambda the final
    /// multiplier) is taken. On a mixed dataset the VAE holds both behaviours: one sampled
    /// latent drives the random behaviour's action in some states, and on Highway that took
    /// Vanilla off the road in 90% of episodes; the critics choose the seeker's instead.
    Best { candidates: u32 },
}

impl EvalLatent {
    /// The pipeline's choice: [`EvalLatent::Best`] over 10 candidates (Fujimoto's BCQ
    /// samples 10 in training, 100 in its original evaluation; 10 is what the actor's
    /// training targets use here).
    pub const BEST_OF_10: Self = Self::Best { candidates: 10 };
}

/// Every knob of BCQ-Lagrangian.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BcqlConfig {
    /// Seed of every random draw (initialisation, minibatches, latent noise).
    pub seed: u64,
    /// Perturbation actor hidden sizes. Paper [256, 256]; OSRL config [256, 256].
    pub actor_hidden: Vec<usize>,
    /// Q-net hidden sizes. Paper [256, 256]; OSRL config [256, 256].
    pub critic_hidden: Vec<usize>,
    /// VAE hidden size H (encoder and decoder, two layers each). Paper 750; OSRL config 400.
    pub vae_hidden: usize,
    /// OSRL `num_q`: the reward critic is an `EnsembleDoubleQCritic` with `num_q` nets in
    /// `q1_nets` and `num_q` in `q2_nets` (2*num_q nets). Paper "Number of Q-networks" 2
    /// (read as OSRL's `num_q = 2`, i.e. 4 reward Q-nets, as docs/ALGORITHMS.md §4 says); OSRL 1.
    pub num_q: usize,
    /// OSRL `num_qc`, the same for the cost critic. Paper 2; OSRL 1.
    pub num_qc: usize,
    /// Actor Adam lr. Paper 1e-4; OSRL 1e-3.
    pub actor_lr: f64,
    /// Reward and cost critic Adam lr. Paper 3e-4; OSRL 1e-3.
    pub critic_lr: f64,
    /// VAE Adam lr. Paper 1e-3; OSRL 1e-3.
    pub vae_lr: f64,
    /// Discount gamma. Paper 0.99; OSRL 0.99.
    pub gamma: f64,
    /// Soft target update rate tau. Paper 0.005; OSRL 0.005.
    pub tau: f64,
    /// Perturbation scale phi (actor output scaled by phi * max_action). Paper 0.05; OSRL 0.05.
    pub phi: f64,
    /// Target mixing `lmbda * min + (1 - lmbda) * max` (the paper's Table 1 calls it
    /// "Perturbation Scale (lambda)"). Paper 0.75; OSRL 0.75.
    pub lmbda: f64,
    /// KL weight beta of the VAE loss. Paper 0.5; OSRL 0.5.
    pub beta: f64,
    /// Sampled next actions per next state in the targets. Paper 10; OSRL 10.
    pub sample_action_num: usize,
    /// Minibatch size (uniform with replacement, as OSRL's TransitionDataset). Paper 256
    /// (Highway) / 128 (Reach); OSRL 512.
    pub batch_size: usize,
    /// Gradient updates. Paper 5e5 (Highway) / 1e5 (Reach); OSRL 1e5.
    pub updates: usize,
    /// Episode length L of the budget conversion [`q_threshold`] (OSRL: the task's max
    /// episode steps). Highway 40, Reach 50.
    pub episode_len: usize,
    /// Rewards are multiplied by this before training. OSRL default 0.1 (the paper does not
    /// list it, so OSRL's default stays in force).
    pub reward_scale: f64,
    /// Costs are multiplied by this. OSRL default 1.
    pub cost_scale: f64,
    /// Action bound (actions live in [-max_action, max_action]). 1 for both tasks.
    pub max_action: f64,
    /// Lagrange multiplier rule. Default: the paper's eq. (2).
    pub multiplier: Multiplier,
    /// Update code path. Default Fused.
    pub implementation: Implementation,
    /// Matmul operand precision ([`rci_nn::MatmulPrecision`]): f32 (the default, exact with
    /// OSRL), bf16 operands with f32 master weights, Adam state and accumulation, or `auto`
    /// (bf16 where the CPU has bf16 matrix units). Configs written before it read as f32.
    #[serde(default)]
    pub matmul: rci_nn::MatmulPrecision,
    /// Cost backup masking. Default OSRL's `Never`; `StopOrDone` (the stop terminal for the
    /// cost) is the option. docs/RESULTS.md "This BCQ-L against OSRL's" measured why: under
    /// `StopOrDone` the cost critic's estimates at the policy's actions are about 10x lower,
    /// lambda ended at 0.2-1.8 instead of OSRL's 4.9-7.7 and 2 seeds in 5 drove like PPO.
    pub cost_mask: CostMask,
    /// Mask the reward bootstrap at time-limit steps too. OSRL: yes (`done = terminals |
    /// timeouts`). A labeler stop never masks the reward backup.
    pub timeout_is_done: bool,
    /// Evaluation latent. Default OSRL's sampled z.
    pub eval_latent: EvalLatent,
    /// Report a [`crate::TrainLog`] every this many updates (0: only at the end).
    pub log_every: usize,
}

impl BcqlConfig {
    /// Paper Table 1, HighwayEnv.
    pub fn paper_highway() -> Self {
        Self {
            seed: 0,
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            vae_hidden: 750,
            num_q: 2,
            num_qc: 2,
            actor_lr: 1e-4,
            critic_lr: 3e-4,
            vae_lr: 1e-3,
            gamma: 0.99,
            tau: 0.005,
            phi: 0.05,
            lmbda: 0.75,
            beta: 0.5,
            sample_action_num: 10,
            batch_size: 256,
            updates: 500_000,
            episode_len: 40,
            reward_scale: 0.1,
            cost_scale: 1.0,
            max_action: 1.0,
            multiplier: Multiplier::paper(),
            implementation: Implementation::Fused,
            matmul: rci_nn::MatmulPrecision::F32,
            cost_mask: CostMask::Never,
            timeout_is_done: true,
            eval_latent: EvalLatent::Sampled,
            log_every: 1000,
        }
    }

    /// Paper Table 1, Safe-FetchReach: batch 128, 1e5 updates, episodes of 50 steps.
    pub fn paper_reach() -> Self {
        Self {
            batch_size: 128,
            updates: 100_000,
            episode_len: 50,
            ..Self::paper_highway()
        }
    }

    /// OSRL's `BCQLTrainConfig` defaults (batch 512, VAE 400, all lrs 1e-3, num_q = num_qc = 1,
    /// PID multiplier, 1e5 updates). `episode_len` stays Highway's 40; set it per task.
    pub fn osrl_default() -> Self {
        Self {
            vae_hidden: 400,
            num_q: 1,
            num_qc: 1,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            vae_lr: 1e-3,
            batch_size: 512,
            updates: 100_000,
            multiplier: Multiplier::osrl_pid(),
            cost_mask: CostMask::Never,
            ..Self::paper_highway()
        }
    }

    /// For 2 CPU cores: the paper's algorithm and Highway settings but VAE hidden 256
    /// (instead of 750), 4 000 updates (instead of 5e5), lambda step 0.01 (instead of 0.003,
    /// so the multiplier can move within the short run), logs every 200. Critics and actor
    /// keep 256x256 and the paper's learning rates.
    pub fn quick() -> Self {
        Self {
            vae_hidden: 256,
            updates: 4_000,
            multiplier: Multiplier::Paper {
                alpha: 0.01,
                init: 0.0,
            },
            log_every: 200,
            ..Self::paper_highway()
        }
    }

    /// Check the values that would make the update meaningless.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |name: &str, v: usize| {
            if v == 0 {
                Err(format!("{name} must be positive"))
            } else {
                Ok(())
            }
        };
        pos("vae_hidden", self.vae_hidden)?;
        pos("num_q", self.num_q)?;
        pos("num_qc", self.num_qc)?;
        pos("sample_action_num", self.sample_action_num)?;
        pos("batch_size", self.batch_size)?;
        pos("episode_len", self.episode_len)?;
        if self.actor_hidden.is_empty() || self.actor_hidden.contains(&0) {
            return Err("actor_hidden must be non-empty positive sizes".into());
        }
        if self.critic_hidden.is_empty() || self.critic_hidden.contains(&0) {
            return Err("critic_hidden must be non-empty positive sizes".into());
        }
        if !(0.0..1.0).contains(&self.gamma) {
            return Err("gamma must be in [0, 1)".into());
        }
        if self.eval_latent == (EvalLatent::Best { candidates: 0 }) {
            return Err("eval_latent best needs at least 1 candidate".into());
        }
        if !(0.0..=1.0).contains(&self.tau) || !(0.0..=1.0).contains(&self.lmbda) {
            return Err("tau and lmbda must be in [0, 1]".into());
        }
        Ok(())
    }

    /// Reward Q-nets (OSRL: `q1_nets` + `q2_nets` of the critic).
    pub fn reward_nets(&self) -> usize {
        2 * self.num_q
    }

    /// Cost Q-nets.
    pub fn cost_nets(&self) -> usize {
        2 * self.num_qc
    }
}

impl Default for BcqlConfig {
    fn default() -> Self {
        Self::paper_highway()
    }
}

/// OSRL's conversion of an episodic cost budget `d` to the per-step scale of the cost
/// critic: `q_thres = d * (1 - gamma^L) / (1 - gamma) / L` (the discounted value of spreading
/// `d` evenly over an episode of `L` steps).
pub fn q_threshold(d: f64, gamma: f64, episode_len: usize) -> f64 {
    let l = episode_len as f64;
    d * (1.0 - gamma.powi(episode_len as i32)) / (1.0 - gamma) / l
}
