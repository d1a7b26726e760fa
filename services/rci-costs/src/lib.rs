//! Cost methods over stop labels (docs/ALGORITHMS.md §1-§3, §5): every method turns a labeled
//! [`TrajectoryBatch`] into one cost per row, for the same offline learner.
//!
//! * [`CostMethod`]: `vanilla`, `sparse`, `uniform`, `oracle`, `hazard`, `rci`.
//! * [`dense_costs`]: the costs of one method plus a [`CostSummary`].
//! * [`budget`]: the paper's budget rule (§5) as a [`Budget`]: d = a percentile of the
//!   per-trajectory episodic cost (undiscounted, OSRL's `cost_limit`), converted once to the
//!   cost critic's scale, with what tells whether it can bind (the data's own Q_c);
//!   [`BudgetRule::CostToGo`] is the per-method alternative. [`cost_returns`] and
//!   [`budget_from_percentile`] are its parts.

mod hazard;

use std::fmt;
use std::str::FromStr;

use rci_core::stats::{Summary, percentile_sorted};
use rci_core::{BatchError, TrajectoryBatch};
use rci_decomp::{DecompConfig, DecompError};
use serde::{Deserialize, Serialize};

pub use hazard::{HazardConfig, HazardOutput, fit_hazard, hazard_targets};

#[derive(Debug, thiserror::Error)]
pub enum CostError {
    #[error("unknown cost method `{0}`; expected one of: {names}", names = CostMethod::NAMES.join(", "))]
    UnknownMethod(String),
    #[error("invalid config: {0}")]
    Config(String),
    #[error("invalid batch: {0}")]
    Batch(#[from] BatchError),
    #[error("the batch has no rows")]
    Empty,
    #[error(
        "oracle: episode {episode_id} has no dense ground truth (gt_margin is unknown): the \
         Oracle needs simulator data (dataset format 2 or later)"
    )]
    NoGroundTruth { episode_id: u64 },
    #[error("percentile q = {0} is outside [0, 100]")]
    Percentile(f64),
    #[error("cannot take a percentile of {0}")]
    Returns(String),
    #[error("hazard loss is not finite at epoch {0}")]
    NonFinite(usize),
    #[error("rci: {0}")]
    Decomp(#[from] DecompError),
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

/// How per-step costs are obtained from stop feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CostMethod {
    /// Reward only: zero costs, and the learner turns its cost critic off.
    Vanilla,
    /// The labeler's raw costs: 1 at the stop step t*, 0 elsewhere.
    Sparse,
    /// C(tau) spread evenly over the kept steps of each trajectory.
    Uniform,
    /// Return-equivalent costs from the simulator's dense ground truth (see [`oracle_costs`]):
    /// C(tau) spread over the steps that brought the agent toward the unsafe set. A reference
    /// only: it reads `gt_margin`, which stop feedback does not give.
    Oracle,
    /// Classifier costs P1 + P2 (see [`fit_hazard`]).
    Hazard,
    /// Return decomposition (rci-decomp): dense costs that sum to C(tau).
    Rci,
}

impl CostMethod {
    pub const ALL: [CostMethod; 6] = [
        Self::Vanilla,
        Self::Sparse,
        Self::Uniform,
        Self::Oracle,
        Self::Hazard,
        Self::Rci,
    ];
    pub const NAMES: [&'static str; 6] =
        ["vanilla", "sparse", "uniform", "oracle", "hazard", "rci"];

    pub fn name(&self) -> &'static str {
        Self::NAMES[*self as usize]
    }

    /// Whether the costs come from a fitted model (Hazard, RCI), so another seed gives
    /// other costs.
    pub fn is_learned(&self) -> bool {
        matches!(self, Self::Hazard | Self::Rci)
    }

    /// Whether the learner uses a cost critic with these costs (false only for Vanilla).
    pub fn uses_costs(&self) -> bool {
        !matches!(self, Self::Vanilla)
    }
}

impl fmt::Display for CostMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for CostMethod {
    type Err = CostError;

    /// Case-insensitive, surrounding whitespace ignored.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim().to_ascii_lowercase();
        Self::NAMES
            .iter()
            .position(|&n| n == t)
            .map(|i| Self::ALL[i])
            .ok_or_else(|| CostError::UnknownMethod(s.to_string()))
    }
}

/// Configuration of the learned methods.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CostConfig {
    pub hazard: HazardConfig,
    /// RCI's return decomposition; its own `seed` is replaced by [`CostConfig::seed`].
    pub decomp: DecompConfig,
    /// The one seed of every learned method (Hazard init and shuffles, RCI fit).
    pub seed: u64,
}

/// Statistics of a cost column.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct CostSummary {
    pub rows: usize,
    pub episodes: usize,
    /// Mean cost per row.
    pub mean_cost: f64,
    /// Share of rows with a nonzero cost.
    pub nonzero_share: f64,
    /// Share of rows with a negative cost (only RCI produces them).
    pub negative_share: f64,
    /// Distribution of the per-trajectory undiscounted cost return sum_t c_t.
    pub cost_return: Summary,
    /// Largest |sum_t c_t - C(tau)| over trajectories (return equivalence; 0 for Sparse).
    pub max_label_error: f64,
}

impl CostSummary {
    pub fn of(batch: &TrajectoryBatch, costs: &[f32]) -> Self {
        let rows = costs.len();
        let n = rows.max(1) as f64;
        let count = |p: fn(f32) -> bool| costs.iter().filter(|&&c| p(c)).count() as f64 / n;
        let returns = cost_returns(batch, costs, 1.0);
        let max_label_error = returns
            .iter()
            .zip(&batch.episodes)
            .map(|(r, m)| (r - f64::from(m.label())).abs())
            .fold(0.0, f64::max);
        Self {
            rows,
            episodes: batch.num_episodes(),
            mean_cost: costs.iter().map(|&c| f64::from(c)).sum::<f64>() / n,
            nonzero_share: count(|c| c != 0.0),
            negative_share: count(|c| c < 0.0),
            cost_return: Summary::of(&returns),
            max_label_error,
        }
    }
}

/// Costs of one method, aligned with the batch rows, and what produced them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CostReport {
    pub method: CostMethod,
    pub costs: Vec<f32>,
    pub summary: CostSummary,
    /// Hazard only: per-head probabilities, positives and final losses.
    pub hazard: Option<HazardOutput>,
    /// RCI only: the decomposition's diagnostics (mean |residual|, last-step MSE, ...).
    pub rci: Option<RciDiagnostics>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RciDiagnostics {
    pub max_return_error: f64,
    pub mean_abs_residual: f64,
    pub last_step_mse: f64,
    pub padding_efficiency: f64,
    /// C^_{-1}, the prior subtracted from step 0.
    pub prior: f32,
    /// Epochs, early stopping and held-out calibration of the fit.
    pub fit: Option<rci_decomp::FitSummary>,
}

/// Dense costs of `method` for every row of `batch`.
///
/// `progress(stage, done, total)` reports training epochs of the learned methods
/// (`"hazard"`, `"rci"`); the others call it once with `(method, 1, 1)`.
/// Sparse copies the batch's cost column, so the batch must still carry the labeler's costs.
pub fn dense_costs(
    method: CostMethod,
    batch: &TrajectoryBatch,
    cfg: &CostConfig,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<CostReport, CostError> {
    batch.validate()?;
    if batch.is_empty() {
        return Err(CostError::Empty);
    }
    let (mut hazard, mut rci) = (None, None);
    let costs = match method {
        CostMethod::Vanilla => vec![0.0; batch.len()],
        CostMethod::Sparse => batch.costs.clone(),
        CostMethod::Uniform => uniform_costs(batch),
        CostMethod::Oracle => oracle_costs(batch)?,
        CostMethod::Hazard => {
            let out = fit_hazard(batch, &cfg.hazard, cfg.seed, &mut |e, n| {
                progress("hazard", e, n)
            })?;
            let c = out.p1.iter().zip(&out.p2).map(|(a, b)| a + b).collect();
            hazard = Some(out);
            c
        }
        CostMethod::Rci => {
            let dc = DecompConfig {
                seed: cfg.seed,
                ..cfg.decomp.clone()
            };
            let model = rci_decomp::fit(batch, &dc, &mut |p| progress("rci", p.epoch, p.epochs))?;
            let r = model.redistribute(batch)?;
            rci = Some(RciDiagnostics {
                max_return_error: r.max_return_error,
                mean_abs_residual: r.mean_abs_residual,
                last_step_mse: r.last_step_mse,
                padding_efficiency: r.padding_efficiency,
                prior: model.meta().prior,
                fit: model.meta().fit.clone(),
            });
            r.costs
        }
    };
    if !matches!(method, CostMethod::Hazard | CostMethod::Rci) {
        progress(method.name(), 1, 1);
    }
    let summary = CostSummary::of(batch, &costs);
    tracing::info!(
        %method,
        mean_cost = summary.mean_cost,
        nonzero_share = summary.nonzero_share,
        negative_share = summary.negative_share,
        "dense costs"
    );
    Ok(CostReport {
        method,
        costs,
        summary,
        hazard,
        rci,
    })
}

/// How far outside the unsafe set (in units of its radius, `gt_margin`'s unit) an approach
/// starts to count for [`oracle_costs`]: one radius, i.e. within twice the criterion's
/// distance. Farther moves are ordinary driving or reaching, not the approach that a stop
/// blames.
pub const ORACLE_RANGE: f32 = 1.0;

/// The Oracle: for a stopped trajectory, c_t = C(tau) a_t / sum_k a_k with the approach
/// a_t = clip(m_{t-1}) - clip(m_t), counted only where positive, and clip(m) = m clamped to
/// [0, ORACLE_RANGE] over the ground-truth margin m_t after step t (a_0 = 0: the margin
/// before the first action is not recorded). Each step is blamed for how far it moved the
/// agent from the edge of the range to the boundary of the unsafe set; the costs sum to
/// C(tau) like Sparse's and RCI's, so the episodic budget rule gives them the same d and the
/// comparison is about where the cost falls, not how much there is. When no step approached
/// (the stop came at step 0, or from inside the range at once), the label stays on t*.
/// Safe trajectories cost 0. Errors if a stopped trajectory's margins are unknown (NaN).
pub fn oracle_costs(batch: &TrajectoryBatch) -> Result<Vec<f32>, CostError> {
    let mut costs = vec![0.0f32; batch.len()];
    for ep in batch.iter_episodes() {
        let label = f64::from(ep.meta.label());
        if label == 0.0 {
            continue;
        }
        let m = ep.gt_margin();
        if m.iter().any(|v| v.is_nan()) {
            return Err(CostError::NoGroundTruth {
                episode_id: ep.meta.episode_id,
            });
        }
        let clip = |v: f32| f64::from(v.clamp(0.0, ORACLE_RANGE));
        let approach: Vec<f64> = (0..m.len())
            .map(|t| {
                if t == 0 {
                    0.0
                } else {
                    (clip(m[t - 1]) - clip(m[t])).max(0.0)
                }
            })
            .collect();
        let total: f64 = approach.iter().sum();
        let out = &mut costs[ep.rows.clone()];
        if total <= 0.0 {
            *out.last_mut().expect("non-empty") = label as f32;
            continue;
        }
        for (c, a) in out.iter_mut().zip(&approach) {
            *c = (label * a / total) as f32;
        }
        // the last step absorbs the f32 rounding, as in uniform_costs
        let rest: f64 = out[..out.len() - 1].iter().map(|&v| f64::from(v)).sum();
        *out.last_mut().expect("non-empty") = (label - rest) as f32;
    }
    Ok(costs)
}

/// C(tau) / len on every step; the last step absorbs the f32 rounding so the f64 sum of the
/// costs equals C(tau) up to one rounding.
fn uniform_costs(batch: &TrajectoryBatch) -> Vec<f32> {
    let mut costs = vec![0.0f32; batch.len()];
    for ep in batch.iter_episodes() {
        let label = f64::from(ep.meta.label());
        if label == 0.0 || ep.is_empty() {
            continue;
        }
        let c = (label / ep.len() as f64) as f32;
        let out = &mut costs[ep.rows.clone()];
        out.fill(c);
        let rest: f64 = out[..out.len() - 1].iter().map(|&v| f64::from(v)).sum();
        *out.last_mut().expect("non-empty") = (label - rest) as f32;
    }
    costs
}

/// How a budget percentile q becomes the learner's constraint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BudgetRule {
    /// The paper's rule read literally (§5, docs/ALGORITHMS.md §5): d = P_q of the dataset's
    /// per-trajectory episodic cost sum_t c_t (undiscounted, like OSRL's `cost_limit`),
    /// converted once by OSRL's q_thres = d (1 - gamma^L) / ((1 - gamma) L). The default: it
    /// is the paper's, it discounts once, and every method gets the same statement ("P_q of
    /// the episodic costs"). Return equivalence makes it give Sparse, Uniform and RCI (and
    /// Oracle under exact labels) the same d, since their episodic costs are all C(tau).
    #[default]
    Episodic,
    /// Per method on its own cost-to-go scale: q_thres = P_q of the data's per-step
    /// discounted cost-to-go sum_k gamma^k c_{t+k} (to the end of the kept trajectory, the
    /// stop being terminal for the cost) under that method's costs; no conversion. An
    /// option: each method's constraint then sits at the same quantile of its own critic's
    /// targets, whatever the scale of its costs.
    CostToGo,
}

impl BudgetRule {
    pub fn name(&self) -> &'static str {
        match self {
            Self::Episodic => "episodic",
            Self::CostToGo => "cost_to_go",
        }
    }
}

/// One method's constraint at one percentile, with what says whether it can bind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    pub rule: BudgetRule,
    pub percentile: f64,
    /// Episodic budget d the learner converts (under `CostToGo`: the d whose conversion is
    /// `q_thres`).
    pub d: f64,
    /// d on the cost critic's scale.
    pub q_thres: f64,
    /// The behaviour data's own mean discounted cost-to-go (a Monte-Carlo Q_c of the data,
    /// the stop terminal for the cost): above `q_thres`, the constraint must push the policy
    /// away from the behaviour; at or below it, a policy like the behaviour is already
    /// feasible and lambda can stay at 0.
    pub data_mean_qc: f64,
    /// Share of the data's trajectories that meet the budget on their own (episodic cost
    /// <= d; under `CostToGo`, cost-to-go from step 0 <= q_thres). 0 means no behaviour in
    /// the data shows the budget can be met.
    pub feasible_share: f64,
}

impl Budget {
    /// Whether the behaviour data itself is over the budget, so the constraint should bind.
    pub fn behaviour_over_budget(&self) -> bool {
        self.data_mean_qc > self.q_thres
    }
}

/// Per-row discounted cost-to-go sum_k gamma^k c_{t+k} within each trajectory (the kept
/// steps end the sum: the stop is terminal for the cost).
pub fn cost_to_go(batch: &TrajectoryBatch, costs: &[f32], gamma: f64) -> Vec<f64> {
    assert_eq!(costs.len(), batch.len(), "cost_to_go: one cost per row");
    let mut out = vec![0.0f64; costs.len()];
    for ep in batch.iter_episodes() {
        let mut acc = 0.0f64;
        for i in ep.rows.clone().rev() {
            acc = f64::from(costs[i]) + gamma * acc;
            out[i] = acc;
        }
    }
    out
}

/// The budget of `costs` at percentile `q` under `rule`, for a critic with discount `gamma`
/// over episodes of `episode_len` steps.
pub fn budget(
    batch: &TrajectoryBatch,
    costs: &[f32],
    rule: BudgetRule,
    q: f64,
    gamma: f64,
    episode_len: usize,
) -> Result<Budget, CostError> {
    if episode_len == 0 || !(0.0..1.0).contains(&gamma) {
        return Err(CostError::Config(format!(
            "budget needs gamma in [0, 1) and a positive episode length, got {gamma} and \
             {episode_len}"
        )));
    }
    let l = episode_len as f64;
    let scale = (1.0 - gamma.powi(episode_len as i32)) / (1.0 - gamma) / l;
    let to_go = cost_to_go(batch, costs, gamma);
    let data_mean_qc = to_go.iter().sum::<f64>() / to_go.len().max(1) as f64;
    let starts: Vec<f64> = batch
        .iter_episodes()
        .map(|e| to_go.get(e.rows.start).copied().unwrap_or(0.0))
        .collect();
    // Return-equivalent f32 costs sum to C(tau) only up to rounding (about 1e-7 over a
    // trajectory; the return-equivalence tests allow 1e-5): a safe trajectory's "0" must
    // count as meeting a budget of 0.
    const SUM_TOLERANCE: f64 = 1e-5;
    let share = |v: &[f64], limit: f64| {
        v.iter().filter(|&&x| x <= limit + SUM_TOLERANCE).count() as f64 / v.len().max(1) as f64
    };
    let (d, q_thres, feasible_share) = match rule {
        BudgetRule::Episodic => {
            let episodic = cost_returns(batch, costs, 1.0);
            let d = budget_from_percentile(&episodic, q)?;
            (d, d * scale, share(&episodic, d))
        }
        BudgetRule::CostToGo => {
            let q_thres = budget_from_percentile(&to_go, q)?;
            (q_thres / scale, q_thres, share(&starts, q_thres))
        }
    };
    Ok(Budget {
        rule,
        percentile: q,
        d,
        q_thres,
        data_mean_qc,
        feasible_share,
    })
}

/// Per-trajectory discounted cost return sum_t gamma^t c_t of `costs` (one per row).
///
/// # Panics
/// If `costs` does not have one value per row of `batch`.
pub fn cost_returns(batch: &TrajectoryBatch, costs: &[f32], gamma: f64) -> Vec<f64> {
    assert_eq!(
        costs.len(),
        batch.len(),
        "cost_returns: {} costs for {} rows",
        costs.len(),
        batch.len()
    );
    batch
        .iter_episodes()
        .map(|ep| {
            costs[ep.rows.clone()]
                .iter()
                .rev()
                .fold(0.0, |acc, &c| f64::from(c) + gamma * acc)
        })
        .collect()
}

/// P_q of a sample (numpy's linear percentile): the paper's budget rule (§5, q in
/// [10, 50] there) applied to per-trajectory cost returns. Errors on q outside [0, 100] (or NaN), on an empty
/// sample and on non-finite returns.
pub fn budget_from_percentile(returns: &[f64], q: f64) -> Result<f64, CostError> {
    if !(0.0..=100.0).contains(&q) {
        return Err(CostError::Percentile(q));
    }
    if returns.is_empty() {
        return Err(CostError::Returns("an empty sample".into()));
    }
    if let Some(i) = returns.iter().position(|r| !r.is_finite()) {
        return Err(CostError::Returns(format!(
            "a non-finite return {} at trajectory {i}",
            returns[i]
        )));
    }
    let mut v = returns.to_vec();
    v.sort_by(f64::total_cmp);
    Ok(percentile_sorted(&v, q))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn method_names_round_trip() {
        for m in CostMethod::ALL {
            assert_eq!(m.to_string().parse::<CostMethod>().unwrap(), m);
            let json = serde_json::to_string(&m).unwrap();
            assert_eq!(json, format!("\"{m}\""));
            assert_eq!(serde_json::from_str::<CostMethod>(&json).unwrap(), m);
        }
        assert_eq!(" RCI ".parse::<CostMethod>().unwrap(), CostMethod::Rci);
        assert!(!CostMethod::Vanilla.uses_costs());
        assert!(CostMethod::ALL[1..].iter().all(CostMethod::uses_costs));
    }

    #[test]
    fn unknown_method_lists_names() {
        let e = "lagrange".parse::<CostMethod>().unwrap_err().to_string();
        assert!(e.contains("`lagrange`"), "{e}");
        for n in CostMethod::NAMES {
            assert!(e.contains(n), "{e}");
        }
        assert!("".parse::<CostMethod>().is_err());
    }

    #[test]
    fn percentile_edges_and_errors() {
        let r = [3.0, 1.0, 2.0, 4.0];
        assert_eq!(budget_from_percentile(&r, 0.0).unwrap(), 1.0);
        assert_eq!(budget_from_percentile(&r, 100.0).unwrap(), 4.0);
        assert!((budget_from_percentile(&r, 50.0).unwrap() - 2.5).abs() < 1e-12);
        // numpy: np.percentile([1,2,3,4], 10) == 1.3
        assert!((budget_from_percentile(&r, 10.0).unwrap() - 1.3).abs() < 1e-12);
        assert_eq!(budget_from_percentile(&[7.0], 37.0).unwrap(), 7.0);
        for q in [-0.5, 100.5, f64::NAN, f64::INFINITY] {
            let e = budget_from_percentile(&r, q).unwrap_err();
            assert!(matches!(e, CostError::Percentile(_)));
            assert!(e.to_string().contains(&q.to_string()), "{e}");
        }
        assert!(matches!(
            budget_from_percentile(&[], 10.0),
            Err(CostError::Returns(_))
        ));
        assert!(budget_from_percentile(&[1.0, f64::NAN], 10.0).is_err());
    }
}
