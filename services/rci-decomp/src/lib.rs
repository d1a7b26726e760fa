//! Return decomposition for RCI (paper §4, A.1; docs/ALGORITHMS.md §2): an LSTM C^(x_0:t) learns
//! to predict a trajectory's stop label C(tau) from every prefix, and the differences of
//! successive predictions become dense per-step costs c~_t that sum to C(tau) exactly.
//!
//! * [`DecompConfig`]: every hyperparameter, with the reference values.
//! * [`fit`]: trains the model with RUDDER's loss (last-step MSE + 0.5 x all-step MSE).
//! * [`ReturnDecomposer`]: the fitted model; [`ReturnDecomposer::redistribute`] scores a
//!   whole batch in length-sorted minibatches and returns a [`Redistribution`] whose costs
//!   replace the sparse cost column ([`Redistribution::apply`]); save/load as safetensors
//!   plus JSON.
//! * [`decompose_trajectory`]: the return-equivalent decomposition of one trajectory's
//!   predictions, usable on its own.
//! * [`bench_inference`]: forward-pass throughput of the LSTM at several batch sizes.
//!
//! Invariant: for every trajectory, sum_t c~_t (summed in f64 over the f32 costs) equals
//! C(tau) to within one f32 rounding of the last cost, whatever the model predicts.

mod bench;
mod config;
mod fit;
mod model;
mod redistribute;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use rci_core::{BatchError, TrajectoryBatch};
use tch::{Device, Tensor, nn};

pub use bench::{bench_inference, bench_inference_cell};
pub use config::{
    CellKind, ClassBalance, DecompConfig, NegativeCosts, Placement, PriorMode, ResidualMode,
};
pub use fit::{FitProgress, fit};
pub use model::{Calibration, FitSummary, ModelMeta, auc};
pub use redistribute::{Redistribution, clip_rescale, decompose_trajectory, place};

use model::{FORMAT, Net};

/// File names inside a saved model directory.
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const CONFIG_FILE: &str = "config.json";
pub const META_FILE: &str = "model.json";

#[derive(Debug, thiserror::Error)]
pub enum DecompError {
    #[error("invalid config: {0}")]
    Config(String),
    #[error("invalid batch: {0}")]
    Batch(#[from] BatchError),
    #[error("the batch has no trajectories")]
    Empty,
    #[error("shape mismatch: {0}")]
    Shape(String),
    #[error("loss is not finite at epoch {0}")]
    NonFinite(usize),
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("saved model: {0}")]
    Format(String),
}

/// Per-row predictions C^_t of a batch.
#[derive(Debug, Clone, PartialEq)]
pub struct Predictions {
    /// C^_t, one per row of the batch.
    pub values: Vec<f32>,
    /// Real steps / padded steps over the inference minibatches.
    pub padding_efficiency: f64,
}

/// A fitted return decomposition model.
#[derive(Debug)]
pub struct ReturnDecomposer {
    cfg: DecompConfig,
    meta: ModelMeta,
    vs: nn::VarStore,
    net: Net,
}

impl ReturnDecomposer {
    pub(crate) fn from_parts(
        cfg: DecompConfig,
        meta: ModelMeta,
        vs: nn::VarStore,
        net: Net,
    ) -> Self {
        Self { cfg, meta, vs, net }
    }

    pub fn config(&self) -> &DecompConfig {
        &self.cfg
    }

    pub fn meta(&self) -> &ModelMeta {
        &self.meta
    }

    /// Change the inference batching knobs (`infer_batch`, `bucket_width`) of a fitted
    /// model; predictions do not depend on them beyond float rounding.
    pub fn set_inference_batching(
        &mut self,
        infer_batch: usize,
        bucket_width: usize,
    ) -> Result<(), DecompError> {
        if infer_batch == 0 {
            return Err(DecompError::Config("infer_batch must be positive".into()));
        }
        self.cfg.infer_batch = infer_batch;
        self.cfg.bucket_width = bucket_width;
        Ok(())
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    fn check_dims(&self, batch: &TrajectoryBatch) -> Result<(), DecompError> {
        if (batch.obs_dim, batch.act_dim) != (self.meta.obs_dim, self.meta.act_dim) {
            return Err(DecompError::Shape(format!(
                "model expects obs/act dims {}/{}, the batch has {}/{}",
                self.meta.obs_dim, self.meta.act_dim, batch.obs_dim, batch.act_dim
            )));
        }
        Ok(())
    }

    /// C^_t for every row: episodes sorted by length (longest first) and scored in
    /// minibatches of at most `infer_batch` whose lengths span at most `bucket_width` steps,
    /// each padded only to its own longest member.
    pub fn predict(&self, batch: &TrajectoryBatch) -> Result<Predictions, DecompError> {
        self.check_dims(batch)?;
        batch.validate()?;
        let n = batch.num_episodes();
        let len = |e: usize| batch.episode_starts[e + 1] - batch.episode_starts[e];
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&e| std::cmp::Reverse(len(e)));
        let mut values = vec![0.0f32; batch.len()];
        let (mut real, mut padded) = (0usize, 0usize);
        tch::no_grad(|| -> Result<(), DecompError> {
            for chunk in length_buckets(&order, len, self.cfg.infer_batch, self.cfg.bucket_width) {
                let (x, lens) =
                    model::padded_inputs(batch, &self.cfg, &self.meta, chunk, self.device());
                let l = x.size()[1] as usize;
                let preds = self.net.forward(&x).to_device(Device::Cpu).contiguous();
                let flat = Vec::<f32>::try_from(&preds.view([-1]))?;
                for (k, (&e, &len)) in chunk.iter().zip(&lens).enumerate() {
                    let row0 = batch.episode_starts[e];
                    values[row0..row0 + len].copy_from_slice(&flat[k * l..k * l + len]);
                    real += len;
                }
                padded += chunk.len() * l;
            }
            Ok(())
        })?;
        Ok(Predictions {
            values,
            padding_efficiency: if padded == 0 {
                1.0
            } else {
                real as f64 / padded as f64
            },
        })
    }

    /// Dense, return-equivalent costs for every row, with the configured residual mode.
    pub fn redistribute(&self, batch: &TrajectoryBatch) -> Result<Redistribution, DecompError> {
        self.redistribute_with(batch, self.cfg.residual)
    }

    /// [`Self::redistribute`] with another residual mode (no refit needed: the mode only
    /// decides where the prediction error goes).
    pub fn redistribute_with(
        &self,
        batch: &TrajectoryBatch,
        mode: ResidualMode,
    ) -> Result<Redistribution, DecompError> {
        let Predictions {
            values,
            padding_efficiency,
        } = self.predict(batch)?;
        Ok(redistribute_predictions(
            batch,
            values,
            self.meta.prior,
            mode,
            self.cfg.negative,
            self.cfg.placement,
            padding_efficiency,
        ))
    }

    /// Write `model.safetensors`, `config.json` and `model.json` into `dir` (created).
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<(), DecompError> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|source| DecompError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let mut named: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .map(|(k, v)| (k, v.to_device(Device::Cpu)))
            .collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        Tensor::write_safetensors(&named, dir.join(WEIGHTS_FILE))?;
        write_json(&dir.join(CONFIG_FILE), &self.cfg)?;
        write_json(&dir.join(META_FILE), &self.meta)?;
        Ok(())
    }

    /// Load a model saved by [`Self::save`] onto [`rci_nn::default_device`].
    pub fn load(dir: impl AsRef<Path>) -> Result<Self, DecompError> {
        let dir = dir.as_ref();
        let cfg: DecompConfig = read_json(&dir.join(CONFIG_FILE))?;
        let meta: ModelMeta = read_json(&dir.join(META_FILE))?;
        // Format 1 had no prior (C^_{-1} = 0, which `#[serde(default)]` gives) and no fit
        // summary; it still loads and redistributes as before.
        if meta.format != FORMAT && meta.format != 1 {
            return Err(DecompError::Format(format!(
                "format {} is not the supported {FORMAT}",
                meta.format
            )));
        }
        if meta.input_dim != cfg.input_dim(meta.obs_dim, meta.act_dim)
            || meta.feature_mean.len() != meta.input_dim
            || meta.feature_std.len() != meta.input_dim
        {
            return Err(DecompError::Format(
                "feature layout disagrees with the config".into(),
            ));
        }
        let vs = nn::VarStore::new(rci_nn::default_device());
        let net = Net::new(&vs, cfg.cell, meta.input_dim as i64, cfg.hidden as i64);
        let saved: HashMap<String, Tensor> = Tensor::read_safetensors(dir.join(WEIGHTS_FILE))?
            .into_iter()
            .collect();
        let vars = vs.variables();
        if saved.len() != vars.len() {
            return Err(DecompError::Format(format!(
                "{} tensors saved, the model has {}",
                saved.len(),
                vars.len()
            )));
        }
        tch::no_grad(|| -> Result<(), DecompError> {
            for (name, mut var) in vars {
                let src = saved
                    .get(&name)
                    .ok_or_else(|| DecompError::Format(format!("tensor `{name}` is missing")))?;
                if src.size() != var.size() {
                    return Err(DecompError::Format(format!(
                        "tensor `{name}` has shape {:?}, expected {:?}",
                        src.size(),
                        var.size()
                    )));
                }
                var.f_copy_(src)?;
            }
            Ok(())
        })?;
        Ok(Self { cfg, meta, vs, net })
    }
}

/// Split episodes sorted by decreasing length into minibatches of at most `max_batch`
/// whose lengths lie within `width` steps of their first (longest) member (0: any width).
fn length_buckets(
    order: &[usize],
    len: impl Fn(usize) -> usize,
    max_batch: usize,
    width: usize,
) -> Vec<&[usize]> {
    let mut out = Vec::new();
    let mut start = 0;
    while start < order.len() {
        let longest = len(order[start]);
        let mut end = start + 1;
        while end < order.len()
            && end - start < max_batch
            && (width == 0 || longest - len(order[end]) < width)
        {
            end += 1;
        }
        out.push(&order[start..end]);
        start = end;
    }
    out
}

/// Costs and statistics from per-row predictions (see [`decompose_trajectory`]).
fn redistribute_predictions(
    batch: &TrajectoryBatch,
    predictions: Vec<f32>,
    prior: f32,
    mode: ResidualMode,
    negative: NegativeCosts,
    placement: Placement,
    padding_efficiency: f64,
) -> Redistribution {
    let n = batch.num_episodes();
    let mut costs = vec![0.0f32; batch.len()];
    let mut residuals = Vec::with_capacity(n);
    let mut max_return_error = 0.0f64;
    for e in 0..n {
        let rows = batch.episode_starts[e]..batch.episode_starts[e + 1];
        let label = batch.episodes[e].label();
        let r = decompose_trajectory(
            &predictions[rows.clone()],
            label,
            prior,
            mode,
            &mut costs[rows.clone()],
        );
        if negative == NegativeCosts::ClipRescale {
            clip_rescale(label, &mut costs[rows.clone()]);
        }
        place(label, placement, &mut costs[rows.clone()]);
        residuals.push(r);
        let sum: f64 = costs[rows].iter().map(|&c| f64::from(c)).sum();
        max_return_error = max_return_error.max((sum - f64::from(label)).abs());
    }
    let negative = costs.iter().filter(|&&c| c < 0.0).count();
    let nf = n.max(1) as f64;
    Redistribution {
        negative_share: if costs.is_empty() {
            0.0
        } else {
            negative as f64 / costs.len() as f64
        },
        padding_efficiency,
        max_return_error,
        mean_abs_residual: residuals.iter().map(|r| r.abs()).sum::<f64>() / nf,
        last_step_mse: residuals.iter().map(|r| r * r).sum::<f64>() / nf,
        residuals,
        costs,
        predictions,
    }
}

fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<(), DecompError> {
    let text = serde_json::to_string_pretty(value).map_err(|source| DecompError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    std::fs::write(path, text).map_err(|source| DecompError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, DecompError> {
    let text = std::fs::read_to_string(path).map_err(|source| DecompError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| DecompError::Json {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::length_buckets;

    #[test]
    fn buckets_respect_size_and_width() {
        let lens = [40usize, 39, 33, 32, 20, 20, 20, 1];
        let order: Vec<usize> = (0..lens.len()).collect();
        let len = |e: usize| lens[e];
        let sizes = |b: Vec<&[usize]>| b.iter().map(|c| c.len()).collect::<Vec<_>>();
        assert_eq!(
            sizes(length_buckets(&order, len, 1024, 8)),
            vec![3, 1, 3, 1]
        );
        assert_eq!(sizes(length_buckets(&order, len, 2, 0)), vec![2, 2, 2, 2]);
        assert_eq!(sizes(length_buckets(&order, len, 1024, 0)), vec![8]);
        assert!(length_buckets(&[], len, 4, 8).is_empty());
    }
}
