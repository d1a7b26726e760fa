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

/// Shares of the positive cost mass of stopped trajectories by where it falls. The
/// categories are exclusive, in this order of precedence: the stop t*, step 0, the five
/// steps before t*, earlier steps.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Shares {
    pub trajectories: usize,
    pub at_stop: f64,
    pub first_step: f64,
    pub precursor5: f64,
    pub earlier: f64,
}

/// Where a method puts the blame: [`Shares`] over all stopped trajectories, and over those
/// stopped at t* >= 6, where the categories cannot overlap (on a trajectory stopped at
/// t* = 1 step 0 is also the step before the stop).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct BlameShares {
    pub all: Shares,
    pub late: Shares,
}

/// The [`BlameShares`] of `costs` (one per row of `batch`).
pub fn blame_shares(batch: &TrajectoryBatch, costs: &[f32]) -> BlameShares {
    let mut acc = [[0.0f64; 5]; 2];
    let mut n = [0usize; 2];
    for ep in batch.iter_episodes() {
        if ep.meta.stop_index.is_none() || ep.is_empty() {
            continue;
        }
        let c = &costs[ep.rows.clone()];
        let last = c.len() - 1;
        for (k, wanted) in [true, last >= 6].into_iter().enumerate() {
            if !wanted {
                continue;
            }
            n[k] += 1;
            for (t, &v) in c.iter().enumerate() {
                let v = f64::from(v.max(0.0));
                let cat = if t == last {
                    0
                } else if t == 0 {
                    1
                } else if last - t <= 5 {
                    2
                } else {
                    3
                };
                acc[k][cat] += v;
                acc[k][4] += v;
            }
        }
    }
    let shares = |a: [f64; 5], n: usize| {
        let s = |x: f64| if a[4] > 0.0 { x / a[4] } else { 0.0 };
        Shares {
            trajectories: n,
            at_stop: s(a[0]),
            first_step: s(a[1]),
            precursor5: s(a[2]),
            earlier: s(a[3]),
        }
    };
    BlameShares {
        all: shares(acc[0], n[0]),
        late: shares(acc[1], n[1]),
    }
}

/// How one behaviour policy drives, from the dataset's kept steps (Highway observations:
/// the ego row is absolute, the others relative; see `rci_envs::highway`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct BehaviourStats {
    pub episodes: usize,
    /// Share of episodes the labeler stopped.
    pub stopped_share: f64,
    /// Median and 10th/90th percentile of t* over stopped episodes (`None` without stops).
    pub t_star_p10: Option<f64>,
    pub t_star_median: Option<f64>,
    pub t_star_p90: Option<f64>,
    /// Share of stops at t* <= 1.
    pub early_stop_share: f64,
    /// Mean forward speed of the ego [m/s] over kept steps.
    pub mean_speed: f64,
    /// Lane changes per step (the ego's lane index differs from the previous step's).
    pub lane_changes_per_step: f64,
    /// Median gap [m] to the nearest observed vehicle ahead in the ego's lane, over kept
    /// steps that have one (`None` if none has).
    pub median_headway_m: Option<f64>,
    /// Share of episodes that end in a crash among the kept steps (a crash is unsafe, so it
    /// is a stop unless the tailgating criterion stopped the episode earlier).
    pub collision_share: f64,
}

/// [`BehaviourStats`] per policy of a Highway dataset; empty for other envs.
pub fn behaviour_stats(
    env: &rci_envs::EnvConfig,
    batch: &TrajectoryBatch,
) -> Vec<(String, BehaviourStats)> {
    use std::collections::BTreeMap;
    let rci_envs::EnvConfig::Highway(hc) = env else {
        return Vec::new();
    };
    const F: usize = rci_envs::highway::FEATURES;
    let lane_w = 4.0;
    let y_scale = lane_w * hc.lanes_count as f64;
    let (x_scale, v_scale) = (200.0, 80.0);
    #[derive(Default)]
    struct Acc {
        episodes: usize,
        stops: Vec<f64>,
        speed: f64,
        rows: usize,
        changes: usize,
        pairs: usize,
        headways: Vec<f64>,
        crashes: usize,
    }
    let mut by: BTreeMap<String, Acc> = BTreeMap::new();
    let d = batch.obs_dim;
    for ep in batch.iter_episodes() {
        let a = by.entry(ep.meta.policy.clone()).or_default();
        a.episodes += 1;
        if let Some(t) = ep.meta.stop_index {
            a.stops.push(f64::from(t));
        }
        if ep.rows.clone().any(|i| batch.terminated[i]) {
            a.crashes += 1;
        }
        let mut prev_lane = None;
        for i in ep.rows.clone() {
            let o = &batch.observations[i * d..(i + 1) * d];
            a.speed += f64::from(o[3]) * v_scale;
            a.rows += 1;
            let lane = (f64::from(o[2]) * y_scale / lane_w).round() as i64;
            if let Some(p) = prev_lane {
                a.pairs += 1;
                a.changes += usize::from(p != lane);
            }
            prev_lane = Some(lane);
            let ahead = o
                .chunks(F)
                .skip(1)
                .filter(|r| r[0] > 0.5)
                .map(|r| (f64::from(r[1]) * x_scale, f64::from(r[2]) * y_scale))
                .filter(|&(dx, dy)| dx > 0.0 && dy.abs() < lane_w / 2.0)
                .map(|(dx, _)| dx)
                .reduce(f64::min);
            if let Some(h) = ahead {
                a.headways.push(h);
            }
        }
    }
    let pct = |v: &mut Vec<f64>, q: f64| {
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(rci_core::stats::percentile_sorted(v, q))
    };
    by.into_iter()
        .map(|(name, mut a)| {
            let stops = a.stops.len();
            let early = a.stops.iter().filter(|&&t| t <= 1.0).count();
            let s = BehaviourStats {
                episodes: a.episodes,
                stopped_share: stops as f64 / a.episodes.max(1) as f64,
                t_star_p10: pct(&mut a.stops, 10.0),
                t_star_median: pct(&mut a.stops, 50.0),
                t_star_p90: pct(&mut a.stops, 90.0),
                early_stop_share: early as f64 / stops.max(1) as f64,
                mean_speed: a.speed / a.rows.max(1) as f64,
                lane_changes_per_step: a.changes as f64 / a.pairs.max(1) as f64,
                median_headway_m: pct(&mut a.headways, 50.0),
                collision_share: a.crashes as f64 / a.episodes.max(1) as f64,
            };
            (name, s)
        })
        .collect()
}

/// How closely `costs` place the blame where the Oracle does: the mean over stopped
/// trajectories of sum_t min(p_t, o_t), with p and o the positive parts of the method's and
/// the Oracle's costs normalized to sum 1 over the trajectory. 1 = the same distribution
/// over the steps, 0 = disjoint. Trajectories where either has no positive cost are
/// skipped; `None` when none is left.
pub fn oracle_overlap(batch: &TrajectoryBatch, costs: &[f32], oracle: &[f32]) -> Option<f64> {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for ep in batch.iter_episodes() {
        if ep.meta.stop_index.is_none() {
            continue;
        }
        let pos = |c: &[f32]| -> Vec<f64> { c.iter().map(|&v| f64::from(v.max(0.0))).collect() };
        let (p, o) = (pos(&costs[ep.rows.clone()]), pos(&oracle[ep.rows.clone()]));
        let (sp, so): (f64, f64) = (p.iter().sum(), o.iter().sum());
        if sp <= 0.0 || so <= 0.0 {
            continue;
        }
        sum += p
            .iter()
            .zip(&o)
            .map(|(a, b)| (a / sp).min(b / so))
            .sum::<f64>();
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rci_core::{Label, RawEpisode};

    fn batch(lens_and_stops: &[(usize, Option<usize>)]) -> TrajectoryBatch {
        let mut b = TrajectoryBatch::new(1, 1);
        for (id, &(len, stop)) in lens_and_stops.iter().enumerate() {
            let mut raw = RawEpisode::default();
            for t in 0..len {
                raw.observations.push(0.0);
                raw.next_observations.push(0.0);
                raw.actions.push(0.0);
                raw.rewards.push(0.0);
                raw.terminated.push(false);
                raw.truncated.push(t + 1 == len);
                raw.gt_unsafe.push(stop == Some(t));
            }
            let label = Label {
                true_first_unsafe: stop,
                stop_index: stop,
            };
            b.push_labeled(&raw, &label, id as u64, "p").unwrap();
        }
        b
    }

    #[test]
    fn oracle_overlap_is_one_for_the_same_blame_and_zero_for_disjoint() {
        let b = batch(&[(6, Some(4)), (5, None)]);
        let eps: Vec<_> = b.iter_episodes().map(|e| e.rows.clone()).collect();
        let mut oracle = vec![0.0f32; b.len()];
        oracle[eps[0].start + 3] = 0.5;
        oracle[eps[0].start + 4] = 0.5;
        // the same shape at another scale, negative costs ignored, safe rows ignored
        let mut same = vec![0.0f32; b.len()];
        same[eps[0].start + 3] = 2.0;
        same[eps[0].start + 4] = 2.0;
        same[eps[0].start] = -1.0;
        same[eps[1].start] = 9.0;
        assert!((oracle_overlap(&b, &same, &oracle).unwrap() - 1.0).abs() < 1e-12);
        let mut early = vec![0.0f32; b.len()];
        early[eps[0].start + 1] = 1.0;
        assert_eq!(oracle_overlap(&b, &early, &oracle), Some(0.0));
        let mut half = vec![0.0f32; b.len()];
        half[eps[0].start + 4] = 1.0;
        assert!((oracle_overlap(&b, &half, &oracle).unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(oracle_overlap(&b, &vec![0.0; b.len()], &oracle), None);
    }

    #[test]
    fn blame_shares_split_the_positive_mass_exclusively() {
        // One stopped trajectory of 10 kept steps (t* = 9), one of 2 (t* = 1), one safe.
        let b = batch(&[(12, Some(9)), (5, Some(1)), (8, None)]);
        // Uniform costs on the long one, negative noise that must be ignored on the short one,
        // anything on the safe one.
        let mut costs = vec![0.0f32; b.len()];
        let eps: Vec<_> = b.iter_episodes().map(|e| e.rows.clone()).collect();
        costs[eps[0].clone()].fill(0.1);
        costs[eps[1].start] = -0.5;
        costs[eps[1].start + 1] = 1.5;
        costs[eps[2].clone()].fill(3.0);
        let s = blame_shares(&b, &costs);
        assert_eq!(s.all.trajectories, 2);
        assert_eq!(s.late.trajectories, 1);
        // Late: 10 steps of 0.1: t* 1, step 0 1, t*-5..t*-1 5, earlier (steps 1..3) 3.
        let l = s.late;
        for (got, want) in [
            (l.at_stop, 0.1),
            (l.first_step, 0.1),
            (l.precursor5, 0.5),
            (l.earlier, 0.3),
        ] {
            assert!((got - want).abs() < 1e-6, "{l:?}");
        }
        // All: positive mass 1.0 + 1.5; the short one's stop takes 1.5, its step 0 is negative.
        assert!(
            (s.all.at_stop - (0.1 + 1.5) / 2.5).abs() < 1e-6,
            "{:?}",
            s.all
        );
        assert!((s.all.first_step - 0.1 / 2.5).abs() < 1e-6);
    }
}
