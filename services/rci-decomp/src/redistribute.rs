//! Turning predictions C^_t into return-equivalent per-step costs (paper §4, A.1).

use rci_core::TrajectoryBatch;
use serde::{Deserialize, Serialize};

use crate::DecompError;
use crate::config::ResidualMode;

/// Dense costs of a whole batch, one per row and aligned with it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Redistribution {
    /// c~_t per row: differences of successive predictions plus the residual, so that the
    /// costs of every trajectory sum to its label C(tau).
    pub costs: Vec<f32>,
    /// C^_t per row: the model's prediction of C(tau) from the prefix up to t.
    pub predictions: Vec<f32>,
    /// C(tau) - C^_T per trajectory: the prediction error the residual mode spread.
    pub residuals: Vec<f64>,
    /// Share of rows whose cost is negative (kept, not clipped).
    pub negative_share: f64,
    /// Real steps / padded steps of the inference minibatches.
    pub padding_efficiency: f64,
    /// Largest |sum_t c~_t - C(tau)| over the trajectories, summed in f64 from the f32 costs.
    pub max_return_error: f64,
    /// Mean |C(tau) - C^_T| over trajectories.
    pub mean_abs_residual: f64,
    /// Mean squared error of C^_T against C(tau) over trajectories.
    pub last_step_mse: f64,
}

impl Redistribution {
    /// Replace the batch's cost column with these costs.
    pub fn apply(&self, batch: &mut TrajectoryBatch) -> Result<(), DecompError> {
        if batch.len() != self.costs.len() {
            return Err(DecompError::Shape(format!(
                "redistribution has {} costs, the batch {} rows",
                self.costs.len(),
                batch.len()
            )));
        }
        batch.costs.copy_from_slice(&self.costs);
        Ok(())
    }
}

/// Costs of one trajectory from its predictions: c~_0 = C^_0, c~_t = C^_t - C^_{t-1}, then
/// the residual `label - C^_T` per `mode`. Differences and residual are computed in f64 and
/// the last step absorbs the f32 rounding, so the f64 sum of the written f32 costs equals
/// `label` up to one rounding of the last cost (|error| <= ulp(c~_T) / 2). Returns the
/// residual. `preds` and `out` must have the same, non-zero length.
pub fn decompose_trajectory(preds: &[f32], label: f32, mode: ResidualMode, out: &mut [f32]) -> f64 {
    assert_eq!(preds.len(), out.len(), "one cost per prediction");
    assert!(!preds.is_empty(), "a trajectory has at least one step");
    let n = preds.len();
    let label = f64::from(label);
    let residual = label - f64::from(preds[n - 1]);
    let share = match mode {
        ResidualMode::FoldEnd => 0.0,
        ResidualMode::Uniform => residual / n as f64,
    };
    let mut prev = 0.0f64;
    let mut sum = 0.0f64;
    for t in 0..n - 1 {
        let p = f64::from(preds[t]);
        let c = (p - prev + share) as f32;
        out[t] = c;
        sum += f64::from(c);
        prev = p;
    }
    // Whatever the earlier steps hold, the last one closes the sum to the label exactly.
    out[n - 1] = (label - sum) as f32;
    residual
}
