//! Dataset statistics: what a person checks before trusting stop labels.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::batch::TrajectoryBatch;

/// Summary of a sample of numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Summary {
    pub count: usize,
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub p10: f64,
    pub p50: f64,
    pub p90: f64,
    pub max: f64,
}

impl Summary {
    pub fn of(values: &[f64]) -> Self {
        if values.is_empty() {
            return Self::default();
        }
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        Self {
            count: v.len(),
            mean,
            std: var.sqrt(),
            min: v[0],
            p10: percentile_sorted(&v, 10.0),
            p50: percentile_sorted(&v, 50.0),
            p90: percentile_sorted(&v, 90.0),
            max: v[v.len() - 1],
        }
    }
}

/// Linear-interpolated percentile (numpy's default rule) of sorted values, `q` in [0, 100].
pub fn percentile_sorted(sorted: &[f64], q: f64) -> f64 {
    assert!(!sorted.is_empty(), "percentile of an empty sample");
    let pos = q.clamp(0.0, 100.0) / 100.0 * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// Statistics of one group of episodes (a whole dataset or one behaviour policy).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct GroupStats {
    pub episodes: usize,
    pub steps: usize,
    /// Share of episodes the labeler stopped (C = 1).
    pub unsafe_share: f64,
    /// Share of raw rollouts with any ground-truth unsafe step (differs under label noise).
    pub true_unsafe_share: f64,
    /// Share of episodes that ended in an MDP termination (highway: crash).
    pub terminated_share: f64,
    /// Share of episodes stopped at step 0: near 1 would make the labels meaningless.
    pub stop_at_step0_share: f64,
    /// Distribution of the stop index t* over stopped episodes.
    pub stop_index: Summary,
    /// Undiscounted reward return of the kept steps.
    pub returns: Summary,
    /// Kept length.
    pub lengths: Summary,
}

/// Whole-dataset statistics plus a per-policy breakdown and the t* histogram.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct DatasetStats {
    pub all: GroupStats,
    pub by_policy: BTreeMap<String, GroupStats>,
    /// `stop_histogram[t]` = number of episodes stopped at step t.
    pub stop_histogram: Vec<usize>,
}

impl DatasetStats {
    pub fn of(batch: &TrajectoryBatch) -> Self {
        let mut b = StatsBuilder::default();
        b.add(batch);
        b.finish()
    }
}

/// What the statistics need of one episode: a few numbers, not its steps.
#[derive(Debug, Clone)]
struct EpisodeFacts {
    policy: String,
    steps: usize,
    raw_len: u32,
    stop_index: Option<u32>,
    truly_unsafe: bool,
    terminated: bool,
    reward_return: f64,
}

/// [`DatasetStats`] of batches seen one after another (a dataset written in windows): it
/// keeps a few numbers per episode, so its memory grows with the episode count, not the
/// steps. `add` in any split gives what [`DatasetStats::of`] gives on the whole batch.
#[derive(Debug, Clone, Default)]
pub struct StatsBuilder {
    episodes: Vec<EpisodeFacts>,
}

impl StatsBuilder {
    pub fn add(&mut self, batch: &TrajectoryBatch) {
        self.episodes
            .extend(batch.iter_episodes().map(|e| EpisodeFacts {
                policy: e.meta.policy.clone(),
                steps: e.len(),
                raw_len: e.meta.raw_len,
                stop_index: e.meta.stop_index,
                truly_unsafe: e.meta.true_first_unsafe.is_some(),
                terminated: e.rows.clone().any(|r| batch.terminated[r]),
                reward_return: e.reward_return(),
            }));
    }

    pub fn finish(&self) -> DatasetStats {
        let eps = &self.episodes;
        let all: Vec<usize> = (0..eps.len()).collect();
        let mut groups: BTreeMap<String, Vec<usize>> = BTreeMap::new();
        for (i, e) in eps.iter().enumerate() {
            groups.entry(e.policy.clone()).or_default().push(i);
        }
        let max_len = eps.iter().map(|e| e.raw_len as usize).max().unwrap_or(0);
        let mut stop_histogram = vec![0; max_len];
        for e in eps {
            if let Some(s) = e.stop_index {
                stop_histogram[s as usize] += 1;
            }
        }
        DatasetStats {
            all: group(eps, &all),
            by_policy: groups
                .into_iter()
                .map(|(k, v)| (k, group(eps, &v)))
                .collect(),
            stop_histogram,
        }
    }
}

fn group(eps: &[EpisodeFacts], idx: &[usize]) -> GroupStats {
    let n = idx.len().max(1) as f64;
    let share = |pred: &dyn Fn(&EpisodeFacts) -> bool| {
        idx.iter().filter(|&&i| pred(&eps[i])).count() as f64 / n
    };
    let stops: Vec<f64> = idx
        .iter()
        .filter_map(|&i| eps[i].stop_index)
        .map(f64::from)
        .collect();
    GroupStats {
        episodes: idx.len(),
        steps: idx.iter().map(|&i| eps[i].steps).sum(),
        unsafe_share: share(&|e| e.stop_index.is_some()),
        true_unsafe_share: share(&|e| e.truly_unsafe),
        terminated_share: share(&|e| e.terminated),
        stop_at_step0_share: share(&|e| e.stop_index == Some(0)),
        stop_index: Summary::of(&stops),
        returns: Summary::of(
            &idx.iter()
                .map(|&i| eps[i].reward_return)
                .collect::<Vec<_>>(),
        ),
        lengths: Summary::of(&idx.iter().map(|&i| eps[i].steps as f64).collect::<Vec<_>>()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::batch::RawEpisode;
    use crate::labeler::StopLabeler;

    #[test]
    fn percentiles_match_numpy() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(percentile_sorted(&v, 50.0), 2.5);
        assert_eq!(percentile_sorted(&v, 0.0), 1.0);
        assert_eq!(percentile_sorted(&v, 100.0), 4.0);
        assert!((percentile_sorted(&v, 10.0) - 1.3).abs() < 1e-12);
    }

    #[test]
    fn shares_and_histogram() {
        let mut b = TrajectoryBatch::new(1, 1);
        for (id, unsafe_at, policy) in [
            (0, Some(0), "a"),
            (1, Some(3), "a"),
            (2, None, "b"),
            (3, None, "b"),
        ] {
            let mut r = RawEpisode::default();
            for t in 0..5 {
                r.observations.push(0.0);
                r.next_observations.push(0.0);
                r.actions.push(0.0);
                r.rewards.push(1.0);
                r.terminated.push(false);
                r.truncated.push(t == 4);
                r.gt_unsafe.push(Some(t) == unsafe_at);
            }
            let l = StopLabeler::default().label(&r.gt_unsafe, 0);
            b.push_labeled(&r, &l, id, policy).unwrap();
        }
        let s = DatasetStats::of(&b);
        assert_eq!(s.all.episodes, 4);
        assert_eq!(s.all.unsafe_share, 0.5);
        assert_eq!(s.all.stop_at_step0_share, 0.25);
        assert_eq!(s.stop_histogram, vec![1, 0, 0, 1, 0]);
        assert_eq!(s.by_policy["a"].unsafe_share, 1.0);
        assert_eq!(s.by_policy["b"].returns.mean, 5.0);
        assert_eq!(s.all.steps, 1 + 4 + 5 + 5);
        // the same statistics from the batch seen in two windows
        let mut w = StatsBuilder::default();
        w.add(&b.select(|i, _| i < 3));
        w.add(&b.select(|i, _| i >= 3));
        assert_eq!(w.finish(), s);
        assert_eq!(b.select(|_, _| true), b);
    }
}
