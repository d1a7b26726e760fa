//! The learner: networks, targets, optimizers, multiplier and RNG, and one update step.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tch::{Device, Kind, Reduction, Tensor};

use rci_core::TrajectoryBatch;

use crate::BcqlError;
use crate::adam::Adam;
use crate::config::{BcqlConfig, CostMask, Implementation, Multiplier, q_threshold};
use crate::nets::{Actor, QEnsemble, Vae, scalar, soft_update};

/// RNG streams derived from the seed.
pub(crate) const STREAM_INIT: u64 = 0;
pub(crate) const STREAM_TRAIN: u64 = 1;
pub(crate) const STREAM_AGENT: u64 = 2;

pub(crate) fn rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// The whole dataset as one on-device table `[n, 2S + A + 4]`: s | s' | a | r*scale |
/// c*scale | reward mask (1 - done) | cost mask. One `index_select` per minibatch.
#[derive(Debug)]
pub struct Dataset {
    pub table: Tensor,
    pub n: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
}

impl Dataset {
    /// `done = terminated || (timeout_is_done && truncated)` masks the reward bootstrap; a
    /// labeler stop does not (the episode was stopped, not ended; its `next_observations` row
    /// is the real successor state, so the bootstrap is well defined). The cost mask is 1
    /// everywhere under OSRL's `CostMask::Never`.
    pub fn new(
        batch: &TrajectoryBatch,
        cfg: &BcqlConfig,
        device: Device,
    ) -> Result<Self, BcqlError> {
        batch
            .validate()
            .map_err(|e| BcqlError::Data(e.to_string()))?;
        let n = batch.len();
        if n == 0 {
            return Err(BcqlError::Data("the batch is empty".into()));
        }
        let (s, a) = (batch.obs_dim, batch.act_dim);
        if s == 0 || a == 0 {
            return Err(BcqlError::Data(
                "obs_dim and act_dim must be positive".into(),
            ));
        }
        let cols = 2 * s + a + 4;
        let mut t = Vec::with_capacity(n * cols);
        for i in 0..n {
            t.extend_from_slice(&batch.observations[i * s..(i + 1) * s]);
            t.extend_from_slice(&batch.next_observations[i * s..(i + 1) * s]);
            t.extend_from_slice(&batch.actions[i * a..(i + 1) * a]);
            let done = batch.terminated[i] || (cfg.timeout_is_done && batch.truncated[i]);
            let cost_done = match cfg.cost_mask {
                CostMask::Never => false,
                CostMask::StopOrDone => done || batch.stopped[i],
            };
            t.push((f64::from(batch.rewards[i]) * cfg.reward_scale) as f32);
            t.push((f64::from(batch.costs[i]) * cfg.cost_scale) as f32);
            t.push(if done { 0.0 } else { 1.0 });
            t.push(if cost_done { 0.0 } else { 1.0 });
        }
        Ok(Self::from_table(t, n, s, a, device))
    }

    pub(crate) fn from_table(t: Vec<f32>, n: usize, s: usize, a: usize, device: Device) -> Self {
        let cols = (2 * s + a + 4) as i64;
        Self {
            table: Tensor::from_slice(&t)
                .reshape([n as i64, cols])
                .to_device(device),
            n,
            obs_dim: s,
            act_dim: a,
        }
    }

    /// Random data of the given shape (benchmarks).
    pub fn random(n: usize, s: usize, a: usize, seed: u64, device: Device) -> Self {
        let mut r = rng(seed, 7);
        let mut t = Vec::with_capacity(n * (2 * s + a + 4));
        for _ in 0..n {
            for _ in 0..2 * s {
                t.push(r.sample::<f32, _>(StandardNormal));
            }
            for _ in 0..a {
                t.push(r.random_range(-1.0f32..1.0));
            }
            t.push(r.random::<f32>());
            t.push(if r.random::<f32>() < 0.05 { 1.0 } else { 0.0 });
            t.push(if r.random::<f32>() < 0.025 { 0.0 } else { 1.0 });
            t.push(1.0);
        }
        Self::from_table(t, n, s, a, device)
    }
}

/// One minibatch on the device.
#[derive(Debug)]
pub struct Minibatch {
    pub obs: Tensor,
    pub next_obs: Tensor,
    pub act: Tensor,
    pub rew: Tensor,
    pub cost: Tensor,
    pub mask_r: Tensor,
    pub mask_c: Tensor,
}

impl Minibatch {
    pub fn from_rows(data: &Dataset, idx: &[i64]) -> Self {
        let dev = data.table.device();
        let rows = data
            .table
            .index_select(0, &Tensor::from_slice(idx).to_device(dev));
        let (s, a) = (data.obs_dim as i64, data.act_dim as i64);
        let col = |start: i64, len: i64| rows.narrow(1, start, len);
        let one = |start: i64| rows.select(1, start);
        Self {
            obs: col(0, s),
            next_obs: col(s, s),
            act: col(2 * s, a),
            rew: one(2 * s + a),
            cost: one(2 * s + a + 1),
            mask_r: one(2 * s + a + 2),
            mask_c: one(2 * s + a + 3),
        }
    }
}

/// The latent noise of one update, drawn up front so two implementations can be fed the same
/// draws. `z_*` are already clamped to [-0.5, 0.5] (OSRL's `decode` without z).
#[derive(Debug)]
pub struct Noise {
    /// Reparameterisation noise of the VAE step, `[B, 2A]`.
    pub vae_eps: Tensor,
    /// Decoder latents of the (reward) target pass, `[N*B, 2A]`.
    pub z_target: Tensor,
    /// Faithful only: the cost critic's own target-pass latents (OSRL decodes again); `None`
    /// reuses `z_target` (and is what Fused always does).
    pub z_target_cost: Option<Tensor>,
    /// Decoder latents of the actor step, `[B, 2A]`.
    pub z_actor: Tensor,
}

/// What one update reports (0-dim tensors: reading them syncs the device, so the training
/// loop reads them only when it logs).
#[derive(Debug)]
pub struct StepStats {
    pub loss_vae: Tensor,
    pub loss_critic: Tensor,
    pub loss_cost_critic: Tensor,
    pub loss_actor: Tensor,
    pub qc_penalty: Tensor,
    pub lambda: Tensor,
    /// mean_batch min_k Q_r,k(s, pi(s)).
    pub q_r: Tensor,
    /// mean_batch min_k Q_c,k(s, pi(s)).
    pub q_c: Tensor,
}

/// Lagrange multiplier state (0-dim f32 tensors on the device; OSRL computes its PID in
/// float32 tensors too).
#[derive(Debug)]
pub struct MultiplierState {
    pub lambda: Tensor,
    pub err_old: Tensor,
    pub integral: Tensor,
}

/// BCQ-Lagrangian in training.
#[derive(Debug)]
pub struct Bcql {
    pub cfg: BcqlConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// The episodic budget d as given.
    pub budget_d: f64,
    /// d on the cost critic's scale ([`q_threshold`] with `cfg.episode_len`).
    pub q_thres: f64,
    pub device: Device,
    pub vae: Vae,
    pub actor: Actor,
    pub actor_old: Actor,
    /// Reward critic rows `0..2*num_q`, cost critic rows `2*num_q..`.
    pub critics: QEnsemble,
    pub critics_old: QEnsemble,
    pub opt_vae: Adam,
    pub opt_actor: Adam,
    pub opt_critic: Adam,
    pub mult: MultiplierState,
    pub rng: ChaCha8Rng,
    pub updates_done: u64,
}

impl Bcql {
    pub fn new(
        cfg: BcqlConfig,
        obs_dim: usize,
        act_dim: usize,
        budget_d: f64,
        device: Device,
    ) -> Result<Self, BcqlError> {
        cfg.validate().map_err(BcqlError::Config)?;
        if obs_dim == 0 || act_dim == 0 {
            return Err(BcqlError::Config(
                "obs_dim and act_dim must be positive".into(),
            ));
        }
        let mut r = rng(cfg.seed, STREAM_INIT);
        let (s, a) = (obs_dim, act_dim);
        let mm = cfg.matmul.resolve(device);
        // Construction order as OSRL: actor, critic, cost critic, VAE.
        let actor = Actor::new(&mut r, s, a, &cfg, device, mm);
        let reward = QEnsemble::new(
            &mut r,
            cfg.reward_nets(),
            s + a,
            &cfg.critic_hidden,
            device,
            mm,
        );
        let cost = QEnsemble::new(
            &mut r,
            cfg.cost_nets(),
            s + a,
            &cfg.critic_hidden,
            device,
            mm,
        );
        let critics = QEnsemble {
            w: reward
                .w
                .iter()
                .zip(&cost.w)
                .map(|(x, y)| Tensor::cat(&[x, y], 0).detach().set_requires_grad(true))
                .collect(),
            b: reward
                .b
                .iter()
                .zip(&cost.b)
                .map(|(x, y)| Tensor::cat(&[x, y], 0).detach().set_requires_grad(true))
                .collect(),
            e: (cfg.reward_nets() + cfg.cost_nets()) as i64,
            mm,
        };
        let vae = Vae::new(&mut r, s, a, cfg.vae_hidden, cfg.max_action, device, mm);
        let actor_old = actor.deep_copy();
        let critics_old = critics.deep_copy();
        let opt_vae = Adam::new(vae.params(), cfg.vae_lr);
        let opt_actor = Adam::new(actor.params(), cfg.actor_lr);
        let opt_critic = Adam::new(critics.params(), cfg.critic_lr);
        let init = match cfg.multiplier {
            Multiplier::Paper { init, .. } => init.max(0.0),
            _ => 0.0,
        };
        let mult = MultiplierState {
            lambda: scalar(init, device),
            err_old: scalar(0.0, device),
            integral: scalar(0.0, device),
        };
        let q_thres = q_threshold(budget_d, cfg.gamma, cfg.episode_len);
        let rng = rng(cfg.seed, STREAM_TRAIN);
        Ok(Self {
            cfg,
            obs_dim,
            act_dim,
            budget_d,
            q_thres,
            device,
            vae,
            actor,
            actor_old,
            critics,
            critics_old,
            opt_vae,
            opt_actor,
            opt_critic,
            mult,
            rng,
            updates_done: 0,
        })
    }

    fn normals(&mut self, rows: usize, clamp: bool) -> Tensor {
        let l = 2 * self.act_dim;
        let v: Vec<f32> = (0..rows * l)
            .map(|_| {
                let x: f32 = self.rng.sample(StandardNormal);
                if clamp { x.clamp(-0.5, 0.5) } else { x }
            })
            .collect();
        Tensor::from_slice(&v)
            .reshape([rows as i64, l as i64])
            .to_device(self.device)
    }

    /// Minibatch indices, uniform with replacement (OSRL's `TransitionDataset`).
    pub fn sample_indices(&mut self, n: usize) -> Vec<i64> {
        (0..self.cfg.batch_size)
            .map(|_| self.rng.random_range(0..n) as i64)
            .collect()
    }

    /// Draw the noise of one update (in this order: VAE, target, [cost target], actor).
    pub fn sample_noise(&mut self) -> Noise {
        let b = self.cfg.batch_size;
        let nb = b * self.cfg.sample_action_num;
        let vae_eps = self.normals(b, false);
        let z_target = self.normals(nb, true);
        let z_target_cost = match self.cfg.implementation {
            Implementation::Faithful => Some(self.normals(nb, true)),
            Implementation::Fused => None,
        };
        let z_actor = self.normals(b, true);
        Noise {
            vae_eps,
            z_target,
            z_target_cost,
            z_actor,
        }
    }

    /// One full update from the learner's RNG: minibatch, noise, [`Bcql::update_with`].
    pub fn update(&mut self, data: &Dataset) -> StepStats {
        let idx = self.sample_indices(data.n);
        let mb = Minibatch::from_rows(data, &idx);
        let noise = self.sample_noise();
        self.update_with(&mb, &noise)
    }

    /// `lmbda * min(q1, q2) + (1 - lmbda) * max(q1, q2)` of OSRL's target, where `q` is
    /// `[2k, M]` (k `q1_nets` then k `q2_nets`) and q1/q2 are the per-group minima.
    fn mix(&self, q: &Tensor, k: i64) -> Tensor {
        let q1 = q.narrow(0, 0, k).amin(0, false);
        let q2 = q.narrow(0, k, k).amin(0, false);
        q1.minimum(&q2) * self.cfg.lmbda + q1.maximum(&q2) * (1.0 - self.cfg.lmbda)
    }

    /// max over the N sampled actions of each state: `[N*B]` (repeat_interleave order) -> `[B]`.
    fn max_over_samples(&self, q: &Tensor) -> Tensor {
        let b = self.cfg.batch_size as i64;
        q.reshape([b, -1]).amax(1, false)
    }

    fn target_actions(&self, next_rep: &Tensor, z: &Tensor) -> Tensor {
        let dec = self.vae.decoder_detached();
        let a_dec = dec.decode(next_rep, z);
        self.actor_old.forward(next_rep, &a_dec)
    }

    /// One update on a given minibatch and noise, in OSRL's order: VAE, reward critic, cost
    /// critic, actor (with the multiplier update inside it), soft target updates.
    pub fn update_with(&mut self, mb: &Minibatch, noise: &Noise) -> StepStats {
        let cfg = &self.cfg;
        let er = cfg.reward_nets() as i64;
        let ec = cfg.cost_nets() as i64;
        let (nq, nqc) = (cfg.num_q as i64, cfg.num_qc as i64);
        let (gamma, beta, tau) = (cfg.gamma, cfg.beta, cfg.tau);
        let n = cfg.sample_action_num as i64;
        let fused = cfg.implementation == Implementation::Fused;

        // 1. VAE.
        let (recon, mean, std) = self.vae.forward(&mb.obs, &mb.act, &noise.vae_eps);
        let recon_loss = recon.mse_loss(&mb.act, Reduction::Mean);
        let kl =
            ((std.square().log() + 1.0) - mean.square() - std.square()).mean(Kind::Float) * -0.5;
        let loss_vae = recon_loss + kl * beta;
        let g = Tensor::run_backward(&[&loss_vae], &self.opt_vae.params, false, false);
        self.opt_vae.step(&g);

        // 2. Critics: targets under no_grad, then the squared Bellman errors.
        let (backup_r, backup_c) = tch::no_grad(|| {
            let next_rep = mb.next_obs.repeat_interleave_self_int(n, 0, None);
            if fused {
                let an = self.target_actions(&next_rep, &noise.z_target);
                let qt = self
                    .critics_old
                    .forward_fused(&Tensor::cat(&[&next_rep, &an], 1));
                let tr = self.max_over_samples(&self.mix(&qt.narrow(0, 0, er), nq));
                let tc = self.max_over_samples(&self.mix(&qt.narrow(0, er, ec), nqc));
                (
                    &mb.rew + (&mb.mask_r * &tr) * gamma,
                    &mb.cost + (&mb.mask_c * &tc) * gamma,
                )
            } else {
                let an = self.target_actions(&next_rep, &noise.z_target);
                let x = Tensor::cat(&[&next_rep, &an], 1);
                let qt = Tensor::vstack(&self.critics_old.forward_each(&x, 0..er as usize));
                let tr = self.max_over_samples(&self.mix(&qt, nq));
                let zc = noise.z_target_cost.as_ref().unwrap_or(&noise.z_target);
                let an = self.target_actions(&next_rep, zc);
                let x = Tensor::cat(&[&next_rep, &an], 1);
                let qt = Tensor::vstack(
                    &self
                        .critics_old
                        .forward_each(&x, er as usize..(er + ec) as usize),
                );
                let tc = self.max_over_samples(&self.mix(&qt, nqc));
                (
                    &mb.rew + (&mb.mask_r * &tr) * gamma,
                    &mb.cost + (&mb.mask_c * &tc) * gamma,
                )
            }
        });
        let x = Tensor::cat(&[&mb.obs, &mb.act], 1);
        let (loss_critic, loss_cost_critic, grads) = if fused {
            let q = self.critics.forward_fused(&x);
            let b = backup_r.size()[0];
            let target = Tensor::cat(
                &[
                    backup_r.unsqueeze(0).expand([er, b], false),
                    backup_c.unsqueeze(0).expand([ec, b], false),
                ],
                0,
            );
            let per_net = (q - target).square().mean_dim(1, false, Kind::Float);
            let lr = per_net.narrow(0, 0, er).sum(Kind::Float);
            let lc = per_net.narrow(0, er, ec).sum(Kind::Float);
            let g = Tensor::run_backward(&[&(&lr + &lc)], &self.opt_critic.params, false, false);
            (lr, lc, g)
        } else {
            // OSRL: loss(backup, q1_list) + loss(backup, q2_list), each a sum of per-net MSEs;
            // reward and cost critics each get their own backward pass.
            let group_loss = |qs: &[Tensor], backup: &Tensor| -> Tensor {
                qs.iter()
                    .map(|q| (q - backup).square().mean(Kind::Float))
                    .reduce(|a, b| a + b)
                    .expect("at least one net")
            };
            let qr = self.critics.forward_each(&x, 0..er as usize);
            let lr = group_loss(&qr[..nq as usize], &backup_r)
                + group_loss(&qr[nq as usize..], &backup_r);
            let gr = Tensor::run_backward(&[&lr], &self.opt_critic.params, false, false);
            let qc = self
                .critics
                .forward_each(&x, er as usize..(er + ec) as usize);
            let lc = group_loss(&qc[..nqc as usize], &backup_c)
                + group_loss(&qc[nqc as usize..], &backup_c);
            let gc = Tensor::run_backward(&[&lc], &self.opt_critic.params, false, false);
            // Disjoint rows: each sum adds an exact zero to the other critic's gradient.
            let g = gr.iter().zip(&gc).map(|(a, b)| a + b).collect::<Vec<_>>();
            (lr, lc, g)
        };
        self.opt_critic.step(&grads);

        // 3. Actor (critics and VAE frozen), multiplier inside, as OSRL's actor_loss.
        let a_dec = tch::no_grad(|| self.vae.decoder_detached().decode(&mb.obs, &noise.z_actor));
        let pi = self.actor.forward(&mb.obs, &a_dec);
        let frozen = self.critics.detached();
        let xa = Tensor::cat(&[&mb.obs, &pi], 1);
        let (q_pi, qc_pi) = if fused {
            let q = frozen.forward_fused(&xa);
            (
                q.narrow(0, 0, er).amin(0, false),
                q.narrow(0, er, ec).amin(0, false),
            )
        } else {
            let qr = Tensor::vstack(&frozen.forward_each(&xa, 0..er as usize));
            let qc = Tensor::vstack(&frozen.forward_each(&xa, er as usize..(er + ec) as usize));
            let pair_min = |q: &Tensor, k: i64| {
                q.narrow(0, 0, k)
                    .amin(0, false)
                    .minimum(&q.narrow(0, k, k).amin(0, false))
            };
            (pair_min(&qr, nq), pair_min(&qc, nqc))
        };
        let lambda = tch::no_grad(|| self.multiplier_step(&qc_pi.detach()));
        let qc_penalty = ((&qc_pi - self.q_thres) * &lambda).mean(Kind::Float);
        let loss_actor = -q_pi.mean(Kind::Float) + &qc_penalty;
        let g = Tensor::run_backward(&[&loss_actor], &self.opt_actor.params, false, false);
        self.opt_actor.step(&g);

        // 4. Soft target updates: tgt <- tau * src + (1 - tau) * tgt.
        let mut targets = self.critics_old.params();
        targets.extend(self.actor_old.params());
        let mut sources = self.critics.params();
        sources.extend(self.actor.params());
        soft_update(targets.iter_mut().zip(&sources), tau);
        self.updates_done += 1;
        StepStats {
            loss_vae: loss_vae.detach(),
            loss_critic: loss_critic.detach(),
            loss_cost_critic: loss_cost_critic.detach(),
            loss_actor: loss_actor.detach(),
            qc_penalty: qc_penalty.detach(),
            lambda,
            q_r: q_pi.detach().mean(Kind::Float),
            q_c: qc_pi.detach().mean(Kind::Float),
        }
    }

    /// Update lambda from this batch's `qc_pi` and return the value to use (detached).
    fn multiplier_step(&mut self, qc_pi: &Tensor) -> Tensor {
        let err = (qc_pi - self.q_thres).mean(Kind::Float);
        match self.cfg.multiplier {
            Multiplier::Paper { alpha, .. } => {
                self.mult.lambda = (&self.mult.lambda + &err * alpha).relu();
            }
            Multiplier::Pid { kp, ki, kd } => {
                let diff = (&err - &self.mult.err_old).relu();
                self.mult.integral = (&self.mult.integral + &err).relu();
                self.mult.lambda = (err.relu() * kp + &self.mult.integral * ki + diff * kd).relu();
                self.mult.err_old = err;
            }
            Multiplier::Off => {}
        }
        self.mult.lambda.shallow_clone()
    }

    /// The current lambda (syncs the device).
    /// The critics' estimates of `n` (state, action) pairs as the actor's loss reads them: the
    /// minimum over the reward nets and the minimum over the cost nets (Figure 9's colour).
    ///
    /// # Panics
    /// If `obs` or `act` does not hold `n` rows.
    pub fn critic_values(&self, obs: &[f32], act: &[f32], n: usize) -> (Vec<f32>, Vec<f32>) {
        assert_eq!(
            obs.len(),
            n * self.obs_dim,
            "obs must hold n * obs_dim floats"
        );
        assert_eq!(
            act.len(),
            n * self.act_dim,
            "act must hold n * act_dim floats"
        );
        let (er, ec) = (self.cfg.reward_nets() as i64, self.cfg.cost_nets() as i64);
        let rows = |v: &[f32], d: usize| {
            Tensor::from_slice(v)
                .reshape([n as i64, d as i64])
                .to_device(self.device)
        };
        tch::no_grad(|| {
            let x = Tensor::cat(&[rows(obs, self.obs_dim), rows(act, self.act_dim)], 1);
            let q = self.critics.forward_fused(&x);
            let out = |t: Tensor| -> Vec<f32> {
                let t = t.to_device(Device::Cpu).to_kind(Kind::Float).contiguous();
                let mut v = vec![0.0f32; n];
                t.copy_data(&mut v, n);
                v
            };
            (
                out(q.narrow(0, 0, er).amin(0, false)),
                out(q.narrow(0, er, ec).amin(0, false)),
            )
        })
    }

    pub fn lambda(&self) -> f64 {
        self.mult.lambda.double_value(&[])
    }
}
