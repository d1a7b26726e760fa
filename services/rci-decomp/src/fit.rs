//! Training the return decomposition model (RUDDER loss, ALGORITHMS.md §2).

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rci_core::TrajectoryBatch;
use serde::{Deserialize, Serialize};
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use crate::config::{ClassBalance, DecompConfig};
use crate::model::{self, FORMAT, ModelMeta, Net};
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
    // Each trajectory's aux term is the mean over its own real steps, so a long safe
    // trajectory does not outweigh a short (truncated) unsafe one beyond its class weight.
    let err = (preds - y.unsqueeze(1)).square() * mask;
    let per_seq =
        err.sum_dim_intlist(1, false, Kind::Float) / mask.sum_dim_intlist(1, false, Kind::Float);
    let aux = (w * per_seq).sum(Kind::Float) / &w_sum;
    let total = &main + aux_weight * &aux;
    (total, main, aux)
}

/// Fit the sequence model C^(x_0:t) on `batch` (labels C(tau) from the episode metadata).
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
    let meta = ModelMeta {
        format: FORMAT,
        obs_dim: batch.obs_dim,
        act_dim: batch.act_dim,
        input_dim: cfg.input_dim(batch.obs_dim, batch.act_dim),
        t_max,
        feature_mean,
        feature_std,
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
    let labels: Vec<f32> = batch.episodes.iter().map(|m| m.label()).collect();
    let weights = sequence_weights(&labels, cfg.class_balance);
    let mask_all = Tensor::arange(l_max, (Kind::Int64, Device::Cpu))
        .unsqueeze(0)
        .lt_tensor(
            &Tensor::from_slice(&lens.iter().map(|&l| l as i64).collect::<Vec<_>>()).unsqueeze(1),
        )
        .to_kind(Kind::Float)
        .to_device(device);
    let y_all = Tensor::from_slice(&labels).to_device(device);
    let w_all = Tensor::from_slice(&weights).to_device(device);
    let last_all = Tensor::from_slice(&lens.iter().map(|&l| l as i64 - 1).collect::<Vec<_>>())
        .to_device(device);

    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut order = all;
    for epoch in 1..=cfg.epochs {
        order.shuffle(&mut rng);
        let (mut loss_sum, mut main_sum, mut aux_sum, mut w_sum) = (0.0, 0.0, 0.0, 0.0);
        let mut ends = Vec::with_capacity(n);
        let mut end_labels = Vec::with_capacity(n);
        for chunk in order.chunks(cfg.batch_size) {
            let idx_i64: Vec<i64> = chunk.iter().map(|&e| e as i64).collect();
            let idx = Tensor::from_slice(&idx_i64).to_device(device);
            let l = chunk.iter().map(|&e| lens[e]).max().unwrap_or(1) as i64;
            let xb = x_all.index_select(0, &idx).narrow(1, 0, l);
            let mb = mask_all.index_select(0, &idx).narrow(1, 0, l);
            let yb = y_all.index_select(0, &idx);
            let wb = w_all.index_select(0, &idx);
            let lb = last_all.index_select(0, &idx);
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
            / n as f64;
        let p = FitProgress {
            epoch,
            epochs: cfg.epochs,
            loss: loss_sum / w_sum,
            main: main_sum / w_sum,
            aux: aux_sum / w_sum,
            last_step_mse,
            balanced_accuracy: balanced_accuracy(&ends, &end_labels),
        };
        tracing::debug!(
            epoch,
            loss = p.loss,
            main = p.main,
            aux = p.aux,
            bacc = p.balanced_accuracy,
            "decomp epoch"
        );
        progress(p);
    }
    Ok(ReturnDecomposer::from_parts(cfg.clone(), meta, vs, net))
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
        // aux: seq0 mean(0.25, 0) = 0.125, seq1 mean(0, 0, 0.25) = 1/12; mean = 0.1041667
        let want_aux = 0.5 * (0.125 + 0.25 / 3.0);
        assert!((aux.double_value(&[]) - want_aux).abs() < 1e-6);
        assert!((total.double_value(&[]) - (0.125 + 0.5 * want_aux)).abs() < 1e-6);
    }
}
