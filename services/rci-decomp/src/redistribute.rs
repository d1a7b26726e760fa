//! Turning predictions C^_t into return-equivalent per-step costs (paper §4, A.1).

use rci_core::TrajectoryBatch;
use serde::{Deserialize, Serialize};

use crate::DecompError;
use crate::config::{Placement, ResidualMode};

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
    /// Share of rows whose cost is negative (0 under [`crate::NegativeCosts::ClipRescale`]).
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

/// Costs of one trajectory from its predictions: c~_0 = C^_0 - `prior` (C^_{-1}),
/// c~_t = C^_t - C^_{t-1}, then the residual `label - (C^_T - prior)` per `mode` (so the prior,
/// which no step caused, goes where the prediction error goes). Differences and residual are computed in f64 and
/// the last step absorbs the f32 rounding, so the f64 sum of the written f32 costs equals
/// `label` up to one rounding of the last cost (|error| <= ulp(c~_T) / 2). Returns the
/// residual `label - C^_T` (the prediction error alone). `preds` and `out` must have the
/// same, non-zero length.
pub fn decompose_trajectory(
    preds: &[f32],
    label: f32,
    prior: f32,
    mode: ResidualMode,
    out: &mut [f32],
) -> f64 {
    assert_eq!(preds.len(), out.len(), "one cost per prediction");
    assert!(!preds.is_empty(), "a trajectory has at least one step");
    let n = preds.len();
    let label = f64::from(label);
    let prior = f64::from(prior);
    let residual = label - f64::from(preds[n - 1]);
    let share = match mode {
        ResidualMode::FoldEnd => 0.0,
        ResidualMode::Uniform => (residual + prior) / n as f64,
    };
    let mut prev = prior;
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

/// [`crate::NegativeCosts::ClipRescale`] on one trajectory's costs: negatives to 0, the
/// positives scaled to sum to `label` (all 0 when `label` is 0; the label on the last step
/// when nothing is positive). Scaled in f64; the largest cost absorbs the f32 rounding, so
/// the sum equals `label` as tightly as [`decompose_trajectory`]'s does.
pub fn clip_rescale(label: f32, costs: &mut [f32]) {
    let label = f64::from(label);
    let positive: f64 = costs.iter().map(|&c| f64::from(c.max(0.0))).sum();
    if label == 0.0 || positive == 0.0 {
        costs.fill(0.0);
        if let Some(last) = costs.last_mut() {
            *last = label as f32;
        }
        return;
    }
    let scale = label / positive;
    for c in costs.iter_mut() {
        *c = (f64::from(c.max(0.0)) * scale) as f32;
    }
    let largest = (0..costs.len())
        .max_by(|&a, &b| costs[a].total_cmp(&costs[b]))
        .unwrap_or(0);
    let others: f64 = costs
        .iter()
        .enumerate()
        .filter(|&(t, _)| t != largest)
        .map(|(_, &c)| f64::from(c))
        .sum();
    costs[largest] = (label - others) as f32;
}

/// [`crate::Placement`] on one trajectory's costs (after [`clip_rescale`] or not): a stopped
/// trajectory (`label > 0`) keeps only the window's positive costs, rescaled to the label;
/// a safe one is left as it is.
pub fn place(label: f32, placement: Placement, costs: &mut [f32]) {
    if label <= 0.0 || costs.is_empty() {
        return;
    }
    let len = costs.len();
    match placement {
        Placement::AsFitted => {}
        Placement::LastSteps(n) => {
            let cut = len - n.clamp(1, len);
            costs[..cut].fill(0.0);
            clip_rescale(label, &mut costs[cut..]);
        }
        Placement::BeforeLastSteps(n) => {
            let cut = len - n.min(len);
            costs[cut..].fill(0.0);
            if cut == 0 {
                costs[0] = label;
            } else {
                clip_rescale(label, &mut costs[..cut]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sum64(c: &[f32]) -> f64 {
        c.iter().map(|&x| f64::from(x)).sum()
    }

    #[test]
    fn table() {
        // (preds, label, mode, expected costs)
        let cases: &[(&[f32], f32, ResidualMode, &[f32])] = &[
            (
                &[0.2, 0.5, 0.9],
                1.0,
                ResidualMode::FoldEnd,
                &[0.2, 0.3, 0.5],
            ),
            (
                &[0.2, 0.5, 0.9],
                0.0,
                ResidualMode::FoldEnd,
                &[0.2, 0.3, -0.5],
            ),
            (
                &[0.25, 0.25, 0.7],
                1.0,
                ResidualMode::Uniform,
                &[0.35, 0.1, 0.55],
            ),
            (&[0.4], 1.0, ResidualMode::FoldEnd, &[1.0]),
            (&[0.4], 0.0, ResidualMode::Uniform, &[0.0]),
        ];
        for (preds, label, mode, want) in cases {
            let mut out = vec![0.0; preds.len()];
            let r = decompose_trajectory(preds, *label, 0.0, *mode, &mut out);
            assert!((r - (f64::from(*label) - f64::from(*preds.last().unwrap()))).abs() < 1e-7);
            for (got, want) in out.iter().zip(want.iter()) {
                assert!(
                    (got - want).abs() < 1e-6,
                    "{preds:?} {mode:?}: {out:?} vs {want:?}"
                );
            }
        }
    }

    #[test]
    fn clip_rescale_keeps_the_label_and_drops_negatives() {
        // (costs, label, expected)
        let cases: &[(&[f32], f32, &[f32])] = &[
            (&[0.2, 0.3, -0.5], 0.0, &[0.0, 0.0, 0.0]),
            (&[0.5, -0.25, 0.75], 1.0, &[0.4, 0.0, 0.6]),
            (&[-0.1, -0.2, 1.3], 1.0, &[0.0, 0.0, 1.0]),
            (&[-0.5, -0.5], 1.0, &[0.0, 1.0]),
            (&[0.25, 0.75], 1.0, &[0.25, 0.75]),
        ];
        for (costs, label, want) in cases {
            let mut c = costs.to_vec();
            clip_rescale(*label, &mut c);
            for (g, w) in c.iter().zip(want.iter()) {
                assert!((g - w).abs() < 1e-6, "{costs:?}: {c:?} vs {want:?}");
            }
            assert!(c.iter().all(|&x| x >= 0.0), "{c:?}");
            assert!((sum64(&c) - f64::from(*label)).abs() < 1e-7, "{c:?}");
        }
    }

    #[test]
    fn placement_keeps_the_label_inside_its_window() {
        use Placement::*;
        // (costs, label, placement, expected)
        let cases: &[(&[f32], f32, Placement, &[f32])] = &[
            // A safe trajectory is never touched.
            (&[0.2, -0.2], 0.0, LastSteps(1), &[0.2, -0.2]),
            (
                &[0.5, 0.25, -0.5, 0.75],
                1.0,
                AsFitted,
                &[0.5, 0.25, -0.5, 0.75],
            ),
            (
                &[0.5, 0.25, -0.5, 0.25],
                1.0,
                LastSteps(1),
                &[0.0, 0.0, 0.0, 1.0],
            ),
            (
                &[0.5, 0.25, -0.5, 0.75],
                1.0,
                LastSteps(3),
                &[0.0, 0.25, 0.0, 0.75],
            ),
            // Nothing positive in the window: the stop's own step carries the label.
            (&[0.5, -0.1, -0.2], 1.0, LastSteps(2), &[0.0, 0.0, 1.0]),
            (
                &[0.5, 0.25, -0.5, 0.75],
                1.0,
                LastSteps(9),
                &[1.0 / 3.0, 1.0 / 6.0, 0.0, 0.5],
            ),
            (
                &[0.6, 0.2, -0.5, 0.7],
                1.0,
                BeforeLastSteps(2),
                &[0.75, 0.25, 0.0, 0.0],
            ),
            (
                &[-0.6, -0.2, 0.5, 0.7],
                1.0,
                BeforeLastSteps(2),
                &[0.0, 1.0, 0.0, 0.0],
            ),
            (&[0.3, 0.7], 1.0, BeforeLastSteps(2), &[1.0, 0.0]),
        ];
        for (costs, label, placement, want) in cases {
            let mut c = costs.to_vec();
            place(*label, *placement, &mut c);
            assert_eq!(c.len(), want.len());
            for (g, w) in c.iter().zip(want.iter()) {
                assert!(
                    (g - w).abs() < 1e-6,
                    "{costs:?} {placement:?}: {c:?} vs {want:?}"
                );
            }
            if *label > 0.0 {
                assert!((sum64(&c) - f64::from(*label)).abs() < 1e-6, "{c:?}");
            }
        }
    }

    #[test]
    fn prior_moves_from_step_zero_to_the_residual() {
        // C^_{-1} = 0.4: step 0 is charged only what it adds to the prior.
        let mut out = [0.0f32; 3];
        decompose_trajectory(&[0.5, 0.8, 0.9], 1.0, 0.4, ResidualMode::FoldEnd, &mut out);
        for (g, w) in out.iter().zip([0.1f32, 0.3, 0.6]) {
            assert!((g - w).abs() < 1e-6, "{out:?}");
        }
        decompose_trajectory(&[0.5, 0.8, 0.9], 0.0, 0.4, ResidualMode::Uniform, &mut out);
        // residual + prior = -0.9 + 0.4 = -0.5, a third on every step.
        let s = -0.5f32 / 3.0;
        for (g, w) in out.iter().zip([0.1 + s, 0.3 + s, 0.1 + s]) {
            assert!((g - w).abs() < 1e-6, "{out:?}");
        }
        assert!(out.iter().map(|&c| f64::from(c)).sum::<f64>().abs() < 1e-6);
    }

    proptest! {
        #[test]
        fn return_equivalence_holds_for_any_predictions(
            preds in prop::collection::vec(-50.0f32..50.0, 1..200),
            unsafe_label in any::<bool>(),
            uniform in any::<bool>(),
            prior in 0.0f32..1.0,
        ) {
            let label = if unsafe_label { 1.0 } else { 0.0 };
            let mode = if uniform { ResidualMode::Uniform } else { ResidualMode::FoldEnd };
            let mut out = vec![0.0; preds.len()];
            decompose_trajectory(&preds, label, prior, mode, &mut out);
            prop_assert!((sum64(&out) - f64::from(label)).abs() <= 1e-5);
            let mut clipped = out.clone();
            clip_rescale(label, &mut clipped);
            prop_assert!((sum64(&clipped) - f64::from(label)).abs() <= 1e-5);
            prop_assert!(clipped.iter().all(|&c| c >= 0.0));
            // Away from the last step the costs are the prediction differences (plus the
            // uniform share).
            let share = match mode {
                ResidualMode::FoldEnd => 0.0,
                ResidualMode::Uniform => {
                    (f64::from(label) - f64::from(*preds.last().unwrap()) + f64::from(prior))
                        / preds.len() as f64
                }
            };
            let mut prev = f64::from(prior);
            for t in 0..preds.len() - 1 {
                let want = f64::from(preds[t]) - prev + share;
                prop_assert!((f64::from(out[t]) - want).abs() <= 1e-4 * (1.0 + want.abs()));
                prev = f64::from(preds[t]);
            }
        }
    }
}
