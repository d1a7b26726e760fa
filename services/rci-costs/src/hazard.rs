//! The Hazard baseline (docs/ALGORITHMS.md §3): two per-step classifiers over x_t = [s_t, a_t].
//!
//! * P1(s_t, a_t): probability that the pair belongs to an unsafe trajectory. Every kept step
//!   is a training example, labelled with its trajectory's stop label C(tau).
//! * P2(s_t, a_t): probability that the NEXT step (s_{t+1}, a_{t+1}) is the unsafe event.
//!   Precisely: in a stopped episode with stop index t* >= 1 the row t = t* - 1 has target 1;
//!   every other row has target 0, including the stop step t* itself (its successor is not in
//!   the data) and every row of an episode stopped at t* = 0 (no step precedes the event).
//!
//! The cost of a row is c_t = P1 + P2, in [0, 2].
//!
//! Each head is its own MLP (`layers` hidden ReLU layers of `hidden` units, one logit), trained
//! jointly with Adam on the sum of the two BCE losses over shuffled row minibatches. Class
//! balance: BCE with `pos_weight = N_neg / N_pos` per head (1 when a class is absent), so the
//! positives carry the same total weight as the negatives. Chosen over balanced sampling
//! because every epoch still visits every row once and the shuffle stays a plain permutation;
//! like any balancing it moves the probabilities towards a 0.5 prior (P2 in particular is far
//! above the true one-step event rate), which is fine for a cost whose scale the budget
//! percentile (§5) absorbs.
//!
//! Inputs are standardised with the training rows' mean and standard deviation. Weights are
//! drawn from a ChaCha stream seeded by the config (PyTorch's default bound 1/sqrt(fan_in)),
//! and minibatches are a seeded shuffle, so libtorch's global RNG is never used: a fit is
//! reproducible for a given seed and libtorch thread count.

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rci_core::TrajectoryBatch;
use serde::{Deserialize, Serialize};
use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Reduction, Tensor, nn};

use crate::CostError;

/// Hyperparameters of the Hazard classifiers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HazardConfig {
    /// Units per hidden layer. Default 64.
    pub hidden: usize,
    /// Hidden ReLU layers per head. Default 2.
    pub layers: usize,
    /// Adam learning rate. Default 1e-3.
    pub lr: f64,
    /// Passes over the rows. Default 5.
    pub epochs: usize,
    /// Rows per minibatch. Default 256.
    pub batch_size: usize,
    /// libtorch intra-op threads to set before fitting; `None` keeps the process setting.
    pub threads: Option<i32>,
}

impl Default for HazardConfig {
    fn default() -> Self {
        Self {
            hidden: 64,
            layers: 2,
            lr: 1e-3,
            epochs: 5,
            batch_size: 256,
            threads: None,
        }
    }
}

impl HazardConfig {
    fn check(&self) -> Result<(), CostError> {
        let bad = |m: &str| Err(CostError::Config(format!("hazard: {m}")));
        if self.hidden == 0 || self.batch_size == 0 {
            return bad("hidden and batch_size must be positive");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr must be positive");
        }
        if matches!(self.threads, Some(n) if n < 1) {
            return bad("threads must be at least 1");
        }
        Ok(())
    }
}

/// What the Hazard fit produced besides the costs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HazardOutput {
    /// P1 per row.
    pub p1: Vec<f32>,
    /// P2 per row.
    pub p2: Vec<f32>,
    /// Rows with P1 target 1 / with P2 target 1.
    pub p1_positives: usize,
    pub p2_positives: usize,
    /// Mean (weighted) BCE of each head over the last epoch's minibatches.
    pub p1_loss: f64,
    pub p2_loss: f64,
}

/// The P1 and P2 targets of every row (see the module docs).
pub fn hazard_targets(batch: &TrajectoryBatch) -> (Vec<f32>, Vec<f32>) {
    let mut y1 = vec![0.0f32; batch.len()];
    let mut y2 = vec![0.0f32; batch.len()];
    for ep in batch.iter_episodes() {
        let label = ep.meta.label();
        y1[ep.rows.clone()].fill(label);
        if let Some(s) = ep.meta.stop_index
            && s >= 1
        {
            let row = ep.rows.start + s as usize - 1;
            if row < ep.rows.end {
                y2[row] = 1.0;
            }
        }
    }
    (y1, y2)
}

struct Mlp {
    layers: Vec<(Tensor, Tensor)>,
}

impl Mlp {
    fn new(
        vs: &nn::VarStore,
        name: &str,
        dims: &[usize],
        rng: &mut ChaCha8Rng,
        device: Device,
    ) -> Self {
        let root = vs.root();
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let (fan_in, fan_out) = (w[0], w[1]);
                let k = 1.0 / (fan_in as f32).sqrt();
                let mut draw = |n: usize, shape: &[i64]| {
                    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-k..k)).collect();
                    Tensor::from_slice(&v).view(shape).to_device(device)
                };
                let wt = draw(fan_in * fan_out, &[fan_in as i64, fan_out as i64]);
                let bt = draw(fan_out, &[fan_out as i64]);
                (
                    root.var_copy(&format!("{name}_w{i}"), &wt),
                    root.var_copy(&format!("{name}_b{i}"), &bt),
                )
            })
            .collect();
        Self { layers }
    }

    /// Logits, shape [n].
    fn forward(&self, x: &Tensor) -> Tensor {
        let last = self.layers.len() - 1;
        let mut h = x.shallow_clone();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = h.matmul(w) + b;
            if i < last {
                h = h.relu();
            }
        }
        h.view([-1])
    }
}

fn pos_weight(y: &[f32]) -> f64 {
    let pos = y.iter().filter(|&&v| v > 0.5).count();
    let neg = y.len() - pos;
    if pos == 0 || neg == 0 {
        1.0
    } else {
        neg as f64 / pos as f64
    }
}

/// Standardised [s_t, a_t] features, row-major `len() x (obs_dim + act_dim)`.
fn features(batch: &TrajectoryBatch) -> (Vec<f32>, usize) {
    let (o, a) = (batch.obs_dim, batch.act_dim);
    let d = o + a;
    let n = batch.len();
    let mut x = Vec::with_capacity(n * d);
    for r in 0..n {
        x.extend_from_slice(&batch.observations[r * o..(r + 1) * o]);
        x.extend_from_slice(&batch.actions[r * a..(r + 1) * a]);
    }
    for j in 0..d {
        let mean = (0..n).map(|r| f64::from(x[r * d + j])).sum::<f64>() / n as f64;
        let var = (0..n)
            .map(|r| (f64::from(x[r * d + j]) - mean).powi(2))
            .sum::<f64>()
            / n as f64;
        let sd = if var.sqrt() > 1e-6 { var.sqrt() } else { 1.0 };
        for r in 0..n {
            x[r * d + j] = ((f64::from(x[r * d + j]) - mean) / sd) as f32;
        }
    }
    (x, d)
}

/// Fit both heads on `batch` and score every row. `progress(epoch, epochs)` after each epoch.
pub fn fit_hazard(
    batch: &TrajectoryBatch,
    cfg: &HazardConfig,
    seed: u64,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<HazardOutput, CostError> {
    cfg.check()?;
    let n = batch.len();
    if n == 0 {
        return Err(CostError::Empty);
    }
    if let Some(t) = cfg.threads {
        tch::set_num_threads(t);
    }
    let device = rci_nn::default_device();
    let (x, d) = features(batch);
    let (y1, y2) = hazard_targets(batch);
    let xt = Tensor::from_slice(&x)
        .view([n as i64, d as i64])
        .to_device(device);
    let y1t = Tensor::from_slice(&y1).to_device(device);
    let y2t = Tensor::from_slice(&y2).to_device(device);
    let pw1 = Tensor::from_slice(&[pos_weight(&y1) as f32]).to_device(device);
    let pw2 = Tensor::from_slice(&[pos_weight(&y2) as f32]).to_device(device);

    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4861_7a61_7264_0001);
    let vs = nn::VarStore::new(device);
    let mut dims = vec![d];
    dims.extend(std::iter::repeat_n(cfg.hidden, cfg.layers));
    dims.push(1);
    let head1 = Mlp::new(&vs, "p1", &dims, &mut rng, device);
    let head2 = Mlp::new(&vs, "p2", &dims, &mut rng, device);
    let mut opt = nn::Adam::default().build(&vs, cfg.lr)?;

    let bce = |logits: &Tensor, y: &Tensor, pw: &Tensor| {
        logits.binary_cross_entropy_with_logits::<&Tensor>(y, None, Some(pw), Reduction::Mean)
    };
    let mut order: Vec<i64> = (0..n as i64).collect();
    let (mut l1, mut l2) = (f64::NAN, f64::NAN);
    for epoch in 0..cfg.epochs {
        order.shuffle(&mut rng);
        let (mut s1, mut s2, mut rows) = (0.0, 0.0, 0usize);
        for chunk in order.chunks(cfg.batch_size) {
            let idx = Tensor::from_slice(chunk).to_device(device);
            let xb = xt.index_select(0, &idx);
            let loss1 = bce(&head1.forward(&xb), &y1t.index_select(0, &idx), &pw1);
            let loss2 = bce(&head2.forward(&xb), &y2t.index_select(0, &idx), &pw2);
            let loss = &loss1 + &loss2;
            opt.backward_step(&loss);
            let (a, b) = (loss1.double_value(&[]), loss2.double_value(&[]));
            if !(a.is_finite() && b.is_finite()) {
                return Err(CostError::NonFinite(epoch + 1));
            }
            s1 += a * chunk.len() as f64;
            s2 += b * chunk.len() as f64;
            rows += chunk.len();
        }
        l1 = s1 / rows as f64;
        l2 = s2 / rows as f64;
        progress(epoch + 1, cfg.epochs);
    }
    let (p1, p2) = tch::no_grad(|| -> Result<_, CostError> {
        let p1 = head1.forward(&xt).sigmoid().to_device(Device::Cpu);
        let p2 = head2.forward(&xt).sigmoid().to_device(Device::Cpu);
        Ok((
            Vec::<f32>::try_from(&p1.to_kind(Kind::Float))?,
            Vec::<f32>::try_from(&p2.to_kind(Kind::Float))?,
        ))
    })?;
    Ok(HazardOutput {
        p1,
        p2,
        p1_positives: y1.iter().filter(|&&v| v > 0.5).count(),
        p2_positives: y2.iter().filter(|&&v| v > 0.5).count(),
        p1_loss: l1,
        p2_loss: l2,
    })
}
