//! The learner: actor, Adam, minibatch RNG, the selected data and one update (OSRL's
//! `BC.actor_loss`: `loss = MSE(actor(s), a)`, backward, Adam step).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::{Device, Reduction, Tensor};

use rci_core::TrajectoryBatch;
use rci_nn::adam::Adam;

use crate::BcError;
use crate::agent::BcAgent;
use crate::config::{BcConfig, BcMode};
use crate::nets::MlpActor;

/// RNG streams derived from the seed.
pub(crate) const STREAM_INIT: u64 = 0;
pub(crate) const STREAM_TRAIN: u64 = 1;

pub(crate) fn rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// Metrics reported every `cfg.log_every` updates and after the last one.
#[derive(Debug, Clone, Serialize)]
pub struct BcLog {
    /// Updates done so far (this one included).
    pub update: u64,
    /// This update's minibatch loss `MSE(actor(s), a)` (before its Adam step, as OSRL logs).
    pub loss: f64,
    /// Updates per second since the previous report.
    pub updates_per_s: f64,
}

/// The transitions a mode selects, on the device: `obs [n, obs_dim]`, `act [n, act_dim]`.
#[derive(Debug)]
pub struct BcData {
    pub obs: Tensor,
    pub act: Tensor,
    /// Selected transitions (rows).
    pub rows: usize,
    /// Selected episodes.
    pub episodes: usize,
}

impl BcData {
    /// Validate `batch` and keep the episodes `mode` selects (see [`BcMode`]).
    pub fn new(batch: &TrajectoryBatch, mode: BcMode, device: Device) -> Result<Self, BcError> {
        batch.validate()?;
        let (s, a) = (batch.obs_dim, batch.act_dim);
        let (mut obs, mut act) = (Vec::new(), Vec::new());
        let mut episodes = 0;
        for ep in batch.iter_episodes().filter(|ep| mode.keeps(ep.meta)) {
            obs.extend_from_slice(ep.observations());
            act.extend_from_slice(ep.actions());
            episodes += 1;
        }
        let rows = obs.len() / s;
        if rows == 0 {
            return Err(BcError::EmptySelection {
                mode,
                episodes: batch.num_episodes(),
                never_stopped: batch
                    .episodes
                    .iter()
                    .filter(|m| m.stop_index.is_none())
                    .count(),
                rows: batch.len(),
            });
        }
        let table = |v: &[f32], d: usize| {
            Tensor::from_slice(v)
                .reshape([rows as i64, d as i64])
                .to_device(device)
        };
        Ok(Self {
            obs: table(&obs, s),
            act: table(&act, a),
            rows,
            episodes,
        })
    }
}

/// Behaviour cloning in training.
#[derive(Debug)]
pub struct Bc {
    pub cfg: BcConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub device: Device,
    pub actor: MlpActor,
    pub opt: Adam,
    /// Minibatch indices (stream 1 of `cfg.seed`; stream 0 initialised the actor).
    pub rng: ChaCha8Rng,
    pub updates_done: u64,
    /// The mode the updates so far trained on (`None` before the first).
    pub mode: Option<BcMode>,
}

impl Bc {
    /// A fresh learner; the actor is initialised from stream 0 of `cfg.seed`.
    pub fn new(
        cfg: BcConfig,
        obs_dim: usize,
        act_dim: usize,
        device: Device,
    ) -> Result<Self, BcError> {
        cfg.validate().map_err(BcError::Config)?;
        if obs_dim == 0 || act_dim == 0 {
            return Err(BcError::Config(format!(
                "obs_dim and act_dim must be positive, got {obs_dim}/{act_dim}"
            )));
        }
        let mut init = rng(cfg.seed, STREAM_INIT);
        let actor = MlpActor::new(
            &mut init,
            obs_dim,
            act_dim,
            &cfg.hidden,
            cfg.max_action,
            device,
        );
        let opt = Adam::new(actor.params(), cfg.lr);
        Ok(Self {
            rng: rng(cfg.seed, STREAM_TRAIN),
            cfg,
            obs_dim,
            act_dim,
            device,
            actor,
            opt,
            updates_done: 0,
            mode: None,
        })
    }

    /// Train on the transitions of `batch` that `mode` selects until `cfg.updates` updates are
    /// done (a loaded checkpoint continues where it stopped), reporting every `cfg.log_every`
    /// updates and after the last one.
    ///
    /// # Errors
    /// [`BcError::Data`] for an invalid batch, [`BcError::Dims`] for other dimensions than
    /// the learner's, [`BcError::EmptySelection`] when `mode` selects nothing,
    /// [`BcError::ModeChanged`] when earlier updates trained on another mode, and
    /// [`BcError::Diverged`] when a reported loss is not finite.
    pub fn train(
        &mut self,
        batch: &TrajectoryBatch,
        mode: BcMode,
        on_log: &mut dyn FnMut(&BcLog),
    ) -> Result<(), BcError> {
        if (batch.obs_dim, batch.act_dim) != (self.obs_dim, self.act_dim) {
            return Err(BcError::Dims {
                data_obs: batch.obs_dim,
                data_act: batch.act_dim,
                obs: self.obs_dim,
                act: self.act_dim,
            });
        }
        if let Some(trained) = self.mode.filter(|&m| m != mode) {
            return Err(BcError::ModeChanged {
                trained,
                requested: mode,
            });
        }
        let data = BcData::new(batch, mode, self.device)?;
        self.mode = Some(mode);
        let until = self.cfg.updates as u64;
        let every = self.cfg.log_every as u64;
        let mut t0 = std::time::Instant::now();
        let mut since = 0u64;
        while self.updates_done < until {
            let loss = self.update(&data);
            since += 1;
            let u = self.updates_done;
            if (every > 0 && u.is_multiple_of(every)) || u == until {
                let loss = loss.double_value(&[]);
                if !loss.is_finite() {
                    return Err(BcError::Diverged { update: u });
                }
                let updates_per_s = since as f64 / t0.elapsed().as_secs_f64().max(1e-9);
                on_log(&BcLog {
                    update: u,
                    loss,
                    updates_per_s,
                });
                t0 = std::time::Instant::now();
                since = 0;
            }
        }
        Ok(())
    }

    /// Minibatch indices into `rows` transitions, uniform with replacement (OSRL's
    /// `TransitionDataset`).
    pub fn sample_indices(&mut self, rows: usize) -> Vec<i64> {
        (0..self.cfg.batch_size)
            .map(|_| self.rng.random_range(0..rows) as i64)
            .collect()
    }

    /// One update on a minibatch drawn from `data`; returns its loss (a 0-dim tensor: reading
    /// it syncs the device, so [`Bc::train`] reads it only when it reports).
    pub fn update(&mut self, data: &BcData) -> Tensor {
        let idx = self.sample_indices(data.rows);
        let idx = Tensor::from_slice(&idx).to_device(self.device);
        let obs = data.obs.index_select(0, &idx);
        let act = data.act.index_select(0, &idx);
        self.update_with(&obs, &act)
    }

    /// One update on a given minibatch (`obs [B, obs_dim]`, `act [B, act_dim]`).
    pub fn update_with(&mut self, obs: &Tensor, act: &Tensor) -> Tensor {
        let loss = self.actor.forward(obs).mse_loss(act, Reduction::Mean);
        let g = Tensor::run_backward(&[&loss], &self.opt.params, false, false);
        self.opt.step(&g);
        self.updates_done += 1;
        loss.detach()
    }

    /// The evaluation policy: a copy of the current actor.
    pub fn agent(&self) -> BcAgent {
        BcAgent::new(
            self.actor.deep_copy(),
            self.obs_dim,
            self.act_dim,
            self.device,
        )
    }
}
