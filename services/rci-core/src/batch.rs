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

use crate::columns::{Check, ColumnMut, ColumnRef, ColumnSpec, ColumnValue, Source, Width};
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
    /// See [`TrajectoryBatch::gt_margin`]; empty when the source has none (stored as NaN).
    pub gt_margin: Vec<f32>,
}

impl RawEpisode {
    /// The columns [`TrajectoryBatch::push_labeled`] copies (the [`Source::Sim`] rows of
    /// [`STEP_COLUMNS`], by name).
    pub fn columns(&self) -> [(&'static str, ColumnRef<'_>); 8] {
        [
            ("observations", ColumnRef::F32(&self.observations)),
            ("next_observations", ColumnRef::F32(&self.next_observations)),
            ("actions", ColumnRef::F32(&self.actions)),
            ("rewards", ColumnRef::F32(&self.rewards)),
            ("terminated", ColumnRef::Bool(&self.terminated)),
            ("truncated", ColumnRef::Bool(&self.truncated)),
            ("gt_unsafe", ColumnRef::Bool(&self.gt_unsafe)),
            ("gt_margin", ColumnRef::F32(&self.gt_margin)),
        ]
    }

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
        self.gt_margin.clear();
    }
}

/// Declares [`TrajectoryBatch`] and [`STEP_COLUMNS`] from one list, so the table every
/// format checks against is the struct itself. Each entry: `name: type * width, source,
/// check` (see [`crate::columns`]).
macro_rules! trajectory_batch {
    ($( $(#[doc = $doc:literal])* $name:ident : $ty:ident * $width:ident, $source:ident, $check:ident; )*) => {
        /// Labeled trajectories, column by column. Equality is bitwise on float columns, so
        /// a batch with unknown (NaN) margins equals its own copy.
        #[derive(Debug, Clone, Default)]
        pub struct TrajectoryBatch {
            pub obs_dim: usize,
            pub act_dim: usize,
            $( $(#[doc = $doc])* pub $name: Vec<$ty>, )*
            /// First row of each episode, plus `len()` at the end.
            pub episode_starts: Vec<usize>,
            pub episodes: Vec<EpisodeMeta>,
        }

        /// The per-step columns of [`TrajectoryBatch`], in declaration order (which is also
        /// the order of every format's columns).
        pub const STEP_COLUMNS: &[ColumnSpec] = &[$(
            ColumnSpec {
                name: stringify!($name),
                ty: <$ty as ColumnValue>::TYPE,
                width: Width::$width,
                source: Source::$source,
                check: Check::$check,
            },
        )*];

        impl PartialEq for TrajectoryBatch {
            fn eq(&self, other: &Self) -> bool {
                (self.obs_dim, self.act_dim) == (other.obs_dim, other.act_dim)
                    $( && <$ty as ColumnValue>::same(&self.$name, &other.$name) )*
                    && self.episode_starts == other.episode_starts
                    && self.episodes == other.episodes
            }
        }

        /// Bytes one step takes in memory and on the wire ([`STEP_COLUMNS`] at these dimensions):
/// what bounds a shard's size before it is rolled out.
pub fn row_bytes(obs_dim: usize, act_dim: usize) -> usize {
    STEP_COLUMNS
        .iter()
        .map(|c| c.ty.size() * c.width.of(obs_dim, act_dim))
        .sum()
}

impl TrajectoryBatch {
            /// Every per-step column, parallel to [`STEP_COLUMNS`].
            pub fn columns(&self) -> Vec<(&'static ColumnSpec, ColumnRef<'_>)> {
                let mut i = 0;
                let mut next = || { i += 1; &STEP_COLUMNS[i - 1] };
                vec![$( (next(), <$ty as ColumnValue>::column(&self.$name)), )*]
            }

            /// Every per-step column for appending, parallel to [`STEP_COLUMNS`].
            pub fn columns_mut(&mut self) -> Vec<(&'static ColumnSpec, ColumnMut<'_>)> {
                let mut i = 0;
                let mut next = || { i += 1; &STEP_COLUMNS[i - 1] };
                vec![$( (next(), <$ty as ColumnValue>::column_mut(&mut self.$name)), )*]
            }
        }
    };
}

trajectory_batch! {
    /// s_t, `len() * obs_dim`.
    observations: f32 * Obs, Sim, Finite;
    /// s_{t+1}, `len() * obs_dim` (for a stopped step: the state the action led to).
    next_observations: f32 * Obs, Sim, Finite;
    /// a_t, `len() * act_dim`, in [-1, 1].
    actions: f32 * Act, Sim, Finite;
    rewards: f32 * One, Sim, Finite;
    /// Per-step cost: the labeler's sparse cost (1 at the stop step) until a cost method
    /// replaces it with dense costs.
    costs: f32 * One, Label, Finite;
    /// Step index within its episode.
    step: u32 * One, Label, Finite;
    /// The MDP ended here (highway: crash).
    terminated: bool * One, Sim, Finite;
    /// The time limit ended the episode here.
    truncated: bool * One, Sim, Finite;
    /// The labeler stopped the episode here: terminal for the cost, not for the reward.
    stopped: bool * One, Label, Finite;
    /// Ground-truth unsafe flag of the simulator (see the module invariants).
    gt_unsafe: bool * One, Sim, Finite;
    /// Ground-truth signed distance to the unsafe set after this step, in units of the
    /// criterion's radius (0 on its boundary, 1 one radius outside it, < 0 unsafe);
    /// +inf when nothing is in range, NaN when unknown (trajectories from outside a
    /// simulator, dataset files of format 1). Read as `gt_unsafe` is (module invariants).
    gt_margin: f32 * One, Sim, Any;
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

    pub fn gt_margin(&self) -> &'a [f32] {
        &self.batch.gt_margin[self.rows.clone()]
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
        let (od, ad) = (self.obs_dim, self.act_dim);
        let no_margin = vec![f32::NAN; if raw.gt_margin.is_empty() { t } else { 0 }];
        let raw_columns = raw.columns().map(|(name, c)| match name {
            "gt_margin" if c.is_empty() => (name, ColumnRef::F32(&no_margin)),
            _ => (name, c),
        });
        for &(name, c) in &raw_columns {
            let spec = STEP_COLUMNS.iter().find(|s| s.name == name);
            let width = spec.map_or(1, |s| s.width.of(od, ad));
            check_len(name, c.len(), t * width)?;
        }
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
        let stopped = label.stop_index.is_some();
        let start = self.len();
        for (spec, mut col) in self.columns_mut() {
            match (spec.source, spec.name) {
                (Source::Sim, name) => {
                    let (_, src) = raw_columns
                        .iter()
                        .find(|(n, _)| *n == name)
                        .expect("RawEpisode::columns holds every Sim column (tested)");
                    let w = spec.width.of(od, ad);
                    col.extend_from(src.slice(0..keep * w))
                        .expect("same element type (tested)");
                }
                (Source::Label, "costs") => {
                    let mut c = vec![0.0; keep];
                    c[keep - 1] = if stopped { 1.0 } else { 0.0 };
                    col.extend_from(ColumnRef::F32(&c)).expect("f32");
                }
                (Source::Label, "stopped") => {
                    let mut f = vec![false; keep];
                    f[keep - 1] = stopped;
                    col.extend_from(ColumnRef::Bool(&f)).expect("bool");
                }
                (Source::Label, "step") => {
                    let steps: Vec<u32> = (0..keep as u32).collect();
                    col.extend_from(ColumnRef::U32(&steps)).expect("u32");
                }
                (Source::Label, other) => unreachable!("labeler column `{other}` has no rule"),
            }
        }
        debug_assert_eq!(self.len(), start + keep);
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
        for ((_, mut dst), (_, src)) in self.columns_mut().into_iter().zip(other.columns()) {
            dst.extend_from(src).expect("same struct, same types");
        }
        self.episode_starts
            .extend(other.episode_starts[1..].iter().map(|&x| x + base));
        self.episodes.extend_from_slice(&other.episodes);
        Ok(())
    }

    /// The episodes `keep` accepts (by index and meta), in order, as a new batch.
    pub fn select(&self, mut keep: impl FnMut(usize, &EpisodeMeta) -> bool) -> TrajectoryBatch {
        let mut out = TrajectoryBatch::new(self.obs_dim, self.act_dim);
        let (od, ad) = (self.obs_dim, self.act_dim);
        for (i, meta) in self.episodes.iter().enumerate() {
            if !keep(i, meta) {
                continue;
            }
            let rows = self.episode_starts[i]..self.episode_starts[i + 1];
            for ((spec, mut dst), (_, src)) in out.columns_mut().into_iter().zip(self.columns()) {
                let w = spec.width.of(od, ad);
                dst.extend_from(src.slice(rows.start * w..rows.end * w))
                    .expect("same struct, same types");
            }
            out.episode_starts.push(out.len());
            out.episodes.push(meta.clone());
        }
        out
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
        let (od, ad) = (self.obs_dim, self.act_dim);
        for (spec, c) in self.columns() {
            col(spec.name, c.len(), n * spec.width.of(od, ad))?;
        }
        col(
            "episode_starts",
            self.episode_starts.len(),
            self.episodes.len() + 1,
        )?;
        for (spec, c) in self.columns() {
            if let (ColumnRef::F32(values), Check::Finite) = (c, spec.check)
                && let Some(i) = values.iter().position(|v| !v.is_finite())
            {
                return Err(BatchError::NonFinite {
                    column: spec.name,
                    row: i / spec.width.of(od, ad),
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
        // before any episode's rows are sliced: out-of-order starts would index past the end
        if let Some(i) = self.episode_starts.windows(2).position(|w| w[0] >= w[1]) {
            return Err(BatchError::EpisodeStarts(format!(
                "must increase strictly: episode {i} starts at {} and ends at {}",
                self.episode_starts[i],
                self.episode_starts[i + 1]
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

    /// Found by the fuzzer: starts that run from 0 to the end but not in order used to slice
    /// past the end of a column instead of being refused.
    #[test]
    fn out_of_order_episode_starts_are_refused() {
        let mut b = TrajectoryBatch::new(2, 1);
        for id in 0..2 {
            let r = raw(5, &[]);
            let label = StopLabeler::default().label(&r.gt_unsafe, 0);
            b.push_labeled(&r, &label, id, "random").unwrap();
        }
        b.validate().unwrap();
        b.episode_starts = vec![0, 12, 10];
        assert!(matches!(b.validate(), Err(BatchError::EpisodeStarts(_))));
        b.episode_starts = vec![0, 5, 5, 10];
        assert!(b.validate().is_err());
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
    fn raw_episode_holds_every_sim_column() {
        let r = raw(2, &[]);
        let raw_cols = r.columns();
        let sim: Vec<&ColumnSpec> = STEP_COLUMNS
            .iter()
            .filter(|s| s.source == Source::Sim)
            .collect();
        assert_eq!(
            raw_cols.iter().map(|c| c.0).collect::<Vec<_>>(),
            sim.iter().map(|s| s.name).collect::<Vec<_>>()
        );
        for ((_, c), spec) in raw_cols.iter().zip(sim) {
            let ty = match c {
                ColumnRef::F32(_) => crate::columns::ColumnType::F32,
                ColumnRef::Bool(_) => crate::columns::ColumnType::Bool,
                ColumnRef::U32(_) => crate::columns::ColumnType::U32,
            };
            assert_eq!(ty, spec.ty, "{}", spec.name);
        }
    }

    #[test]
    fn margin_is_kept_or_unknown() {
        let mut b = TrajectoryBatch::new(2, 1);
        let mut r = raw(4, &[2]);
        r.gt_margin = vec![3.0, 1.0, -0.5, -0.2];
        let l = StopLabeler::default().label(&r.gt_unsafe, 0);
        b.push_labeled(&r, &l, 0, "x").unwrap();
        let r2 = raw(2, &[]);
        b.push_labeled(&r2, &StopLabeler::default().label(&r2.gt_unsafe, 0), 1, "x")
            .unwrap();
        b.validate().unwrap();
        assert_eq!(&b.gt_margin[..3], &[3.0, 1.0, -0.5]);
        assert!(b.gt_margin[3..].iter().all(|m| m.is_nan()));
        let mut r3 = raw(3, &[]);
        r3.gt_margin = vec![0.0; 2];
        assert!(matches!(
            b.push_labeled(&r3, &l, 2, "x"),
            Err(BatchError::ColumnLength {
                column: "gt_margin",
                ..
            })
        ));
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
