//! Checkpoints that resume bit for bit.
//!
//! A checkpoint directory holds
//! * `model.safetensors`: the actor in OSRL's `BC.state_dict()` names and PyTorch layout
//!   (`actor.pi.0.weight [out, in]`, `actor.pi.0.bias [out]`, `actor.pi.2.weight`, ...),
//!   loadable with `safetensors.torch.load_file` and, for the same sizes, `BC.load_state_dict`;
//! * `optimizer.safetensors`: Adam's moments (`actor.exp_avg.{i}`, `actor.exp_avg_sq.{i}`, in
//!   parameter order);
//! * `state.json`: the config (seed included), dimensions, mode, update counter, Adam's step
//!   count and the minibatch RNG's exact position.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::BcError;
use crate::config::{BcConfig, BcMode};
use crate::learner::Bc;

pub const MODEL_FILE: &str = "model.safetensors";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const STATE_FILE: &str = "state.json";
const FORMAT: u32 = 1;

pub use rci_nn::rng_state::RngState;

/// `state.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    pub format: u32,
    pub config: BcConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// The mode the updates trained on (`None`: not trained yet).
    pub mode: Option<BcMode>,
    pub updates_done: u64,
    pub adam_step: u64,
    pub rng: RngState,
}

fn ckpt_err(msg: impl Into<String>) -> BcError {
    BcError::Checkpoint(msg.into())
}

impl Bc {
    /// The actor in OSRL's state-dict names (`actor.pi.{2i}.{weight,bias}`), PyTorch layout,
    /// contiguous copies on the learner's device.
    pub fn osrl_state_dict(&self) -> Vec<(String, Tensor)> {
        self.actor
            .named()
            .into_iter()
            .map(|(k, t)| (format!("actor.{k}"), t.detach().copy()))
            .collect()
    }

    /// Write the checkpoint into `dir` (created if needed).
    pub fn save(&self, dir: &Path) -> Result<(), BcError> {
        std::fs::create_dir_all(dir)?;
        let cpu = |t: &Tensor| t.detach().to_device(Device::Cpu).contiguous();
        let model: Vec<(String, Tensor)> = self
            .osrl_state_dict()
            .into_iter()
            .map(|(k, t)| (k, cpu(&t)))
            .collect();
        Tensor::write_safetensors(&model, dir.join(MODEL_FILE))?;
        let mut opt = Vec::new();
        for (i, (m, v)) in self
            .opt
            .exp_avg
            .iter()
            .zip(&self.opt.exp_avg_sq)
            .enumerate()
        {
            opt.push((format!("actor.exp_avg.{i}"), cpu(m)));
            opt.push((format!("actor.exp_avg_sq.{i}"), cpu(v)));
        }
        Tensor::write_safetensors(&opt, dir.join(OPTIMIZER_FILE))?;
        let state = CheckpointState {
            format: FORMAT,
            config: self.cfg.clone(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            mode: self.mode,
            updates_done: self.updates_done,
            adam_step: self.opt.step,
            rng: RngState::capture(&self.rng),
        };
        std::fs::write(dir.join(STATE_FILE), serde_json::to_string_pretty(&state)?)?;
        Ok(())
    }

    /// Restore a learner saved by [`Bc::save`] onto `device`.
    pub fn load(dir: &Path, device: Device) -> Result<Self, BcError> {
        let state: CheckpointState =
            serde_json::from_str(&std::fs::read_to_string(dir.join(STATE_FILE))?)?;
        if state.format != FORMAT {
            return Err(ckpt_err(format!(
                "unknown checkpoint format {} (this build reads {FORMAT})",
                state.format
            )));
        }
        let mut l = Bc::new(state.config, state.obs_dim, state.act_dim, device)?;
        let read = |file: &str| -> Result<HashMap<String, Tensor>, BcError> {
            Ok(Tensor::read_safetensors(dir.join(file))?
                .into_iter()
                .collect())
        };
        let (model, opt) = (read(MODEL_FILE)?, read(OPTIMIZER_FILE)?);
        let put = |m: &HashMap<String, Tensor>, k: &str, dst: &Tensor| -> Result<(), BcError> {
            let src = m
                .get(k)
                .ok_or_else(|| ckpt_err(format!("missing tensor `{k}`")))?;
            if src.size() != dst.size() {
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
        let expected = l.actor.named().len();
        if model.len() != expected {
            return Err(ckpt_err(format!(
                "{MODEL_FILE} holds {} tensors, the config's actor has {expected}",
                model.len()
            )));
        }
        for (k, t) in l.actor.named() {
            put(&model, &format!("actor.{k}"), t)?;
        }
        for i in 0..l.opt.params.len() {
            put(&opt, &format!("actor.exp_avg.{i}"), &l.opt.exp_avg[i])?;
            put(&opt, &format!("actor.exp_avg_sq.{i}"), &l.opt.exp_avg_sq[i])?;
        }
        l.opt.step = state.adam_step;
        l.rng = state.rng.restore().map_err(ckpt_err)?;
        l.updates_done = state.updates_done;
        l.mode = state.mode;
        Ok(l)
    }
}
