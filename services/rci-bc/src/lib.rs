//! Behaviour cloning (BC), the unconstrained imitation baseline of offline safe RL, with the
//! semantics of OSRL's `osrl/algorithms/bc.py` (liuzuxin/OSRL), on libtorch via tch.
//!
//! # What it computes
//! * **Data** (OSRL's `process_bc_dataset`): the transitions of the episodes [`BcMode`]
//!   selects: every one ([`BcMode::All`], OSRL `"all"`) or those of trajectories the labeler
//!   never stopped ([`BcMode::Safe`]: OSRL `"safe"` with `cost_limit` 0 on stop labels, whose
//!   episodic cost is 0 or 1). Only observations and actions are used.
//! * **Network** (OSRL's `MLPActor` with `nn.ReLU`): `max_action * tanh(Linear(ReLU(...
//!   Linear(s))))`, PyTorch's `nn.Linear` initialisation ([`nets`]).
//! * **One update** (OSRL's `BC.actor_loss`): a minibatch of `batch_size` transitions drawn
//!   uniformly with replacement, `loss = MSE(actor(s), a)` (mean over batch and action
//!   components), one Adam step (`torch.optim.Adam` defaults, [`rci_nn::adam::Adam`]).
//! * **Policy** ([`BcAgent`], OSRL's `BC.act`): `a = actor(s)`, deterministic.
//!
//! # Randomness and checkpoints
//! Initialisation (stream 0) and minibatch indices (stream 1) come from ChaCha8 streams of
//! `cfg.seed`, drawn on the host, so results are reproducible and the RNG position is part of
//! a checkpoint. [`Bc::save`] writes the actor under OSRL's state-dict names
//! (`actor.pi.0.weight`, ...) plus Adam's state, so [`Bc::load`] resumes bit for bit on the
//! CPU with fixed threads ([`checkpoint`]).
//!
//! # Not here
//! OSRL's other modes (`multi-task`, `risky`, `boundary`, `frontier`) need cost returns
//! beyond a stop label, and its online evaluation is `rci-eval`'s (the agent is a
//! [`rci_rollout::Policy`]).

pub mod agent;
pub mod checkpoint;
pub mod config;
pub mod learner;
pub mod nets;

pub use agent::BcAgent;
pub use config::{BcConfig, BcMode};
pub use learner::{Bc, BcData, BcLog};

/// What can go wrong building, training, saving or loading a [`Bc`].
#[derive(Debug, thiserror::Error)]
pub enum BcError {
    #[error("invalid config: {0}")]
    Config(String),
    #[error("invalid data: {0}")]
    Data(#[from] rci_core::BatchError),
    #[error("data dims {data_obs}/{data_act} differ from the learner's {obs}/{act}")]
    Dims {
        data_obs: usize,
        data_act: usize,
        obs: usize,
        act: usize,
    },
    #[error(
        "bc mode `{mode}` selects no transition: the batch has {episodes} episodes \
         ({never_stopped} never stopped) and {rows} steps"
    )]
    EmptySelection {
        mode: BcMode,
        episodes: usize,
        never_stopped: usize,
        rows: usize,
    },
    #[error("this learner trained on bc mode `{trained}`; it cannot continue on `{requested}`")]
    ModeChanged { trained: BcMode, requested: BcMode },
    #[error("training diverged at update {update}: the loss is not finite")]
    Diverged { update: u64 },
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}
