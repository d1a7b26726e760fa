//! Hyperparameters of the return decomposition, in one struct (docs/ALGORITHMS.md §2).

use serde::{Deserialize, Serialize};

/// The recurrent cell of the sequence model C^(x_0:t).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CellKind {
    /// libtorch's fused LSTM (`tch::nn::lstm`): forget, input and output gates, all fed by
    /// the input and the recurrent state. The default.
    #[default]
    Lstm,
    /// RUDDER's reference cell: no forget gate and no output gate; the cell input sees only
    /// x_t (z_t = tanh(W x_t + b)), the input gate sees only h_{t-1}
    /// (i_t = sigmoid(R h_{t-1} + b_i)), c_t = c_{t-1} + i_t * z_t and h_t = c_t. Without a
    /// forget gate the cell can only accumulate evidence, which makes the prediction
    /// monotone in what it has seen: a natural fit for "blame" that never goes away.
    Rudder,
}

/// Where the prediction error C(tau) - C^_T goes, so that the costs sum to C(tau).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResidualMode {
    /// Added to the last step ("folded at the end", paper §5). The default.
    #[default]
    FoldEnd,
    /// Spread evenly over all steps of the trajectory (RUDDER tutorial's alternative).
    Uniform,
}

/// What happens to negative per-step costs after the redistribution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NegativeCosts {
    /// Kept as they are (the spec: "costs can be negative: keep them"). The default. A safe
    /// trajectory's costs then sum to 0 through positive and negative steps.
    #[default]
    Keep,
    /// An ablation: per trajectory, negative costs become 0 and the positive ones are scaled
    /// so that the sum is still C(tau). A safe trajectory (C = 0) then costs 0 on every step,
    /// as under Sparse; an unsafe one keeps RCI's placement of the blame. If no step is
    /// positive, the label goes to the last step, as Sparse puts it. Return equivalence holds.
    ClipRescale,
}

/// An ablation of where a stopped trajectory's cost sits, applied after [`NegativeCosts`] to
/// trajectories with C(tau) > 0 only (safe ones keep their costs). It tests whether RCI's
/// placement of the blame, rather than its amount, decides what the constrained policy learns:
/// each variant keeps RCI's own per-step shape inside a window and moves nothing new in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Placement {
    /// The costs as redistributed. The default (the spec).
    #[default]
    AsFitted,
    /// Only the last `n` steps (t* - n + 1 ..= t*, the stop's own step last) keep their
    /// positive costs, scaled to sum to C(tau); every other step costs 0. `n = 1` is Sparse.
    LastSteps(usize),
    /// The complement: the last `n` steps cost 0 and the earlier ones keep their positive
    /// costs, scaled to sum to C(tau) (if none is positive, the label goes to the step just
    /// before the window; to step 0 if the trajectory is no longer than `n`).
    BeforeLastSteps(usize),
}

/// How unsafe and safe trajectories are weighted in the loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClassBalance {
    /// Every trajectory counts the same: C^ stays a calibrated estimate of P(C = 1 | prefix),
    /// which is what the redistribution needs (c~_t is a difference of probabilities). The
    /// default: stop-labeled datasets here are 10-70% unsafe, far from the imbalance that
    /// would starve the minority class, and any reweighting moves the base rate the
    /// prior [`PriorMode::BaseRate`] subtracts.
    #[default]
    None,
    /// Per-sequence loss weights N / (2 N_class), so that the unsafe and the safe class carry
    /// equal total weight. For heavily imbalanced data; it biases C^ towards 0.5 (so the
    /// held-out calibration report shows it), and the prior becomes 0.5 accordingly.
    SequenceWeights,
}

/// What C^_{-1}, the prediction before the first step, is. It decides what step 0 is
/// charged: c~_0 = C^_0 - C^_{-1}.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PriorMode {
    /// C^_{-1} = the mean of C^_0 over the training trajectories, the fitted model's own
    /// prediction before it has seen which start it is in: step 0 is charged only what its
    /// start (s_0, a_0) adds to or takes from the average start, so the step-0 costs average
    /// to zero, and the prior itself, which no action caused, goes where the residual goes
    /// (the last step under `FoldEnd`). The default. Without it c~_0 = C^_0 takes most of
    /// the label on data where the start already says which behaviour policy is driving.
    /// Preferred over the base rate because the per-step auxiliary loss fits C^_t of a
    /// prefix that has seen nothing yet to the step-weighted label mean, which on
    /// stop-truncated data (unsafe trajectories are short) lies below the trajectory base
    /// rate; subtracting the base rate would charge every step 0 a negative cost.
    #[default]
    MeanStart,
    /// C^_{-1} = the training set's (loss-weighted) base rate.
    BaseRate,
    /// C^_{-1} = 0, the paper's convention (§4): step 0 carries C^_0 in full.
    Zero,
}

/// Configuration of [`crate::fit`] and of the fitted [`crate::ReturnDecomposer`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DecompConfig {
    /// Units of the recurrent layer. Reference: 64 (RUDDER uses 16-64).
    pub hidden: usize,
    /// Recurrent cell. Reference: `Lstm` (tch's LSTM); `Rudder` is RUDDER's reduced cell.
    pub cell: CellKind,
    /// Append the state delta s_t - s_{t-1} (zero at t = 0) to x_t = [s_t, a_t], as in
    /// RUDDER's demonstration code. Reference: true.
    pub state_delta: bool,
    /// Append the time feature t / T_max (T_max: the longest trajectory seen by `fit`), as
    /// RUDDER's demonstration code does. Reference: false here. On stop-truncated data a
    /// late step is itself evidence of safety, so with the feature C^_t of safe
    /// trajectories falls with t and turns the clock into negative costs that a Markov
    /// cost critic cannot explain.
    pub time_feature: bool,
    /// Standardise every input feature with the training set's mean and standard deviation
    /// (stored with the model). Reference: true.
    pub normalize_inputs: bool,
    /// Adam learning rate. Reference: 1e-3.
    pub lr: f64,
    /// Adam (L2) weight decay. Reference: 1e-5.
    pub weight_decay: f64,
    /// Gradient clipping by global norm; 0 disables it. Reference: 1.0.
    pub grad_clip_norm: f64,
    /// Most passes over the training trajectories; early stopping usually ends sooner.
    /// Reference: 100 (about 1,600 updates on a 1,000-trajectory dataset with minibatches of
    /// 64).
    pub epochs: usize,
    /// Share of trajectories held out (seeded split) for early stopping and the calibration
    /// report; 0 trains on everything for exactly `epochs`. Reference: 0.2.
    pub val_fraction: f64,
    /// Stop after this many epochs without a better validation loss, keeping the best
    /// weights. Reference: 8.
    pub patience: usize,
    /// Trajectories per training minibatch (padded to the longest one in it). Reference: 64.
    pub batch_size: usize,
    /// Weight of the auxiliary loss (every step predicts C(tau), averaged over all real
    /// steps of the minibatch, each step weighing the same, as RUDDER's reference does).
    /// Reference: 0.5 (RUDDER).
    pub aux_weight: f64,
    /// Class-imbalance handling. Reference: `None` (see its doc for why).
    pub class_balance: ClassBalance,
    /// C^_{-1}. Reference: `MeanStart` (see its doc).
    pub prior: PriorMode,
    /// Seed of weight initialisation and minibatch shuffling. Reference: 0.
    pub seed: u64,
    /// libtorch intra-op threads to set before fitting; `None` keeps the process setting.
    /// A fit is bitwise reproducible for a given seed and thread count. Reference: `None`.
    pub threads: Option<i32>,
    /// Where the residual C(tau) - C^_T goes. Reference: `FoldEnd` (paper §5).
    pub residual: ResidualMode,
    /// Negative costs: kept, or clipped with the label rescaled. Reference: `Keep`.
    pub negative: NegativeCosts,
    /// Where a stopped trajectory's cost may sit (an ablation). Reference: `AsFitted`.
    pub placement: Placement,
    /// Most trajectories per inference minibatch in `redistribute` (sorted by length first
    /// so a minibatch holds similar lengths). Reference: 1024.
    pub infer_batch: usize,
    /// Length bucketing of `redistribute`: a minibatch only holds trajectories at most this
    /// many steps shorter than its longest one (0: no limit, only `infer_batch`). Keeps
    /// padding low when a dataset has fewer trajectories than `infer_batch`. Reference: 8.
    pub bucket_width: usize,
}

impl Default for DecompConfig {
    fn default() -> Self {
        Self {
            hidden: 64,
            cell: CellKind::Lstm,
            state_delta: true,
            time_feature: false,
            normalize_inputs: true,
            lr: 1e-3,
            weight_decay: 1e-5,
            grad_clip_norm: 1.0,
            epochs: 100,
            val_fraction: 0.2,
            patience: 8,
            batch_size: 64,
            aux_weight: 0.5,
            class_balance: ClassBalance::None,
            prior: PriorMode::MeanStart,
            seed: 0,
            threads: None,
            residual: ResidualMode::FoldEnd,
            negative: NegativeCosts::Keep,
            placement: Placement::AsFitted,
            infer_batch: 1024,
            bucket_width: 8,
        }
    }
}

impl DecompConfig {
    /// Width of x_t for the given observation and action sizes.
    pub fn input_dim(&self, obs_dim: usize, act_dim: usize) -> usize {
        obs_dim
            + act_dim
            + if self.state_delta { obs_dim } else { 0 }
            + usize::from(self.time_feature)
    }

    /// The first field that makes this config unusable, and why; `None` when it can be
    /// fitted. Callers at the door (a job's submission) refuse by field with it.
    pub fn invalid_field(&self) -> Option<(&'static str, &'static str)> {
        if self.hidden == 0 {
            return Some(("hidden", "must be positive"));
        }
        if self.batch_size == 0 {
            return Some(("batch_size", "must be positive"));
        }
        if self.infer_batch == 0 {
            return Some(("infer_batch", "must be positive"));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Some(("lr", "must be positive"));
        }
        if self.weight_decay.is_nan() || self.weight_decay < 0.0 {
            return Some(("weight_decay", "must be non-negative"));
        }
        if self.grad_clip_norm.is_nan() || self.grad_clip_norm < 0.0 {
            return Some(("grad_clip_norm", "must be non-negative"));
        }
        if self.aux_weight.is_nan() || self.aux_weight < 0.0 {
            return Some(("aux_weight", "must be non-negative"));
        }
        if !(0.0..0.9).contains(&self.val_fraction) {
            return Some(("val_fraction", "must be in [0, 0.9)"));
        }
        if self.epochs == 0 {
            return Some(("epochs", "must be positive"));
        }
        if matches!(self.threads, Some(n) if n < 1) {
            return Some(("threads", "must be at least 1"));
        }
        None
    }

    pub(crate) fn check(&self) -> Result<(), crate::DecompError> {
        match self.invalid_field() {
            Some((field, why)) => Err(crate::DecompError::Config(format!("{field} {why}"))),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_json_round_trip_and_defaults() {
        let cfg = DecompConfig {
            cell: CellKind::Rudder,
            residual: ResidualMode::Uniform,
            threads: Some(2),
            ..Default::default()
        };
        let text = serde_json::to_string(&cfg).unwrap();
        assert!(text.contains("\"rudder\"") && text.contains("\"uniform\""));
        assert_eq!(serde_json::from_str::<DecompConfig>(&text).unwrap(), cfg);
        // Missing fields take the reference values; unknown ones are rejected.
        let partial: DecompConfig = serde_json::from_str(r#"{"hidden": 32}"#).unwrap();
        assert_eq!(
            partial,
            DecompConfig {
                hidden: 32,
                ..Default::default()
            }
        );
        assert!(serde_json::from_str::<DecompConfig>(r#"{"hiden": 32}"#).is_err());
        assert_eq!(DecompConfig::default().input_dim(35, 2), 72);
        assert!(DecompConfig::default().check().is_ok());
    }
}
