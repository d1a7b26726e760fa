//! The sequence model C^(x_0:t): per-step features, a recurrent cell, a linear head.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rci_core::TrajectoryBatch;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, RNN};
use tch::{Device, Kind, Tensor};

use crate::config::{CellKind, DecompConfig};

/// What the fitted model needs besides its weights and config: the feature layout and the
/// input standardisation learned from the training set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelMeta {
    /// Version of this layout, bumped when the saved format changes.
    pub format: u32,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Width of x_t.
    pub input_dim: usize,
    /// Divisor of the time feature: the longest training trajectory (at least 1).
    pub t_max: usize,
    /// Per-feature mean subtracted from x_t (zeros when normalisation is off).
    pub feature_mean: Vec<f32>,
    /// Per-feature standard deviation dividing x_t (ones when normalisation is off).
    pub feature_std: Vec<f32>,
    /// C^_{-1}, subtracted from step 0's prediction (see `PriorMode`); 0 in format-1 models.
    #[serde(default)]
    pub prior: f32,
    /// How the fit went: epochs, early stopping, held-out calibration. `None` in format-1
    /// models.
    #[serde(default)]
    pub fit: Option<FitSummary>,
}

/// What [`crate::fit`] measured, stored with the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitSummary {
    /// Epochs run (early stopping may end before `epochs`).
    pub epochs_run: usize,
    /// The epoch whose weights were kept (best validation loss; the last one without a split).
    pub best_epoch: usize,
    pub train_trajectories: usize,
    pub val_trajectories: usize,
    /// Unsafe share of the training trajectories.
    pub base_rate: f64,
    /// Calibration of the final prediction C^_T on the held-out trajectories (on the
    /// training ones when there is no split).
    pub calibration: Calibration,
}

/// Calibration and discrimination of C^_T against C(tau).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Whether these figures come from held-out trajectories.
    pub held_out: bool,
    pub trajectories: usize,
    /// Mean (C^_T - C)^2.
    pub brier: f64,
    /// Expected calibration error over 10 equal-width bins of C^_T clipped to [0, 1].
    pub ece: f64,
    /// Area under the ROC curve of C^_T (`None` when one class is absent).
    pub auc: Option<f64>,
    /// Mean C^_0 (the prediction from the first step alone) and the base rate it should
    /// be near if step 0 says little.
    pub mean_first_prediction: f64,
    pub base_rate: f64,
}

impl Calibration {
    pub fn of(last: &[f32], first: &[f32], labels: &[f32], held_out: bool) -> Self {
        let n = labels.len().max(1) as f64;
        let brier = last
            .iter()
            .zip(labels)
            .map(|(&p, &y)| f64::from(p - y).powi(2))
            .sum::<f64>()
            / n;
        let mut bins = [(0.0f64, 0.0f64, 0usize); 10];
        for (&p, &y) in last.iter().zip(labels) {
            let p = f64::from(p).clamp(0.0, 1.0);
            let b = ((p * 10.0) as usize).min(9);
            bins[b].0 += p;
            bins[b].1 += f64::from(y);
            bins[b].2 += 1;
        }
        let ece = bins
            .iter()
            .filter(|b| b.2 > 0)
            .map(|b| (b.0 - b.1).abs())
            .sum::<f64>()
            / n;
        let mean = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
        Self {
            held_out,
            trajectories: labels.len(),
            brier,
            ece,
            auc: auc(last, labels),
            mean_first_prediction: mean(first),
            base_rate: mean(labels),
        }
    }
}

/// ROC AUC by the rank statistic (ties count half); `None` when a class is absent.
pub fn auc(scores: &[f32], labels: &[f32]) -> Option<f64> {
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    let (mut rank_sum, mut pos) = (0.0f64, 0usize);
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && scores[idx[j + 1]] == scores[idx[i]] {
            j += 1;
        }
        let mid = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            if labels[k] > 0.5 {
                rank_sum += mid;
                pos += 1;
            }
        }
        i = j + 1;
    }
    let neg = scores.len() - pos;
    if pos == 0 || neg == 0 {
        return None;
    }
    Some((rank_sum - (pos * (pos + 1)) as f64 / 2.0) / (pos * neg) as f64)
}

pub(crate) const FORMAT: u32 = 2;

/// Raw (unnormalised) features of row `t` of an episode starting at `row0`, appended to `out`.
fn push_features(
    batch: &TrajectoryBatch,
    cfg: &DecompConfig,
    t_max: usize,
    row0: usize,
    t: usize,
    out: &mut Vec<f32>,
) {
    let (s, a) = (batch.obs_dim, batch.act_dim);
    let row = row0 + t;
    let obs = &batch.observations[row * s..(row + 1) * s];
    out.extend_from_slice(obs);
    out.extend_from_slice(&batch.actions[row * a..(row + 1) * a]);
    if cfg.state_delta {
        if t == 0 {
            out.extend(std::iter::repeat_n(0.0, s));
        } else {
            let prev = &batch.observations[(row - 1) * s..row * s];
            out.extend(obs.iter().zip(prev).map(|(x, p)| x - p));
        }
    }
    if cfg.time_feature {
        out.push(t as f32 / t_max as f32);
    }
}

/// Feature standardisation over every row of `batch` (two-pass, f64).
pub(crate) fn feature_stats(
    batch: &TrajectoryBatch,
    cfg: &DecompConfig,
    t_max: usize,
) -> (Vec<f32>, Vec<f32>) {
    let f = cfg.input_dim(batch.obs_dim, batch.act_dim);
    if !cfg.normalize_inputs || batch.is_empty() {
        return (vec![0.0; f], vec![1.0; f]);
    }
    let mut sum = vec![0.0f64; f];
    let mut sq = vec![0.0f64; f];
    let mut buf = Vec::with_capacity(f);
    for ep in 0..batch.num_episodes() {
        let rows = batch.episode_starts[ep]..batch.episode_starts[ep + 1];
        for t in 0..rows.len() {
            buf.clear();
            push_features(batch, cfg, t_max, rows.start, t, &mut buf);
            for (k, &x) in buf.iter().enumerate() {
                sum[k] += f64::from(x);
                sq[k] += f64::from(x) * f64::from(x);
            }
        }
    }
    let n = batch.len() as f64;
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    let std = sq
        .iter()
        .zip(&mean)
        .map(|(q, m)| {
            let var = (q / n - m * m).max(0.0);
            let sd = var.sqrt();
            if sd < 1e-6 { 1.0 } else { sd as f32 }
        })
        .collect();
    (mean.iter().map(|&m| m as f32).collect(), std)
}

/// Padded, standardised inputs of the given episodes: `[B, L, F]` with L the longest of
/// them, zeros past each sequence's end. Returns the tensor (on `device`) and the lengths.
pub(crate) fn padded_inputs(
    batch: &TrajectoryBatch,
    cfg: &DecompConfig,
    meta: &ModelMeta,
    episodes: &[usize],
    device: Device,
) -> (Tensor, Vec<usize>) {
    let f = meta.input_dim;
    let lens: Vec<usize> = episodes
        .iter()
        .map(|&e| batch.episode_starts[e + 1] - batch.episode_starts[e])
        .collect();
    let l = lens.iter().copied().max().unwrap_or(0).max(1);
    let mut data = Vec::with_capacity(episodes.len() * l * f);
    for (&e, &len) in episodes.iter().zip(&lens) {
        let row0 = batch.episode_starts[e];
        for t in 0..len {
            let start = data.len();
            push_features(batch, cfg, meta.t_max, row0, t, &mut data);
            for (k, x) in data[start..].iter_mut().enumerate() {
                *x = (*x - meta.feature_mean[k]) / meta.feature_std[k];
            }
        }
        data.extend(std::iter::repeat_n(0.0, (l - len) * f));
    }
    let x = Tensor::from_slice(&data)
        .view([episodes.len() as i64, l as i64, f as i64])
        .to_device(device);
    (x, lens)
}

/// RUDDER's reduced LSTM cell (see [`CellKind::Rudder`]).
#[derive(Debug)]
pub(crate) struct RudderCell {
    w_ci: Tensor,
    b_ci: Tensor,
    w_ig: Tensor,
    b_ig: Tensor,
}

impl RudderCell {
    fn new(p: nn::Path, input: i64, hidden: i64) -> Self {
        let z = nn::Init::Const(0.0);
        Self {
            w_ci: p.var("w_ci", &[hidden, input], z),
            b_ci: p.var("b_ci", &[hidden], z),
            w_ig: p.var("w_ig", &[hidden, hidden], z),
            b_ig: p.var("b_ig", &[hidden], z),
        }
    }

    /// `[B, L, F]` -> `[B, L, H]`.
    fn forward(&self, x: &Tensor) -> Tensor {
        let (b, l) = (x.size()[0], x.size()[1]);
        let h_dim = self.w_ci.size()[0];
        // The cell input depends on x only: one matmul for every step.
        let z = x.matmul(&self.w_ci.tr()).g_add(&self.b_ci).tanh();
        let mut c = Tensor::zeros([b, h_dim], (x.kind(), x.device()));
        let mut outs = Vec::with_capacity(l as usize);
        for t in 0..l {
            let i = c.matmul(&self.w_ig.tr()).g_add(&self.b_ig).sigmoid();
            c = &c + i * z.select(1, t);
            outs.push(c.shallow_clone());
        }
        Tensor::stack(&outs, 1)
    }
}

#[derive(Debug)]
pub(crate) enum Cell {
    Lstm(nn::LSTM),
    Rudder(RudderCell),
}

/// Recurrent layer plus linear head.
#[derive(Debug)]
pub(crate) struct Net {
    cell: Cell,
    head: nn::Linear,
}

impl Net {
    /// Build the network's variables in `vs` (all zero; see [`init_weights`]).
    pub(crate) fn new(vs: &nn::VarStore, kind: CellKind, input: i64, hidden: i64) -> Self {
        let root = vs.root();
        let cell = match kind {
            CellKind::Lstm => Cell::Lstm(nn::lstm(
                &root / "lstm",
                input,
                hidden,
                nn::RNNConfig {
                    w_ih_init: nn::Init::Const(0.0),
                    w_hh_init: nn::Init::Const(0.0),
                    ..Default::default()
                },
            )),
            CellKind::Rudder => Cell::Rudder(RudderCell::new(&root / "rudder", input, hidden)),
        };
        let head = nn::linear(
            &root / "head",
            hidden,
            1,
            nn::LinearConfig {
                ws_init: nn::Init::Const(0.0),
                bs_init: Some(nn::Init::Const(0.0)),
                bias: true,
            },
        );
        Self { cell, head }
    }

    /// Predictions C^_t for every position: `[B, L, F]` -> `[B, L]`. The model is causal,
    /// so the prediction at a real step never depends on the padding after it.
    pub(crate) fn forward(&self, x: &Tensor) -> Tensor {
        let h = match &self.cell {
            Cell::Lstm(l) => l.seq(x).0,
            Cell::Rudder(r) => r.forward(x),
        };
        self.head.forward(&h).squeeze_dim(-1)
    }
}

/// Seeded initialisation of every variable, from our own generator (not libtorch's global
/// one, so concurrent fits in one process cannot disturb each other). LSTM and head follow
/// PyTorch's defaults, U(-1/sqrt(H), 1/sqrt(H)); the RUDDER cell follows RUDDER's example
/// code: weights N(0, 0.1), cell-input bias N(0, 1), and a negative input-gate bias,
/// N(-1, 1) here (RUDDER uses -3 to -5 for sequences of thousands of steps so the
/// accumulating cell does not saturate; for our 40-50 steps -3 learns visibly slower).
pub(crate) fn init_weights(vs: &nn::VarStore, hidden: usize, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5275_6464_6572_0001);
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let k = 1.0 / (hidden as f32).sqrt();
    tch::no_grad(|| {
        for (name, mut var) in vars {
            let n = var.numel();
            let values: Vec<f32> = if name.starts_with("rudder.") {
                let (mean, sd) = match name.as_str() {
                    "rudder.b_ig" => (-1.0, 1.0),
                    "rudder.b_ci" => (0.0, 1.0),
                    _ => (0.0, 0.1),
                };
                let d = Normal::new(mean, sd).expect("valid normal");
                (0..n).map(|_| d.sample(&mut rng)).collect()
            } else {
                (0..n).map(|_| rng.random_range(-k..k)).collect()
            };
            let src = Tensor::from_slice(&values)
                .view(var.size().as_slice())
                .to_kind(Kind::Float)
                .to_device(var.device());
            var.copy_(&src);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calibration_survives_a_one_class_set_and_json() {
        let c = Calibration::of(&[0.2, 0.1], &[0.3, 0.3], &[0.0, 0.0], true);
        assert_eq!(c.auc, None);
        let back: Calibration = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        assert_eq!(auc(&[0.1, 0.9, 0.5], &[0.0, 1.0, 1.0]), Some(1.0));
        assert_eq!(auc(&[0.5, 0.5], &[0.0, 1.0]), Some(0.5));
    }
}
