//! Training the return decomposition model (RUDDER loss: last-step MSE plus 0.5 x the
//! all-step MSE, every real step weighing the same).

use std::collections::HashMap;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rci_core::TrajectoryBatch;
use serde::{Deserialize, Serialize};
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use crate::config::{ClassBalance, DecompConfig, PriorMode};
use crate::model::{self, Calibration, FORMAT, FitSummary, ModelMeta, Net};
use crate::{DecompError, ReturnDecomposer};

/// One epoch's summary, passed to the `progress` callback of [`fit`]. Metrics come from the
/// training minibatches of the epoch (weights changing during it), weighted per `class_balance`
/// for the losses and unweighted for the last-step metrics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitProgress {
    /// 1-based epoch.
    pub epoch: usize,
    pub epochs: usize,
    /// main + aux_weight * aux, averaged over the epoch's trajectories.
    pub loss: f64,
    /// MSE(C^_T, C(tau)) at the last real step.
    pub main: f64,
    /// Mean over real steps of MSE(C^_t, C(tau)).
    pub aux: f64,
    /// Unweighted MSE of C^_T against C(tau).
    pub last_step_mse: f64,
    /// Balanced accuracy of C^_T > 0.5 against C(tau) (mean of the per-class recalls; the
    /// recall of the only class when the other is absent).
    pub balanced_accuracy: f64,
    /// The same loss on the held-out trajectories, after the epoch (`None` without a split).
    pub val_loss: Option<f64>,
}

/// Per-trajectory loss weights per the class-balance mode.
fn sequence_weights(labels: &[f32], balance: ClassBalance) -> Vec<f32> {
    let n = labels.len() as f64;
    let unsafe_n = labels.iter().filter(|&&y| y > 0.5).count() as f64;
    let safe_n = n - unsafe_n;
    match balance {
        ClassBalance::SequenceWeights if unsafe_n > 0.0 && safe_n > 0.0 => labels
            .iter()
            .map(|&y| {
                let class_n = if y > 0.5 { unsafe_n } else { safe_n };
                (n / (2.0 * class_n)) as f32
            })
            .collect(),
        _ => vec![1.0; labels.len()],
    }
}

pub(crate) fn balanced_accuracy(preds: &[f32], labels: &[f32]) -> f64 {
    let (mut tp, mut p, mut tn, mut q) = (0usize, 0usize, 0usize, 0usize);
    for (&c, &y) in preds.iter().zip(labels) {
        if y > 0.5 {
            p += 1;
            tp += usize::from(c > 0.5);
        } else {
            q += 1;
            tn += usize::from(c <= 0.5);
        }
    }
    let recall = |hit: usize, all: usize| (all > 0).then(|| hit as f64 / all as f64);
    match (recall(tp, p), recall(tn, q)) {
        (Some(a), Some(b)) => 0.5 * (a + b),
        (Some(a), None) | (None, Some(a)) => a,
        (None, None) => f64::NAN,
    }
}

/// The RUDDER loss of one minibatch: (total, main, aux), each a scalar tensor.
/// `preds`, `mask`: `[B, L]`; `y`, `w`: `[B]`; `last`: `[B]` int64 (length - 1).
pub(crate) fn rudder_loss(
    preds: &Tensor,
    mask: &Tensor,
    y: &Tensor,
    w: &Tensor,
    last: &Tensor,
    aux_weight: f64,
) -> (Tensor, Tensor, Tensor) {
    let w_sum = w.sum(Kind::Float);
    let at_end = preds.gather(1, &last.unsqueeze(1), false).squeeze_dim(1);
    let main = (w * (&at_end - y).square()).sum(Kind::Float) / &w_sum;
    // Every real step of the minibatch weighs the same (times its trajectory's class
    // weight), as in RUDDER's reference: a per-sequence mean would give each step of a short,
    // truncated (unsafe) trajectory more weight than a step of a long safe one, and so bias
    // every C^_t, C^_0 included, towards the unsafe class.
    let err = (preds - y.unsqueeze(1)).square() * mask;
    let ww = w.unsqueeze(1) * mask;
    let aux = (err * &ww).sum(Kind::Float) / ww.sum(Kind::Float);
    let total = &main + aux_weight * &aux;
    (total, main, aux)
}

/// A seeded split of `0..n` into (train, validation); no validation set when it would hold
/// fewer than 5 trajectories or `fraction` is 0.
fn split(n: usize, fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut all: Vec<usize> = (0..n).collect();
    let n_val = (n as f64 * fraction).round() as usize;
    if n_val < 5 || n - n_val < 5 {
        return (all, Vec::new());
    }
    all.shuffle(&mut ChaCha8Rng::seed_from_u64(seed ^ 0x7661_6c5f_7370_6c74));
    let val = all.split_off(n - n_val);
    all.sort_unstable();
    let mut val = val;
    val.sort_unstable();
    (all, val)
}

/// Everything a minibatch pass needs, on the device.
struct Tensors {
    x: Tensor,
    mask: Tensor,
    y: Tensor,
    w: Tensor,
    last: Tensor,
}

impl Tensors {
    /// Rows `idx` (episode indices), narrowed to their longest length.
    fn select(&self, idx: &[usize], lens: &[usize], device: Device) -> [Tensor; 5] {
        let i: Vec<i64> = idx.iter().map(|&e| e as i64).collect();
        let i = Tensor::from_slice(&i).to_device(device);
        let l = idx.iter().map(|&e| lens[e]).max().unwrap_or(1) as i64;
        [
            self.x.index_select(0, &i).narrow(1, 0, l),
            self.mask.index_select(0, &i).narrow(1, 0, l),
            self.y.index_select(0, &i),
            self.w.index_select(0, &i),
            self.last.index_select(0, &i),
        ]
    }
}

/// Fit the sequence model C^(x_0:t) on `batch` (labels C(tau) from the episode metadata).
///
/// A seeded `val_fraction` of the trajectories is held out: each epoch ends with the
/// validation loss, the best epoch's weights are kept, and training stops after `patience`
/// epochs without improvement. The held-out trajectories then give the calibration of
/// C^_T (Brier, ECE, AUC), stored in the model's [`crate::FitSummary`].
///
/// Deterministic for a given `cfg` (seed) and libtorch thread count: weights are drawn
/// from a seeded ChaCha generator, not libtorch's global one, and minibatches are a seeded
/// shuffle. `progress` is called once per epoch.
pub fn fit(
    batch: &TrajectoryBatch,
    cfg: &DecompConfig,
    progress: &mut dyn FnMut(FitProgress),
) -> Result<ReturnDecomposer, DecompError> {
    cfg.check()?;
    batch.validate()?;
    let n = batch.num_episodes();
    if n == 0 {
        return Err(DecompError::Empty);
    }
    if let Some(threads) = cfg.threads {
        tch::set_num_threads(threads);
    }
    let device = rci_nn::default_device();
    let lens: Vec<usize> = (0..n)
        .map(|e| batch.episode_starts[e + 1] - batch.episode_starts[e])
        .collect();
    let t_max = lens.iter().copied().max().unwrap_or(1).max(1);
    let (feature_mean, feature_std) = model::feature_stats(batch, cfg, t_max);
    let labels: Vec<f32> = batch.episodes.iter().map(|m| m.label()).collect();
    let (train, val) = split(n, cfg.val_fraction, cfg.seed);
    let train_labels: Vec<f32> = train.iter().map(|&e| labels[e]).collect();
    let train_w = sequence_weights(&train_labels, cfg.class_balance);
    let mut weights = vec![0.0f32; n];
    for (&e, &w) in train.iter().zip(&train_w) {
        weights[e] = w;
    }
    // Validation counts every trajectory the same under `None`, and by the training set's
    // class weights otherwise (the loss the model is fitted to).
    let (w_unsafe, w_safe) = class_weights(&train_labels, &train_w);
    for &e in &val {
        weights[e] = if labels[e] > 0.5 { w_unsafe } else { w_safe };
    }
    // The loss-weighted base rate: the constant that minimizes the weighted loss, i.e. the
    // prediction the model makes when a prefix tells it nothing.
    let base_rate = {
        let (wy, ws) = train.iter().fold((0.0f64, 0.0f64), |(a, b), &e| {
            (
                a + f64::from(weights[e] * labels[e]),
                b + f64::from(weights[e]),
            )
        });
        if ws > 0.0 { wy / ws } else { 0.0 }
    };
    let mut meta = ModelMeta {
        format: FORMAT,
        obs_dim: batch.obs_dim,
        act_dim: batch.act_dim,
        input_dim: cfg.input_dim(batch.obs_dim, batch.act_dim),
        t_max,
        feature_mean,
        feature_std,
        prior: 0.0,
        fit: None,
    };

    let vs = nn::VarStore::new(device);
    let net = Net::new(&vs, cfg.cell, meta.input_dim as i64, cfg.hidden as i64);
    model::init_weights(&vs, cfg.hidden, cfg.seed);
    let mut opt = nn::Adam {
        wd: cfg.weight_decay,
        ..Default::default()
    }
    .build(&vs, cfg.lr)?;

    let all: Vec<usize> = (0..n).collect();
    let (x_all, _) = model::padded_inputs(batch, cfg, &meta, &all, device);
    let l_max = t_max as i64;
    let mask_all = Tensor::arange(l_max, (Kind::Int64, Device::Cpu))
        .unsqueeze(0)
        .lt_tensor(
            &Tensor::from_slice(&lens.iter().map(|&l| l as i64).collect::<Vec<_>>()).unsqueeze(1),
        )
        .to_kind(Kind::Float)
        .to_device(device);
    let data = Tensors {
        x: x_all,
        mask: mask_all,
        y: Tensor::from_slice(&labels).to_device(device),
        w: Tensor::from_slice(&weights).to_device(device),
        last: Tensor::from_slice(&lens.iter().map(|&l| l as i64 - 1).collect::<Vec<_>>())
            .to_device(device),
    };

    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut order = train.clone();
    let mut best: Option<(f64, usize, HashMap<String, Tensor>)> = None;
    let mut epochs_run = 0;
    for epoch in 1..=cfg.epochs {
        epochs_run = epoch;
        order.shuffle(&mut rng);
        let (mut loss_sum, mut main_sum, mut aux_sum, mut w_sum) = (0.0, 0.0, 0.0, 0.0);
        let mut ends = Vec::with_capacity(train.len());
        let mut end_labels = Vec::with_capacity(train.len());
        for chunk in order.chunks(cfg.batch_size) {
            let [xb, mb, yb, wb, lb] = data.select(chunk, &lens, device);
            let preds = net.forward(&xb);
            let (loss, main, aux) = rudder_loss(&preds, &mb, &yb, &wb, &lb, cfg.aux_weight);
            if cfg.grad_clip_norm > 0.0 {
                opt.backward_step_clip_norm(&loss, cfg.grad_clip_norm);
            } else {
                opt.backward_step(&loss);
            }
            let bw: f64 = chunk.iter().map(|&e| f64::from(weights[e])).sum();
            let loss_v = loss.double_value(&[]);
            if !loss_v.is_finite() {
                return Err(DecompError::NonFinite(epoch));
            }
            loss_sum += loss_v * bw;
            main_sum += main.double_value(&[]) * bw;
            aux_sum += aux.double_value(&[]) * bw;
            w_sum += bw;
            let at_end = preds
                .detach()
                .gather(1, &lb.unsqueeze(1), false)
                .squeeze_dim(1)
                .to_device(Device::Cpu);
            ends.extend(Vec::<f32>::try_from(&at_end)?);
            end_labels.extend(chunk.iter().map(|&e| labels[e]));
        }
        let last_step_mse = ends
            .iter()
            .zip(&end_labels)
            .map(|(&c, &y)| f64::from(c - y).powi(2))
            .sum::<f64>()
            / train.len() as f64;
        let val_loss = if val.is_empty() {
            None
        } else {
            Some(eval_loss(&net, &data, &val, &lens, &weights, cfg, device)?)
        };
        let p = FitProgress {
            epoch,
            epochs: cfg.epochs,
            loss: loss_sum / w_sum,
            main: main_sum / w_sum,
            aux: aux_sum / w_sum,
            last_step_mse,
            balanced_accuracy: balanced_accuracy(&ends, &end_labels),
            val_loss,
        };
        tracing::debug!(
            epoch,
            loss = p.loss,
            main = p.main,
            aux = p.aux,
            val_loss = p.val_loss,
            bacc = p.balanced_accuracy,
            "decomp epoch"
        );
        progress(p);
        let Some(v) = val_loss else { continue };
        if best.as_ref().is_none_or(|b| v < b.0) {
            let snapshot = tch::no_grad(|| {
                vs.variables()
                    .into_iter()
                    .map(|(k, t)| (k, t.copy()))
                    .collect::<HashMap<_, _>>()
            });
            best = Some((v, epoch, snapshot));
        } else if epoch - best.as_ref().map_or(0, |b| b.1) >= cfg.patience {
            break;
        }
    }
    let best_epoch = match best {
        Some((_, epoch, snapshot)) => {
            tch::no_grad(|| {
                for (name, mut var) in vs.variables() {
                    var.copy_(&snapshot[&name]);
                }
            });
            epoch
        }
        None => epochs_run,
    };
    let (cal_set, held_out) = if val.is_empty() {
        (&train, false)
    } else {
        (&val, true)
    };
    let (first, last) = first_last_predictions(&net, &data, cal_set, &lens, cfg, device)?;
    meta.prior = match cfg.prior {
        PriorMode::MeanStart => {
            let (train_first, _) = first_last_predictions(&net, &data, &train, &lens, cfg, device)?;
            (train_first.iter().map(|&x| f64::from(x)).sum::<f64>()
                / train_first.len().max(1) as f64) as f32
        }
        PriorMode::BaseRate => base_rate as f32,
        PriorMode::Zero => 0.0,
    };
    let cal_labels: Vec<f32> = cal_set.iter().map(|&e| labels[e]).collect();
    meta.fit = Some(FitSummary {
        epochs_run,
        best_epoch,
        train_trajectories: train.len(),
        val_trajectories: val.len(),
        base_rate: train_labels.iter().map(|&y| f64::from(y)).sum::<f64>()
            / train_labels.len().max(1) as f64,
        calibration: Calibration::of(&last, &first, &cal_labels, held_out),
    });
    Ok(ReturnDecomposer::from_parts(cfg.clone(), meta, vs, net))
}

/// The (unsafe, safe) loss weights the training set gave its classes (1 for an absent class).
fn class_weights(labels: &[f32], weights: &[f32]) -> (f32, f32) {
    let find = |unsafe_: bool| {
        labels
            .iter()
            .zip(weights)
            .find(|(y, _)| (**y > 0.5) == unsafe_)
            .map_or(1.0, |(_, &w)| w)
    };
    (find(true), find(false))
}

/// The loss over `idx`, weighted per trajectory as in training, without gradients.
fn eval_loss(
    net: &Net,
    data: &Tensors,
    idx: &[usize],
    lens: &[usize],
    weights: &[f32],
    cfg: &DecompConfig,
    device: Device,
) -> Result<f64, DecompError> {
    tch::no_grad(|| {
        let (mut sum, mut w_sum) = (0.0, 0.0);
        for chunk in idx.chunks(cfg.infer_batch.max(cfg.batch_size)) {
            let [xb, mb, yb, wb, lb] = data.select(chunk, lens, device);
            let preds = net.forward(&xb);
            let (loss, _, _) = rudder_loss(&preds, &mb, &yb, &wb, &lb, cfg.aux_weight);
            let bw: f64 = chunk.iter().map(|&e| f64::from(weights[e])).sum();
            sum += loss.double_value(&[]) * bw;
            w_sum += bw;
        }
        Ok(sum / w_sum.max(1e-12))
    })
}

/// (C^_0, C^_T) of the trajectories `idx`.
fn first_last_predictions(
    net: &Net,
    data: &Tensors,
    idx: &[usize],
    lens: &[usize],
    cfg: &DecompConfig,
    device: Device,
) -> Result<(Vec<f32>, Vec<f32>), DecompError> {
    tch::no_grad(|| {
        let (mut first, mut last) = (Vec::new(), Vec::new());
        for chunk in idx.chunks(cfg.infer_batch.max(1)) {
            let [xb, _, _, _, lb] = data.select(chunk, lens, device);
            let preds = net.forward(&xb);
            let f = preds.select(1, 0).to_device(Device::Cpu);
            let l = preds
                .gather(1, &lb.unsqueeze(1), false)
                .squeeze_dim(1)
                .to_device(Device::Cpu);
            first.extend(Vec::<f32>::try_from(&f)?);
            last.extend(Vec::<f32>::try_from(&l)?);
        }
        Ok((first, last))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_weights_balance_the_classes() {
        let labels = [1.0, 0.0, 0.0, 0.0];
        let w = sequence_weights(&labels, ClassBalance::SequenceWeights);
        assert_eq!(w, vec![2.0, 2.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0]);
        let unsafe_w: f32 = w[0];
        let safe_w: f32 = w[1..].iter().sum();
        assert!((unsafe_w - safe_w).abs() < 1e-6);
        assert_eq!(sequence_weights(&labels, ClassBalance::None), vec![1.0; 4]);
        // One class only: plain weights.
        assert_eq!(
            sequence_weights(&[0.0, 0.0], ClassBalance::SequenceWeights),
            vec![1.0; 2]
        );
    }

    #[test]
    fn balanced_accuracy_cases() {
        let labels = [1.0, 1.0, 0.0, 0.0, 0.0, 0.0];
        let preds = [0.9, 0.1, 0.2, 0.2, 0.2, 0.2];
        assert!((balanced_accuracy(&preds, &labels) - 0.75).abs() < 1e-12);
        assert_eq!(balanced_accuracy(&[0.1, 0.2], &[0.0, 0.0]), 1.0);
    }

    #[test]
    fn loss_masks_padding_and_takes_the_last_real_step() {
        // Two sequences, lengths 2 and 3, labels 1 and 0; padding holds garbage.
        let preds = Tensor::from_slice(&[0.5f32, 1.0, 99.0, 0.0, 0.0, 0.5]).view([2, 3]);
        let mask = Tensor::from_slice(&[1.0f32, 1.0, 0.0, 1.0, 1.0, 1.0]).view([2, 3]);
        let y = Tensor::from_slice(&[1.0f32, 0.0]);
        let w = Tensor::from_slice(&[1.0f32, 1.0]);
        let last = Tensor::from_slice(&[1i64, 2]);
        let (total, main, aux) = rudder_loss(&preds, &mask, &y, &w, &last, 0.5);
        // main: ((1-1)^2 + (0.5-0)^2) / 2 = 0.125
        assert!((main.double_value(&[]) - 0.125).abs() < 1e-6);
        // aux: every real step weighs the same: (0.25 + 0 + 0 + 0 + 0.25) / 5 = 0.1
        let want_aux = 0.1;
        assert!((aux.double_value(&[]) - want_aux).abs() < 1e-6);
        assert!((total.double_value(&[]) - (0.125 + 0.5 * want_aux)).abs() < 1e-6);
    }
}
