//! What the redistributed costs look like: one trajectory under every method (the paper's
//! Figure 3) and where RCI puts the blame on average.

use rci_core::TrajectoryBatch;
use rci_costs::{CostMethod, CostReport};
use serde::{Deserialize, Serialize};

/// One stopped trajectory's per-step costs under each method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExampleTrajectory {
    pub episode_id: u64,
    pub policy: String,
    /// The stop step t* (the last kept step).
    pub stop_index: u32,
    /// (method, costs of the kept steps), in the run's method order, Vanilla left out.
    pub costs: Vec<(CostMethod, Vec<f32>)>,
}

/// The stopped trajectory whose kept length is the upper quartile of the lengths of stopped
/// trajectories with t* >= 3 (long enough to show precursors, not an outlier; lowest episode
/// id on ties); any stopped one if none stopped that late.
pub fn example_trajectory(
    batch: &TrajectoryBatch,
    reports: &[CostReport],
) -> Option<ExampleTrajectory> {
    let mut stopped: Vec<(usize, u64)> = batch
        .iter_episodes()
        .filter(|e| e.meta.stop_index.is_some())
        .map(|e| (e.rows.len(), e.meta.episode_id))
        .collect();
    if stopped.is_empty() {
        return None;
    }
    if stopped.iter().any(|s| s.0 >= 4) {
        stopped.retain(|s| s.0 >= 4);
    }
    stopped.sort_unstable();
    let len = stopped[(stopped.len() * 3 / 4).min(stopped.len() - 1)].0;
    let ep = batch
        .iter_episodes()
        .filter(|e| e.meta.stop_index.is_some() && e.rows.len() == len)
        .min_by_key(|e| e.meta.episode_id)?;
    Some(ExampleTrajectory {
        episode_id: ep.meta.episode_id,
        policy: ep.meta.policy.clone(),
        stop_index: ep.meta.stop_index.expect("stopped"),
        costs: reports
            .iter()
            .filter(|r| r.method != CostMethod::Vanilla)
            .map(|r| (r.method, r.costs[ep.rows.clone()].to_vec()))
            .collect(),
    })
}

/// Mean cost by position relative to the stop, over stopped trajectories, and the mean on
/// safe ones: where a method puts the blame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlameProfile {
    /// `before_stop[k]` = mean cost k steps before t* (k = 0 is the stop step itself), over
    /// stopped trajectories long enough to have that step after step 0 (step 0 holds the
    /// prior and is reported in `first_step_*`; a trajectory stopped at t* = 0 counts only at
    /// k = 0); `counts[k]` of them.
    pub before_stop: Vec<f64>,
    pub counts: Vec<usize>,
    /// Mean cost of step 0 over stopped trajectories with t* > 0 (blame on the start state,
    /// i.e. on which behaviour policy was running).
    pub first_step_stopped: f64,
    /// Mean cost of step 0 over safe trajectories.
    pub first_step_safe: f64,
    /// Mean cost per step over safe trajectories (their costs sum to 0 under RCI).
    pub safe_mean: f64,
    /// Share of the total positive cost mass of stopped trajectories on t* itself, on the 5
    /// steps before it, and on step 0 (on short trajectories step 0 is also a precursor).
    pub mass_at_stop: f64,
    pub mass_precursor5: f64,
    pub mass_first_step: f64,
}

/// The blame profile of `costs` (one per row of `batch`), up to 10 steps before the stop.
pub fn blame_profile(batch: &TrajectoryBatch, costs: &[f32]) -> BlameProfile {
    const K: usize = 10;
    let mut sum = [0.0f64; K];
    let mut counts = [0usize; K];
    let (mut first_stopped, mut n_first_stopped) = (0.0, 0usize);
    let (mut first_safe, mut n_safe) = (0.0, 0usize);
    let (mut safe_sum, mut safe_rows) = (0.0, 0usize);
    let (mut pos_total, mut pos_stop, mut pos_pre, mut pos_first) = (0.0, 0.0, 0.0, 0.0);
    for ep in batch.iter_episodes() {
        let c = &costs[ep.rows.clone()];
        if c.is_empty() {
            continue;
        }
        match ep.meta.stop_index {
            Some(_) => {
                let last = c.len() - 1;
                // Step 0 carries the model's prior C^_0 (it is reported apart below), so
                // the profile stops before it: it shows blame on precursors, not on the start.
                for k in 0..K.min(last) {
                    sum[k] += f64::from(c[last - k]);
                    counts[k] += 1;
                }
                if last == 0 {
                    sum[0] += f64::from(c[0]);
                    counts[0] += 1;
                }
                if last > 0 {
                    first_stopped += f64::from(c[0]);
                    n_first_stopped += 1;
                }
                for (t, &v) in c.iter().enumerate() {
                    let v = f64::from(v.max(0.0));
                    pos_total += v;
                    if t == last {
                        pos_stop += v;
                    } else if last - t <= 5 {
                        pos_pre += v;
                    }
                    if t == 0 && last > 0 {
                        pos_first += v;
                    }
                }
            }
            None => {
                first_safe += f64::from(c[0]);
                n_safe += 1;
                safe_sum += c.iter().map(|&v| f64::from(v)).sum::<f64>();
                safe_rows += c.len();
            }
        }
    }
    let div = |a: f64, n: usize| if n == 0 { 0.0 } else { a / n as f64 };
    let share = |a: f64| if pos_total > 0.0 { a / pos_total } else { 0.0 };
    BlameProfile {
        before_stop: (0..K).map(|k| div(sum[k], counts[k])).collect(),
        counts: counts.to_vec(),
        first_step_stopped: div(first_stopped, n_first_stopped),
        first_step_safe: div(first_safe, n_safe),
        safe_mean: div(safe_sum, safe_rows),
        mass_at_stop: share(pos_stop),
        mass_precursor5: share(pos_pre),
        mass_first_step: share(pos_first),
    }
}
