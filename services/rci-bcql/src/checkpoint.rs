//! Checkpoints that resume bit for bit.
//!
//! A checkpoint directory holds
//! * `model.safetensors`: every network in OSRL's `BCQL.state_dict()` names and PyTorch
//!   layouts (`actor.pi.0.weight [out, in]`, `critic.q1_nets.0.2.bias`, `cost_critic_old...`,
//!   `vae.d3.weight`, ...), loadable with `safetensors.torch.load_file` and, for a matching
//!   config, `BCQL.load_state_dict`;
//! * `optimizer.safetensors`: the Adam moments of the three optimizers in this crate's layout
//!   (`vae.exp_avg.3`, `critic.exp_avg_sq.0`, ...; critic tensors stacked `[E, in, out]`) and
//!   the multiplier state (`multiplier.lambda`, `multiplier.err_old`, `multiplier.integral`);
//! * `state.json`: the full config (seed included), dimensions, budget, update counter, Adam
//!   step counts and the training RNG's exact position.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::BcqlError;
use crate::adam::Adam;
use crate::config::BcqlConfig;
use crate::learner::Bcql;

pub const MODEL_FILE: &str = "model.safetensors";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const STATE_FILE: &str = "state.json";
const FORMAT: u32 = 1;

pub use rci_nn::rng_state::RngState;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    pub format: u32,
    pub config: BcqlConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub budget_d: f64,
    pub q_thres: f64,
    pub updates_done: u64,
    /// Ordered, so a checkpoint's bytes do not depend on the process's hash seed.
    pub adam_steps: BTreeMap<String, u64>,
    pub rng: RngState,
    /// Informational (the exact value is in `optimizer.safetensors`).
    pub lambda: f64,
}

fn ckpt_err(msg: impl Into<String>) -> BcqlError {
    BcqlError::Checkpoint(msg.into())
}

impl Bcql {
    /// Every network in OSRL's state-dict naming and layout (contiguous copies, on the
    /// learner's device; the ensemble rows are split into `critic` and `cost_critic`).
    pub fn osrl_state_dict(&self) -> Vec<(String, Tensor)> {
        let er = self.cfg.reward_nets();
        let e = er + self.cfg.cost_nets();
        let mut v = Vec::new();
        let mut add = |prefix: &str, items: Vec<(String, Tensor)>| {
            for (k, t) in items {
                v.push((format!("{prefix}.{k}"), t));
            }
        };
        let own = |items: Vec<(String, &Tensor)>| {
            items
                .into_iter()
                .map(|(k, t)| (k, t.detach().copy()))
                .collect::<Vec<_>>()
        };
        add("actor", own(self.actor.named()));
        add("critic", self.critics.osrl_named(0..er));
        add("cost_critic", self.critics.osrl_named(er..e));
        add("vae", own(self.vae.named()));
        add("actor_old", own(self.actor_old.named()));
        add("critic_old", self.critics_old.osrl_named(0..er));
        add("cost_critic_old", self.critics_old.osrl_named(er..e));
        v
    }

    /// Write the checkpoint into `dir` (created if needed).
    pub fn save(&self, dir: &Path) -> Result<(), BcqlError> {
        std::fs::create_dir_all(dir)?;
        let cpu = |t: &Tensor| t.detach().to_device(Device::Cpu).contiguous();
        let model: Vec<(String, Tensor)> = self
            .osrl_state_dict()
            .into_iter()
            .map(|(k, t)| (k, cpu(&t)))
            .collect();
        Tensor::write_safetensors(&model, dir.join(MODEL_FILE))?;

        let mut opt: Vec<(String, Tensor)> = Vec::new();
        for (name, o) in self.optimizers() {
            for (i, (m, s)) in o.exp_avg.iter().zip(&o.exp_avg_sq).enumerate() {
                opt.push((format!("{name}.exp_avg.{i}"), cpu(m)));
                opt.push((format!("{name}.exp_avg_sq.{i}"), cpu(s)));
            }
        }
        for (k, t) in [
            ("lambda", &self.mult.lambda),
            ("err_old", &self.mult.err_old),
            ("integral", &self.mult.integral),
        ] {
            opt.push((format!("multiplier.{k}"), cpu(t).reshape([1])));
        }
        Tensor::write_safetensors(&opt, dir.join(OPTIMIZER_FILE))?;

        let state = CheckpointState {
            format: FORMAT,
            config: self.cfg.clone(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            budget_d: self.budget_d,
            q_thres: self.q_thres,
            updates_done: self.updates_done,
            adam_steps: self
                .optimizers()
                .into_iter()
                .map(|(k, o)| (k.to_string(), o.step))
                .collect(),
            rng: RngState::capture(&self.rng),
            lambda: self.lambda(),
        };
        std::fs::write(dir.join(STATE_FILE), serde_json::to_string_pretty(&state)?)?;
        Ok(())
    }

    fn optimizers(&self) -> [(&'static str, &Adam); 3] {
        [
            ("vae", &self.opt_vae),
            ("actor", &self.opt_actor),
            ("critic", &self.opt_critic),
        ]
    }

    /// Restore a learner saved by [`Bcql::save`] onto `device`.
    pub fn load(dir: &Path, device: Device) -> Result<Self, BcqlError> {
        let state: CheckpointState =
            serde_json::from_str(&std::fs::read_to_string(dir.join(STATE_FILE))?)?;
        if state.format != FORMAT {
            return Err(ckpt_err(format!(
                "unknown checkpoint format {}",
                state.format
            )));
        }
        let mut l = Bcql::new(
            state.config.clone(),
            state.obs_dim,
            state.act_dim,
            state.budget_d,
            device,
        )?;
        let model: HashMap<String, Tensor> = Tensor::read_safetensors(dir.join(MODEL_FILE))?
            .into_iter()
            .collect();
        let opt: HashMap<String, Tensor> = Tensor::read_safetensors(dir.join(OPTIMIZER_FILE))?
            .into_iter()
            .collect();
        let get = |m: &HashMap<String, Tensor>, k: &str| -> Result<Tensor, BcqlError> {
            m.get(k)
                .map(|t| t.shallow_clone())
                .ok_or_else(|| ckpt_err(format!("missing tensor `{k}`")))
        };
        let put = |dst: &Tensor, src: &Tensor, k: &str| -> Result<(), BcqlError> {
            if dst.size() != src.size() {
                return Err(ckpt_err(format!(
                    "`{k}` has shape {:?}, expected {:?}",
                    src.size(),
                    dst.size()
                )));
            }
            let mut d = dst.shallow_clone();
            tch::no_grad(|| d.f_copy_(&src.to_device(dst.device())))?;
            Ok(())
        };
        // Networks: write the saved OSRL-layout tensors back through the same names.
        let er = l.cfg.reward_nets();
        let e = er + l.cfg.cost_nets();
        {
            let mut named: Vec<(String, Tensor)> = Vec::new();
            for (p, items) in [
                ("actor", l.actor.named()),
                ("vae", l.vae.named()),
                ("actor_old", l.actor_old.named()),
            ] {
                for (k, t) in items {
                    named.push((format!("{p}.{k}"), t.shallow_clone()));
                }
            }
            for (k, t) in named {
                put(&t, &get(&model, &k)?, &k)?;
            }
        }
        for (ens, pr, pc) in [
            (&l.critics, "critic", "cost_critic"),
            (&l.critics_old, "critic_old", "cost_critic_old"),
        ] {
            let nq = er / 2;
            let nqc = (e - er) / 2;
            for layer in 0..ens.w.len() {
                let mut ws = Vec::new();
                let mut bs = Vec::new();
                for k in 0..e {
                    let (prefix, j, nh) = if k < er {
                        (pr, k, nq)
                    } else {
                        (pc, k - er, nqc)
                    };
                    let (g, idx) = if j < nh {
                        ("q1_nets", j)
                    } else {
                        ("q2_nets", j - nh)
                    };
                    let base = format!("{prefix}.{g}.{idx}.{}", 2 * layer);
                    ws.push(get(&model, &format!("{base}.weight"))?.transpose(0, 1));
                    bs.push(get(&model, &format!("{base}.bias"))?.unsqueeze(0));
                }
                let key = format!("{pr}/{pc} layer {layer}");
                put(&ens.w[layer], &Tensor::stack(&ws, 0), &key)?;
                put(&ens.b[layer], &Tensor::stack(&bs, 0), &key)?;
            }
        }
        for (name, o) in [
            ("vae", &mut l.opt_vae),
            ("actor", &mut l.opt_actor),
            ("critic", &mut l.opt_critic),
        ] {
            for i in 0..o.params.len() {
                let km = format!("{name}.exp_avg.{i}");
                let ks = format!("{name}.exp_avg_sq.{i}");
                put(&o.exp_avg[i], &get(&opt, &km)?, &km)?;
                put(&o.exp_avg_sq[i], &get(&opt, &ks)?, &ks)?;
            }
            o.step = *state
                .adam_steps
                .get(name)
                .ok_or_else(|| ckpt_err(format!("missing Adam step of `{name}`")))?;
        }
        for (k, t) in [
            ("lambda", &mut l.mult.lambda),
            ("err_old", &mut l.mult.err_old),
            ("integral", &mut l.mult.integral),
        ] {
            let key = format!("multiplier.{k}");
            *t = get(&opt, &key)?.squeeze().to_device(device);
        }
        l.rng = state.rng.restore().map_err(ckpt_err)?;
        l.updates_done = state.updates_done;
        Ok(l)
    }
}
