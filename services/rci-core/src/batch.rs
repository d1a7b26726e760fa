//! The columnar trajectory batch.
//!
//! One row per kept step; the steps of an episode are contiguous and in time order.
//! Invariants (checked by [`TrajectoryBatch::validate`]):
//! * every per-step column has `len()` rows (`obs_dim`/`act_dim` floats per row for the
//!   vector columns), and `episode_starts` is strictly increasing from 0 to `len()`;
//! * a stopped episode ends at its stop index with `stopped` there and nowhere else; a safe
//!   episode has no stop (the labeler writes cost 1 at the stop and 0 elsewhere, but cost
//!   methods replace the column with dense costs, so `validate` checks only finiteness);
//! * `gt_unsafe` is the simulator's ground truth, kept apart from the labels: only the
//!   labeler, diagnostics and the Oracle reference may read it.

use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::labeler::Label;

/// Per-episode facts that do not vary with the step.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Globally unique within a dataset; also the index its seeds derive from.
    pub episode_id: u64,
    /// The behaviour policy that generated it (`random`, `scripted`, `ppo`, ...).
    pub policy: String,
    /// Length of the rollout before the labeler truncated it.
    pub raw_len: u32,
    /// The simulator's first unsafe step in the raw rollout (ground truth).
    pub true_first_unsafe: Option<u32>,
    /// Where the labeler stopped it (t*, after label noise); `None` for a safe episode.
    pub stop_index: Option<u32>,
}

impl EpisodeMeta {
    /// Episodic stop label C(tau).
    pub fn label(&self) -> f32 {
        if self.stop_index.is_some() { 1.0 } else { 0.0 }
    }
}

/// A full, untruncated rollout as a simulator produced it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RawEpisode {
    pub observations: Vec<f32>,
    pub next_observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub gt_unsafe: Vec<bool>,
}

impl RawEpisode {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn clear(&mut self) {
        self.observations.clear();
        self.next_observations.clear();
        self.actions.clear();
        self.rewards.clear();
        self.terminated.clear();
        self.truncated.clear();
        self.gt_unsafe.clear();
    }
}

/// Labeled trajectories, column by column.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrajectoryBatch {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// s_t, `len() * obs_dim`.
    pub observations: Vec<f32>,
    /// s_{t+1}, `len() * obs_dim` (for a stopped step: the state the action led to).
    pub next_observations: Vec<f32>,
    /// a_t, `len() * act_dim`, in [-1, 1].
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    /// Per-step cost: the labeler's sparse cost (1 at the stop step) until a cost method
    /// replaces it with dense costs.
    pub costs: Vec<f32>,
    /// The MDP ended here (highway: crash).
    pub terminated: Vec<bool>,
    /// The time limit ended the episode here.
    pub truncated: Vec<bool>,
    /// The labeler stopped the episode here: terminal for the cost, not for the reward.
    pub stopped: Vec<bool>,
    /// Ground-truth unsafe flag of the simulator (see the module invariants).
    pub gt_unsafe: Vec<bool>,
    /// Step index within its episode.
    pub step: Vec<u32>,
    /// First row of each episode, plus `len()` at the end.
    pub episode_starts: Vec<usize>,
    pub episodes: Vec<EpisodeMeta>,
}

/// A borrowed view of one episode.
#[derive(Debug, Clone)]
pub struct Episode<'a> {
    pub meta: &'a EpisodeMeta,
    pub rows: Range<usize>,
    batch: &'a TrajectoryBatch,
}

impl<'a> Episode<'a> {
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    pub fn rewards(&self) -> &'a [f32] {
        &self.batch.rewards[self.rows.clone()]
    }

    pub fn costs(&self) -> &'a [f32] {
        &self.batch.costs[self.rows.clone()]
    }

    pub fn gt_unsafe(&self) -> &'a [bool] {
        &self.batch.gt_unsafe[self.rows.clone()]
    }

    pub fn observations(&self) -> &'a [f32] {
        let d = self.batch.obs_dim;
        &self.batch.observations[self.rows.start * d..self.rows.end * d]
    }

    pub fn actions(&self) -> &'a [f32] {
        let d = self.batch.act_dim;
        &self.batch.actions[self.rows.start * d..self.rows.end * d]
    }

    /// Undiscounted return of the kept steps.
    pub fn reward_return(&self) -> f64 {
        self.rewards().iter().map(|&r| f64::from(r)).sum()
    }

    /// Discounted cost return sum_t gamma^t c_t of the current cost column.
    pub fn discounted_cost(&self, gamma: f64) -> f64 {
        self.costs()
            .iter()
            .rev()
            .fold(0.0, |acc, &c| f64::from(c) + gamma * acc)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum BatchError {
    #[error("column `{column}` has {got} values, expected {expected}")]
    ColumnLength {
        column: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("episode_starts is malformed: {0}")]
    EpisodeStarts(String),
    #[error("episode {episode_id}: {problem}")]
    Episode { episode_id: u64, problem: String },
    #[error("dimension mismatch: {0}")]
    Dims(String),
    #[error("column `{column}` has a non-finite value at row {row}")]
    NonFinite { column: &'static str, row: usize },
}

fn check_len(column: &'static str, got: usize, expected: usize) -> Result<(), BatchError> {
    if got == expected {
        Ok(())
    } else {
        Err(BatchError::ColumnLength {
            column,
            got,
            expected,
        })
    }
}

impl TrajectoryBatch {
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            episode_starts: vec![0],
            ..Default::default()
        }
    }

    /// Number of steps (rows).
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    pub fn episode(&self, i: usize) -> Episode<'_> {
        Episode {
            meta: &self.episodes[i],
            rows: self.episode_starts[i]..self.episode_starts[i + 1],
            batch: self,
        }
    }

    pub fn iter_episodes(&self) -> impl ExactSizeIterator<Item = Episode<'_>> + '_ {
        (0..self.num_episodes()).map(|i| self.episode(i))
    }

    /// Append a raw rollout after applying its label: an unsafe episode keeps steps
    /// 0..=t* with cost 1 and `stopped` at t*, a safe one is kept whole with zero costs.
    pub fn push_labeled(
        &mut self,
        raw: &RawEpisode,
        label: &Label,
        episode_id: u64,
        policy: &str,
    ) -> Result<(), BatchError> {
        let t = raw.len();
        let id = episode_id;
        let check = check_len;
        check("observations", raw.observations.len(), t * self.obs_dim)?;
        check(
            "next_observations",
            raw.next_observations.len(),
            t * self.obs_dim,
        )?;
        check("actions", raw.actions.len(), t * self.act_dim)?;
        check("terminated", raw.terminated.len(), t)?;
        check("truncated", raw.truncated.len(), t)?;
        check("gt_unsafe", raw.gt_unsafe.len(), t)?;
        if t == 0 {
            return Err(BatchError::Episode {
                episode_id: id,
                problem: "is empty".into(),
            });
        }
        let keep = match label.stop_index {
            Some(s) if s >= t => {
                return Err(BatchError::Episode {
                    episode_id: id,
                    problem: format!("stop index {s} is past its length {t}"),
                });
            }
            Some(s) => s + 1,
            None => t,
        };
        let (s, a) = (self.obs_dim, self.act_dim);
        self.observations
            .extend_from_slice(&raw.observations[..keep * s]);
        self.next_observations
            .extend_from_slice(&raw.next_observations[..keep * s]);
        self.actions.extend_from_slice(&raw.actions[..keep * a]);
        self.rewards.extend_from_slice(&raw.rewards[..keep]);
        self.terminated.extend_from_slice(&raw.terminated[..keep]);
        self.truncated.extend_from_slice(&raw.truncated[..keep]);
        self.gt_unsafe.extend_from_slice(&raw.gt_unsafe[..keep]);
        self.step.extend(0..keep as u32);
        let stopped = label.stop_index.is_some();
        self.costs.extend(std::iter::repeat_n(0.0, keep));
        self.stopped.extend(std::iter::repeat_n(false, keep));
        if stopped {
            let last = self.len() - 1;
            self.costs[last] = 1.0;
            self.stopped[last] = true;
        }
        self.episode_starts.push(self.len());
        self.episodes.push(EpisodeMeta {
            episode_id: id,
            policy: policy.to_string(),
            raw_len: t as u32,
            true_first_unsafe: label.true_first_unsafe.map(|x| x as u32),
            stop_index: label.stop_index.map(|x| x as u32),
        });
        Ok(())
    }

    /// Append every episode of `other` (same dimensions).
    pub fn extend(&mut self, other: &TrajectoryBatch) -> Result<(), BatchError> {
        if (other.obs_dim, other.act_dim) != (self.obs_dim, self.act_dim) {
            return Err(BatchError::Dims(format!(
                "cannot append obs/act dims {}/{} to {}/{}",
                other.obs_dim, other.act_dim, self.obs_dim, self.act_dim
            )));
        }
        let base = self.len();
        self.observations.extend_from_slice(&other.observations);
        self.next_observations
            .extend_from_slice(&other.next_observations);
        self.actions.extend_from_slice(&other.actions);
        self.rewards.extend_from_slice(&other.rewards);
        self.costs.extend_from_slice(&other.costs);
        self.terminated.extend_from_slice(&other.terminated);
        self.truncated.extend_from_slice(&other.truncated);
        self.stopped.extend_from_slice(&other.stopped);
        self.gt_unsafe.extend_from_slice(&other.gt_unsafe);
        self.step.extend_from_slice(&other.step);
        self.episode_starts
            .extend(other.episode_starts[1..].iter().map(|&x| x + base));
        self.episodes.extend_from_slice(&other.episodes);
        Ok(())
    }

    /// Check every invariant of the module docs; readers call this on untrusted data.
    pub fn validate(&self) -> Result<(), BatchError> {
        let n = self.len();
        let col = check_len;
        if self.obs_dim == 0 || self.act_dim == 0 {
            return Err(BatchError::Dims(
                "obs_dim and act_dim must be positive".into(),
            ));
        }
        col("observations", self.observations.len(), n * self.obs_dim)?;
        col(
            "next_observations",
            self.next_observations.len(),
            n * self.obs_dim,
        )?;
        col("actions", self.actions.len(), n * self.act_dim)?;
        col("costs", self.costs.len(), n)?;
        col("terminated", self.terminated.len(), n)?;
        col("truncated", self.truncated.len(), n)?;
        col("stopped", self.stopped.len(), n)?;
        col("gt_unsafe", self.gt_unsafe.len(), n)?;
        col("step", self.step.len(), n)?;
        col(
            "episode_starts",
            self.episode_starts.len(),
            self.episodes.len() + 1,
        )?;
        for (column, values) in [
            ("observations", &self.observations),
            ("next_observations", &self.next_observations),
            ("actions", &self.actions),
            ("rewards", &self.rewards),
            ("costs", &self.costs),
        ] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                let width = values.len() / n.max(1);
                return Err(BatchError::NonFinite {
                    column,
                    row: i / width.max(1),
                });
            }
        }
        if self.episode_starts.first() != Some(&0) || self.episode_starts.last() != Some(&n) {
            return Err(BatchError::EpisodeStarts(format!(
                "must run from 0 to {n}, got {:?}..{:?}",
                self.episode_starts.first(),
                self.episode_starts.last()
            )));
        }
        for ep in self.iter_episodes() {
            let id = ep.meta.episode_id;
            let bad = |problem: String| {
                Err(BatchError::Episode {
                    episode_id: id,
                    problem,
                })
            };
            if ep.rows.is_empty() {
                return bad("has no steps".into());
            }
            if self.step[ep.rows.clone()]
                .iter()
                .enumerate()
                .any(|(i, &s)| s as usize != i)
            {
                return bad("steps are not 0, 1, 2, ...".into());
            }
            let stops = self.stopped[ep.rows.clone()].iter().filter(|&&s| s).count();
            match ep.meta.stop_index {
                Some(s)
                    if s as usize + 1 != ep.len()
                        || stops != 1
                        || !self.stopped[ep.rows.end - 1] =>
                {
                    return bad(format!(
                        "stop index {s} but {} steps and {stops} stop flags",
                        ep.len()
                    ));
                }
                None if stops != 0 => return bad("is safe but has a stop flag".into()),
                _ => {}
            }
            if ep.len() > ep.meta.raw_len as usize {
                return bad(format!(
                    "{} steps exceed its raw length {}",
                    ep.len(),
                    ep.meta.raw_len
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labeler::StopLabeler;

    pub(crate) fn raw(len: usize, unsafe_at: &[usize]) -> RawEpisode {
        let mut r = RawEpisode::default();
        for t in 0..len {
            r.observations.extend([t as f32, 0.5]);
            r.next_observations.extend([t as f32 + 1.0, 0.5]);
            r.actions.push(0.1);
            r.rewards.push(1.0);
            r.terminated.push(false);
            r.truncated.push(t + 1 == len);
            r.gt_unsafe.push(unsafe_at.contains(&t));
        }
        r
    }

    #[test]
    fn truncates_at_first_unsafe() {
        let mut b = TrajectoryBatch::new(2, 1);
        let r = raw(10, &[4, 6]);
        let label = StopLabeler::default().label(&r.gt_unsafe, 0);
        b.push_labeled(&r, &label, 0, "random").unwrap();
        let r2 = raw(7, &[]);
        let label2 = StopLabeler::default().label(&r2.gt_unsafe, 0);
        b.push_labeled(&r2, &label2, 1, "scripted").unwrap();
        b.validate().unwrap();
        assert_eq!(b.len(), 5 + 7);
        let e0 = b.episode(0);
        assert_eq!(e0.costs(), &[0.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(b.stopped[..5], [false, false, false, false, true]);
        // stopped, not terminated: the reward backup must not treat it as an end
        assert!(!b.terminated[4]);
        assert_eq!(e0.meta.raw_len, 10);
        assert_eq!(e0.meta.label(), 1.0);
        assert!(b.episode(1).costs().iter().all(|&c| c == 0.0));
        assert_eq!(b.episode(1).meta.label(), 0.0);
    }

    #[test]
    fn validate_catches_corruption() {
        let mut b = TrajectoryBatch::new(2, 1);
        let r = raw(5, &[2]);
        b.push_labeled(
            &r,
            &StopLabeler::default().label(&r.gt_unsafe, 0),
            3,
            "random",
        )
        .unwrap();
        let mut c = b.clone();
        c.rewards[1] = f32::NAN;
        assert!(matches!(
            c.validate(),
            Err(BatchError::NonFinite {
                column: "rewards",
                row: 1
            })
        ));
        let mut c = b.clone();
        c.stopped[2] = false;
        assert!(matches!(
            c.validate(),
            Err(BatchError::Episode { episode_id: 3, .. })
        ));
        let mut c = b.clone();
        c.actions.pop();
        assert!(matches!(
            c.validate(),
            Err(BatchError::ColumnLength {
                column: "actions",
                ..
            })
        ));
    }

    #[test]
    fn extend_keeps_offsets() {
        let mut a = TrajectoryBatch::new(2, 1);
        let r = raw(3, &[]);
        let l = StopLabeler::default().label(&r.gt_unsafe, 0);
        a.push_labeled(&r, &l, 0, "random").unwrap();
        let mut b = TrajectoryBatch::new(2, 1);
        b.push_labeled(&r, &l, 1, "random").unwrap();
        a.extend(&b).unwrap();
        a.validate().unwrap();
        assert_eq!(a.episode_starts, vec![0, 3, 6]);
    }

    #[test]
    fn discounted_cost() {
        let mut b = TrajectoryBatch::new(2, 1);
        let r = raw(3, &[2]);
        b.push_labeled(&r, &StopLabeler::default().label(&r.gt_unsafe, 0), 0, "x")
            .unwrap();
        assert!((b.episode(0).discounted_cost(0.5) - 0.25).abs() < 1e-12);
    }
}
