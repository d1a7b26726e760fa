//! BCQ-Lagrangian (BCQ-L), the constrained offline learner of the RCI paper, with the
//! semantics of OSRL's `osrl/algorithms/bcql.py` (liuzuxin/OSRL), on libtorch via tch.
//!
//! # What one update does (OSRL's `BCQLTrainer.train_one_step`)
//! 1. **VAE**: `recon, mean, std = vae(s, a)`, loss `MSE(recon, a) + beta * KL` with OSRL's
//!    `KL = -0.5 * mean(1 + log(std^2) - mean^2 - std^2)` (log_std clamped to [-4, 15]).
//! 2. **Reward critic**: `s'` repeated `N = 10` times (`repeat_interleave`), `a' =
//!    actor_old(s', vae.decode(s'))` with the just-updated VAE; each target Q-net group takes
//!    its min (`q1` over OSRL's `q1_nets`, `q2` over `q2_nets`), `q = lmbda * min(q1, q2) +
//!    (1 - lmbda) * max(q1, q2)`, max over the N samples; `backup = r + gamma * (1 - done) * q`
//!    with `done = terminated || truncated` (OSRL: `terminals | timeouts`). A labeler stop is
//!    *not* done for the reward: the stop truncated the episode, its `next_observations` row is
//!    the real successor state, so bootstrapping from it is well defined. Loss: the sum over
//!    every reward Q-net of `mean((Q - backup)^2)`.
//! 3. **Cost critic**: the same with `backup = c + gamma * (1 - cost_done) * q_c`, where
//!    `cost_done` is never set, as in OSRL ([`CostMask::Never`], the default), or, as an
//!    option, at a labeler stop or `done` ([`CostMask::StopOrDone`]: the stop terminal for
//!    the cost, which weakens the constraint about tenfold on Highway; docs/RESULTS.md).
//! 4. **Actor** (critics and VAE frozen): `pi = actor(s, vae.decode(s))`, `q_pi = min` over all
//!    reward nets, `qc_pi = min` over all cost nets; the multiplier is updated *here* from
//!    `qc_pi` (OSRL calls `controller.control(qc_pi)` inside `actor_loss`) and the new value is
//!    used, detached: `loss = -mean(q_pi) + mean((qc_pi - q_thres) * lambda)`.
//! 5. **Soft updates** of the critic, cost critic and actor targets with tau (no VAE target).
//!
//! # Critic layout
//! OSRL's `EnsembleDoubleQCritic(num_q)` holds `num_q` nets in `q1_nets` and `num_q` in
//! `q2_nets`, so `num_q = 2` (the paper's "Number of Q-networks 2") means 4 reward Q-nets and
//! likewise 4 cost Q-nets. Here all of them live in one [`nets::QEnsemble`] with stacked weights
//! `[E, in, out]` (reward rows first). The checkpoint splits them back into OSRL's names.
//!
//! # Two implementations ([`Implementation`])
//! * `Faithful` computes the target actions twice (reward pass and cost pass, each with its own
//!   decoder latents, as OSRL) and runs every Q-net on its own; reward and cost critic losses
//!   get separate backward passes.
//! * `Fused` (default) shares one target pass between both critics and runs all Q-nets of a
//!   pass as one `baddbmm` per layer; one backward for both critic losses. With the same
//!   latents (see [`Noise`]) both compute the same numbers (a test checks ~1e-5).
//!
//! # Stacked runs ([`StackedBcql`])
//! K runs (seeds, budgets, multipliers, cost columns) as one model with stacked weights, the
//! Fused update on all of them at once, each run's RNG, lambda and Adam state its own; the
//! runs come back as K [`Bcql`]s equal to the same runs trained alone (see [`stacked`]).
//!
//! # Randomness and checkpoints
//! All randomness (initialisation, minibatch indices, VAE and decoder latents, the agent's
//! latents) comes from ChaCha8 streams of `cfg.seed`, drawn on the host, so the exact RNG
//! position is part of a checkpoint. Optimizers are the workspace's own [`rci_nn::adam::Adam`] (tch's
//! `nn::Optimizer` does not expose its moments), so checkpoints restore Adam's moments and
//! step counts and resuming is bit-exact on CPU with fixed threads.
//!
//! # Export
//! [`export`] writes a trained agent's policy (decoder, actor, critics, and the latent rule)
//! as one safetensors file that plain PyTorch loads into `examples/python/rci_policy.py`.
//! [`BcqlAgent::act_latents`] takes the latents as input, so an export can be compared with
//! this crate's own actions exactly.
//!
//! # Cross-check against PyTorch
//! `examples/osrl_crosscheck.rs` + `benchmarks/bcql_update.py --crosscheck DIR` replay two
//! Faithful updates (same weights, minibatch and latents) in a PyTorch module written after
//! OSRL's classes, loaded strictly from this crate's `model.safetensors`: critic losses and
//! lambda agree bitwise, weights to 3e-8 after two updates.

pub use rci_nn::adam;
pub mod agent;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod export;
pub mod learner;
pub mod nets;
pub mod stacked;

use serde::Serialize;

pub use agent::BcqlAgent;
pub use bench::{
    BenchResult, bench_side_by_side, bench_stacked, bench_stacks_side_by_side, bench_updates,
    flops_per_update, stacked_flops_per_update,
};
pub use config::{BcqlConfig, CostMask, EvalLatent, Implementation, Multiplier, q_threshold};
pub use export::POLICY_FORMAT;
pub use learner::{Bcql, Dataset, Minibatch, Noise, StepStats};
pub use stacked::{StackedBcql, StackedStats};

use rci_core::TrajectoryBatch;

#[derive(Debug, thiserror::Error)]
pub enum BcqlError {
    #[error("invalid config: {0}")]
    Config(String),
    #[error("invalid data: {0}")]
    Data(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("training diverged at update {update}: a loss is not finite")]
    Diverged { update: u64 },
    #[error("stacked run {run} diverged at update {update}: a loss is not finite")]
    StackedDiverged { run: usize, update: u64 },
    #[error(transparent)]
    Torch(#[from] tch::TchError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

/// Metrics reported every `cfg.log_every` updates (and after the last one).
#[derive(Debug, Clone, Serialize)]
pub struct TrainLog {
    pub update: u64,
    pub loss_vae: f64,
    pub loss_critic: f64,
    pub loss_cost_critic: f64,
    pub loss_actor: f64,
    pub qc_penalty: f64,
    pub lambda: f64,
    /// Batch mean of min_k Q_r,k(s, pi(s)).
    pub q_r: f64,
    /// Batch mean of min_k Q_c,k(s, pi(s)), to compare with `q_thres`.
    pub q_c: f64,
    pub q_thres: f64,
    pub updates_per_s: f64,
}

impl TrainLog {
    fn read(update: u64, s: &StepStats, q_thres: f64, updates_per_s: f64) -> Self {
        let v = |t: &tch::Tensor| t.double_value(&[]);
        Self {
            update,
            loss_vae: v(&s.loss_vae),
            loss_critic: v(&s.loss_critic),
            loss_cost_critic: v(&s.loss_cost_critic),
            loss_actor: v(&s.loss_actor),
            qc_penalty: v(&s.qc_penalty),
            lambda: v(&s.lambda),
            q_r: v(&s.q_r),
            q_c: v(&s.q_c),
            q_thres,
            updates_per_s,
        }
    }

    fn finite(&self) -> bool {
        [
            self.loss_vae,
            self.loss_critic,
            self.loss_cost_critic,
            self.loss_actor,
            self.lambda,
        ]
        .iter()
        .all(|x| x.is_finite())
    }
}

impl Bcql {
    /// Run updates until `updates_done == until`, reporting every `cfg.log_every` updates and
    /// after the last one.
    pub fn train_until(
        &mut self,
        data: &Dataset,
        until: u64,
        progress: &mut dyn FnMut(&TrainLog),
    ) -> Result<(), BcqlError> {
        if (data.obs_dim, data.act_dim) != (self.obs_dim, self.act_dim) {
            return Err(BcqlError::Data(format!(
                "data dims {}/{} differ from the learner's {}/{}",
                data.obs_dim, data.act_dim, self.obs_dim, self.act_dim
            )));
        }
        let every = self.cfg.log_every as u64;
        let mut t0 = std::time::Instant::now();
        let mut since = 0u64;
        while self.updates_done < until {
            let s = self.update(data);
            since += 1;
            let u = self.updates_done;
            if (every > 0 && u.is_multiple_of(every)) || u == until {
                let ups = since as f64 / t0.elapsed().as_secs_f64().max(1e-9);
                let log = TrainLog::read(u, &s, self.q_thres, ups);
                if !log.finite() {
                    return Err(BcqlError::Diverged { update: u });
                }
                tracing::debug!(update = u, lambda = log.lambda, q_c = log.q_c, "bcql");
                progress(&log);
                t0 = std::time::Instant::now();
                since = 0;
            }
        }
        Ok(())
    }

    pub fn agent(&self) -> BcqlAgent {
        BcqlAgent::from_learner(self)
    }
}

/// Train BCQ-L on `batch` for `cfg.updates` updates with episodic budget `budget_d`
/// (converted with [`q_threshold`] over `cfg.episode_len`), on [`rci_nn::default_device`].
pub fn train(
    batch: &TrajectoryBatch,
    cfg: &BcqlConfig,
    budget_d: f64,
    progress: &mut dyn FnMut(&TrainLog),
) -> Result<BcqlAgent, BcqlError> {
    let device = rci_nn::default_device();
    let data = Dataset::new(batch, cfg, device)?;
    let mut learner = Bcql::new(cfg.clone(), batch.obs_dim, batch.act_dim, budget_d, device)?;
    learner.train_until(&data, cfg.updates as u64, progress)?;
    Ok(learner.agent())
}
