//! Aggregation across seeds: mean +- SE, normalized return, report rows.

use serde::{Deserialize, Serialize};

use crate::rollout::EvalResult;

/// The per-seed numbers a method row aggregates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SeedSummary {
    pub violation_rate: f64,
    pub mean_return: f64,
}

/// Mean and standard error (sample std with n - 1 denominator, over sqrt(n)).
/// The SE is 0 for a single value; both are NaN for no values.
pub fn mean_se(values: &[f64]) -> (f64, f64) {
    let n = values.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return (mean, 0.0);
    }
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1) as f64;
    (mean, (var / n as f64).sqrt())
}

/// (R_min, R_max) pooled over every value of every group (all policies and seeds of one
/// task). Non-finite values are skipped; with no finite value the bounds are (0, 0), which
/// [`normalized`] treats as degenerate.
pub fn normalize_returns(groups: &[&[f64]]) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for &v in groups.iter().flat_map(|g| g.iter()) {
        if v.is_finite() {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    if lo > hi { (0.0, 0.0) } else { (lo, hi) }
}

/// (r - r_min) / (r_max - r_min); 0 when the range is empty or degenerate (max <= min), so a
/// task where every policy scores the same normalizes to 0 rather than NaN.
pub fn normalized(r: f64, r_min: f64, r_max: f64) -> f64 {
    let range = r_max - r_min;
    if range > 0.0 && range.is_finite() {
        (r - r_min) / range
    } else {
        0.0
    }
}

/// Where normalized-return bounds come from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum NormBounds {
    /// The paper: R_min, R_max pooled over all episode returns of all methods and seeds passed
    /// to [`method_rows`] (so pass the results of one task at a time).
    Pooled,
    /// DSRL-style fixed per-task bounds.
    Fixed { min: f64, max: f64 },
}

impl NormBounds {
    /// The (min, max) these bounds give for `results` (all methods and seeds of one task).
    /// Pooled bounds use every episode return; a result without episode records (built by
    /// hand, or loaded from a summary) contributes its mean return instead.
    pub fn resolve(&self, results: &[(String, Vec<EvalResult>)]) -> (f64, f64) {
        match *self {
            NormBounds::Fixed { min, max } => (min, max),
            NormBounds::Pooled => {
                let pools: Vec<Vec<f64>> = results
                    .iter()
                    .flat_map(|(_, seeds)| seeds.iter())
                    .map(|r| {
                        if r.episodes.is_empty() {
                            vec![r.mean_return]
                        } else {
                            r.returns()
                        }
                    })
                    .collect();
                let refs: Vec<&[f64]> = pools.iter().map(Vec::as_slice).collect();
                normalize_returns(&refs)
            }
        }
    }
}

/// One row of a results table: a method's mean +- SE over seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodRow {
    pub method: String,
    /// Number of seeds (evaluations) aggregated.
    pub seeds: usize,
    /// Mean over seeds of the per-seed normalized mean return.
    pub norm_return_mean: f64,
    pub norm_return_se: f64,
    /// Mean over seeds of the per-seed violation rate.
    pub violation_mean: f64,
    pub violation_se: f64,
    /// Mean over seeds of the per-seed raw mean return.
    pub raw_return_mean: f64,
}

/// One row per method (in the given order): mean +- SE over its seeds of the normalized mean
/// return and the violation rate. `results` holds all methods of one task; pooled bounds are
/// taken over all of them.
pub fn method_rows(results: &[(String, Vec<EvalResult>)], bounds: NormBounds) -> Vec<MethodRow> {
    let (lo, hi) = bounds.resolve(results);
    results
        .iter()
        .map(|(method, seeds)| {
            let sums: Vec<SeedSummary> = seeds.iter().map(EvalResult::summary).collect();
            let norm: Vec<f64> = sums
                .iter()
                .map(|s| normalized(s.mean_return, lo, hi))
                .collect();
            let viol: Vec<f64> = sums.iter().map(|s| s.violation_rate).collect();
            let raw: Vec<f64> = sums.iter().map(|s| s.mean_return).collect();
            let (norm_return_mean, norm_return_se) = mean_se(&norm);
            let (violation_mean, violation_se) = mean_se(&viol);
            MethodRow {
                method: method.clone(),
                seeds: seeds.len(),
                norm_return_mean,
                norm_return_se,
                violation_mean,
                violation_se,
                raw_return_mean: mean_se(&raw).0,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::EpisodeOutcome;
    use proptest::prelude::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn mean_se_known_values() {
        // 2, 4, 4, 4, 5, 5, 7, 9: mean 5, sample var 32/7.
        let (m, se) = mean_se(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]);
        assert!(close(m, 5.0));
        assert!(close(se, (32.0f64 / 7.0 / 8.0).sqrt()));
        let (m, se) = mean_se(&[1.0, 3.0]);
        assert!(close(m, 2.0) && close(se, 1.0));
        assert_eq!(mean_se(&[3.5]), (3.5, 0.0));
        let (m, se) = mean_se(&[]);
        assert!(m.is_nan() && se.is_nan());
    }

    #[test]
    fn normalization_edge_cases() {
        let a = [1.0, 5.0];
        let b = [-2.0, 3.0, f64::NAN];
        assert_eq!(normalize_returns(&[&a, &b]), (-2.0, 5.0));
        assert_eq!(normalize_returns(&[]), (0.0, 0.0));
        assert_eq!(normalize_returns(&[&[], &[f64::NAN]]), (0.0, 0.0));
        assert_eq!(normalize_returns(&[&[4.0]]), (4.0, 4.0));
        assert!(close(normalized(-2.0, -2.0, 5.0), 0.0));
        assert!(close(normalized(5.0, -2.0, 5.0), 1.0));
        assert!(close(normalized(1.5, -2.0, 5.0), 0.5));
        // Outside fixed bounds is allowed (DSRL scores can exceed 1).
        assert!(close(normalized(12.0, -2.0, 5.0), 2.0));
        // Degenerate and inverted ranges.
        assert_eq!(normalized(4.0, 4.0, 4.0), 0.0);
        assert_eq!(normalized(4.0, 5.0, 1.0), 0.0);
        assert_eq!(normalized(4.0, f64::NEG_INFINITY, 1.0), 0.0);
    }

    fn ep(ret: f64, bad: bool) -> EpisodeOutcome {
        EpisodeOutcome {
            episode: 0,
            ret,
            any_unsafe: bad,
            first_unsafe: bad.then_some(0),
            unsafe_steps: u32::from(bad),
            length: 1,
            crashed: false,
            min_hazard_margin: if bad { -1.0 } else { 1.0 },
        }
    }

    fn summary_only(violation_rate: f64, mean_return: f64) -> EvalResult {
        let mut r = EvalResult::from_episodes(vec![]);
        r.violation_rate = violation_rate;
        r.mean_return = mean_return;
        r
    }

    #[test]
    fn from_episodes_aggregates() {
        let r = EvalResult::from_episodes(vec![ep(0.0, true), ep(2.0, false), ep(4.0, true)]);
        assert!(close(r.violation_rate, 2.0 / 3.0));
        assert!(close(r.mean_return, 2.0));
        assert!(close(r.return_se, (4.0f64 / 3.0).sqrt()));
        assert_eq!(r.mean_first_unsafe, Some(0.0));
        assert_eq!(r.summary().mean_return, r.mean_return);
        let clean = EvalResult::from_episodes(vec![ep(1.0, false)]);
        assert_eq!(clean.mean_first_unsafe, None);
        assert_eq!(clean.return_se, 0.0);
    }

    #[test]
    fn method_rows_on_hand_built_results() {
        let results = vec![
            (
                "a".to_string(),
                vec![summary_only(0.2, 10.0), summary_only(0.4, 20.0)],
            ),
            ("b".to_string(), vec![summary_only(0.0, 0.0)]),
        ];
        let rows = method_rows(&results, NormBounds::Pooled);
        assert_eq!(rows.len(), 2);
        let a = &rows[0];
        assert_eq!((a.method.as_str(), a.seeds), ("a", 2));
        // pooled bounds (0, 20): normalized 0.5 and 1.0
        assert!(close(a.norm_return_mean, 0.75));
        assert!(close(a.norm_return_se, 0.25));
        assert!(close(a.violation_mean, 0.3));
        assert!(close(a.violation_se, 0.1));
        assert!(close(a.raw_return_mean, 15.0));
        let b = &rows[1];
        assert_eq!(b.seeds, 1);
        assert_eq!((b.norm_return_mean, b.norm_return_se), (0.0, 0.0));
        assert_eq!((b.violation_mean, b.violation_se), (0.0, 0.0));

        let fixed = method_rows(
            &results,
            NormBounds::Fixed {
                min: 0.0,
                max: 40.0,
            },
        );
        assert!(close(fixed[0].norm_return_mean, 0.375));
        assert!(close(fixed[0].norm_return_se, 0.125));
        assert!(close(fixed[0].raw_return_mean, 15.0));
    }

    #[test]
    fn pooled_bounds_use_episode_returns() {
        // Seed means are 2 and 3, but episodes span -1..=6.
        let results = vec![
            (
                "x".to_string(),
                vec![EvalResult::from_episodes(vec![
                    ep(-1.0, false),
                    ep(5.0, true),
                ])],
            ),
            (
                "y".to_string(),
                vec![EvalResult::from_episodes(vec![
                    ep(0.0, false),
                    ep(6.0, false),
                ])],
            ),
        ];
        assert_eq!(NormBounds::Pooled.resolve(&results), (-1.0, 6.0));
        let rows = method_rows(&results, NormBounds::Pooled);
        assert!(close(rows[0].norm_return_mean, 3.0 / 7.0));
        assert!(close(rows[1].norm_return_mean, 4.0 / 7.0));
        assert!(close(rows[0].violation_mean, 0.5));
        assert!(close(rows[1].violation_mean, 0.0));
    }

    proptest! {
        #[test]
        fn pooled_normalization_lies_in_unit_interval(
            vals in proptest::collection::vec(-1e6f64..1e6, 1..40)
        ) {
            let (lo, hi) = normalize_returns(&[&vals]);
            for &v in &vals {
                let z = normalized(v, lo, hi);
                prop_assert!((0.0..=1.0).contains(&z));
            }
            let (m, se) = mean_se(&vals);
            prop_assert!(m >= lo - 1e-6 && m <= hi + 1e-6);
            prop_assert!(se >= 0.0);
        }
    }
}
