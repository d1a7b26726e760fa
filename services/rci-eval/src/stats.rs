//! Statistics for comparing methods under the paired design.
//!
//! Every method of an experiment trains with the same seeds, and runs that share a seed share
//! the initialisation, the minibatch stream and the evaluation episodes. Per-seed results of
//! two methods are therefore strongly correlated, and the right unit of comparison is the
//! per-seed *difference*, not two independent means. This module gives:
//!
//! * [`paired`] and [`unpaired`]: the mean difference with its paired standard error, and the
//!   independent-samples SE for comparison (how much the pairing buys).
//! * [`paired_bootstrap`] (and [`paired_bootstrap_results`] on [`EvalResult`]s): a two-stage
//!   (stratified) bootstrap interval of the paired mean difference that resamples seeds and,
//!   within each drawn seed, its evaluation episodes, the same episode indices for both
//!   methods.
//! * rliable's aggregate metrics (Agarwal et al., NeurIPS 2021): [`iqm`],
//!   [`probability_of_improvement`] (with [`probability_safer`] for violation rates, where
//!   lower is better) and [`iqm_interval`], the stratified bootstrap CI over runs.
//! * Power: [`seeds_needed`] and [`detectable_effect`].
//! * [`Verdict`]: reading an interval as better, worse or no detectable difference.
//!
//! Differences are always `a - b` ("method a minus baseline b"). Inputs must be finite;
//! non-finite values are refused with [`StatsError::NonFinite`].

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::aggregate::{mean_se, normalized};
use crate::rollout::EvalResult;

/// Why a statistic could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatsError {
    /// Two inputs that must pair up element by element have different lengths.
    #[error("{what}: lengths differ ({left} vs {right})")]
    LengthMismatch {
        what: &'static str,
        left: usize,
        right: usize,
    },
    /// An input that needs at least one value has none.
    #[error("{0}: no values")]
    Empty(&'static str),
    /// A value is NaN or infinite.
    #[error("{0}: a value is not finite")]
    NonFinite(&'static str),
    /// A score table whose rows (runs) do not all have the same number of tasks.
    #[error("score table: run {run} has {len} tasks, run 0 has {expected}")]
    Ragged {
        run: usize,
        len: usize,
        expected: usize,
    },
    /// The interval level is not strictly between 0 and 1.
    #[error("interval level must lie strictly between 0 and 1, got {0}")]
    Level(f64),
    /// Zero bootstrap replications.
    #[error("the bootstrap needs at least one replication")]
    NoReps,
    /// Two evaluations of one seed that should share their episodes do not.
    #[error("seed {seed}: episode {index} is episode {a} in one result and {b} in the other")]
    EpisodeMismatch {
        seed: usize,
        index: usize,
        a: u64,
        b: u64,
    },
}

fn check_finite(what: &'static str, values: &[f64]) -> Result<(), StatsError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(StatsError::NonFinite(what))
    }
}

// ----------------------------------------------------------------------------------------
// Paired and unpaired differences
// ----------------------------------------------------------------------------------------

/// The paired difference of two methods over shared seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedDiff {
    /// Number of seeds (pairs).
    pub n: usize,
    /// Mean of the per-seed differences `a_i - b_i`.
    pub mean: f64,
    /// Standard error of `mean`: sample standard deviation of the differences (n - 1
    /// denominator) over sqrt(n). NaN for a single seed, where the between-seed spread
    /// cannot be estimated (unlike [`mean_se`], which reports 0 there).
    pub se: f64,
    /// The per-seed differences `a_i - b_i`, in seed order.
    pub per_seed: Vec<f64>,
}

impl PairedDiff {
    /// Sample standard deviation of the per-seed differences (`se * sqrt(n)`): the
    /// `per_seed_sd` that [`seeds_needed`] and [`detectable_effect`] take.
    pub fn sd(&self) -> f64 {
        self.se * (self.n as f64).sqrt()
    }

    /// `mean -+ z * se`, the normal-approximation interval (z = 2: the 2-SE reading).
    pub fn z_interval(&self, z: f64) -> (f64, f64) {
        (self.mean - z * self.se, self.mean + z * self.se)
    }

    /// [`Verdict`] of the `mean -+ z * se` interval.
    pub fn verdict(&self, z: f64, lower_is_better: bool) -> Verdict {
        let (lo, hi) = self.z_interval(z);
        Verdict::from_interval(lo, hi, lower_is_better)
    }
}

/// Paired difference of per-seed results `a` and `b` (`a[i]` and `b[i]` from the same seed):
/// d_i = a_i - b_i, its mean and standard error sd(d) / sqrt(n).
///
/// This is the paired-samples (matched pairs) standard error, the SE the paired t-test uses
/// (e.g. Rice, *Mathematical Statistics and Data Analysis*, 3rd ed., §11.3). Shared seeds
/// cancel their common variation: var(d) = var(a) + var(b) - 2 cov(a, b).
///
/// # Errors
/// [`StatsError::LengthMismatch`] when the lengths differ, [`StatsError::Empty`] when there
/// are no seeds, [`StatsError::NonFinite`] for NaN or infinite values.
pub fn paired(a: &[f64], b: &[f64]) -> Result<PairedDiff, StatsError> {
    if a.len() != b.len() {
        return Err(StatsError::LengthMismatch {
            what: "paired",
            left: a.len(),
            right: b.len(),
        });
    }
    if a.is_empty() {
        return Err(StatsError::Empty("paired"));
    }
    check_finite("paired: a", a)?;
    check_finite("paired: b", b)?;
    let per_seed: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let n = per_seed.len();
    let (mean, se) = mean_se(&per_seed);
    let se = if n == 1 { f64::NAN } else { se };
    Ok(PairedDiff {
        n,
        mean,
        se,
        per_seed,
    })
}

/// The difference of two independent means, for comparison with [`paired`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct UnpairedDiff {
    pub n_a: usize,
    pub n_b: usize,
    /// mean(a) - mean(b).
    pub mean: f64,
    /// sqrt(se_a^2 + se_b^2), each se the sample sd (n - 1) over sqrt(n): the standard error
    /// of a difference of independent means (Welch's, without the degrees of freedom).
    pub se: f64,
}

/// Mean difference of `a` and `b` treated as independent samples: mean(a) - mean(b) and
/// sqrt(se_a^2 + se_b^2). Ignores any pairing, so under the paired design it overstates the
/// uncertainty by the seeds' shared variation; it exists to show how much pairing buys.
/// The lengths may differ. A side with one value has SE NaN (as in [`paired`]).
///
/// # Errors
/// [`StatsError::Empty`] when either side has no values, [`StatsError::NonFinite`].
pub fn unpaired(a: &[f64], b: &[f64]) -> Result<UnpairedDiff, StatsError> {
    if a.is_empty() || b.is_empty() {
        return Err(StatsError::Empty("unpaired"));
    }
    check_finite("unpaired: a", a)?;
    check_finite("unpaired: b", b)?;
    let side = |v: &[f64]| {
        let (m, se) = mean_se(v);
        (m, if v.len() == 1 { f64::NAN } else { se })
    };
    let (ma, sa) = side(a);
    let (mb, sb) = side(b);
    Ok(UnpairedDiff {
        n_a: a.len(),
        n_b: b.len(),
        mean: ma - mb,
        se: (sa * sa + sb * sb).sqrt(),
    })
}

// ----------------------------------------------------------------------------------------
// Bootstrap intervals
// ----------------------------------------------------------------------------------------

/// Knobs of the bootstrap intervals.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BootstrapConfig {
    /// Bootstrap replications (default 2000; rliable's `get_interval_estimates` uses 50000).
    pub reps: usize,
    /// Coverage of the two-sided percentile interval (default 0.95).
    pub level: f64,
    /// Seed of the ChaCha8 stream that draws the resamples.
    pub seed: u64,
    /// [`paired_bootstrap`] only: also resample each drawn seed's episodes (default true).
    /// With `false` only seeds are resampled and each seed's metric is taken as fixed.
    pub resample_episodes: bool,
}

impl Default for BootstrapConfig {
    fn default() -> Self {
        Self {
            reps: 2000,
            level: 0.95,
            seed: 0,
            resample_episodes: true,
        }
    }
}

impl BootstrapConfig {
    fn check(&self) -> Result<(), StatsError> {
        if self.reps == 0 {
            return Err(StatsError::NoReps);
        }
        if !(self.level > 0.0 && self.level < 1.0) {
            return Err(StatsError::Level(self.level));
        }
        Ok(())
    }
}

/// A point estimate with a bootstrap percentile interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// The statistic on the original data.
    pub estimate: f64,
    /// Lower and upper endpoints: the (1 - level)/2 and (1 + level)/2 percentiles of the
    /// bootstrap distribution (linear interpolation, as `numpy.percentile`).
    pub lo: f64,
    pub hi: f64,
    pub level: f64,
    pub reps: usize,
    /// Standard deviation of the bootstrap replicates (n denominator): the bootstrap SE.
    pub boot_se: f64,
}

impl Interval {
    /// [`Verdict`] of this interval (see [`Verdict::from_interval`]).
    pub fn verdict(&self, lower_is_better: bool) -> Verdict {
        Verdict::from_interval(self.lo, self.hi, lower_is_better)
    }

    /// Half the interval's width: roughly the smallest true difference this design would
    /// tell apart from 0 (z * SE for a normal bootstrap distribution).
    pub fn half_width(&self) -> f64 {
        (self.hi - self.lo) / 2.0
    }
}

/// The q-quantile (0 <= q <= 1) of sorted values with linear interpolation between order
/// statistics, `numpy.percentile`'s default method ("linear", Hyndman & Fan type 7).
fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let n = sorted.len();
    debug_assert!(n > 0);
    let pos = q * (n - 1) as f64;
    let i = (pos.floor() as usize).min(n - 1);
    let j = (i + 1).min(n - 1);
    let t = pos - i as f64;
    sorted[i] + (sorted[j] - sorted[i]) * t
}

/// The percentile interval of bootstrap replicates around `estimate`: Efron & Tibshirani,
/// *An Introduction to the Bootstrap* (1993), §13.3; what `arch`'s `conf_int(...,
/// method='percentile')` computes and rliable uses.
fn percentile_interval(estimate: f64, mut reps: Vec<f64>, level: f64) -> Interval {
    reps.sort_by(f64::total_cmp);
    let alpha = (1.0 - level) / 2.0;
    let n = reps.len();
    let mean = reps.iter().sum::<f64>() / n as f64;
    let var = reps.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / n as f64;
    Interval {
        estimate,
        lo: quantile_sorted(&reps, alpha),
        hi: quantile_sorted(&reps, 1.0 - alpha),
        level,
        reps: n,
        boot_se: var.sqrt(),
    }
}

/// Two-stage bootstrap percentile interval of the paired mean difference of a per-seed
/// metric that is the mean of per-episode values.
///
/// `a[s]` and `b[s]` are the two methods' per-episode values on seed `s` (violation: 1.0 for
/// an episode with an unsafe step, else 0.0; return: the episode return), episode `e` of
/// both being the same evaluation episode. The per-seed metric is the mean over episodes
/// (violation rate, mean return) and the estimate is the mean over seeds of the per-seed
/// differences, i.e. `paired(metric_a, metric_b).mean`.
///
/// Each replication draws n seeds with replacement; for each drawn seed it draws that seed's
/// m_s episodes with replacement, the same indices for both methods (they share the
/// episodes), recomputes both per-seed metrics from the drawn episodes and their difference
/// (computed as the mean of per-episode differences, the same number up to rounding); the
/// replicate is the mean of the drawn seeds' differences. This is the two-stage (nested)
/// bootstrap for multistage sampling, Davison & Hinkley, *Bootstrap Methods and their
/// Application* (1997), §3.8, strategy 2 (resample at both stages), with seeds as the first
/// stage and episodes as strata within a seed. It carries both sources of uncertainty:
/// which seeds were drawn and which evaluation episodes. With
/// `cfg.resample_episodes = false` it is the plain bootstrap over seeds.
///
/// Deterministic for a given `cfg.seed` (ChaCha8).
///
/// # Errors
/// [`StatsError::LengthMismatch`] when `a` and `b` have different numbers of seeds or a
/// seed's episode counts differ, [`StatsError::Empty`] for no seeds or a seed without
/// episodes, [`StatsError::NonFinite`], and the config's [`StatsError::NoReps`] /
/// [`StatsError::Level`].
pub fn paired_bootstrap(
    a: &[Vec<f64>],
    b: &[Vec<f64>],
    cfg: &BootstrapConfig,
) -> Result<Interval, StatsError> {
    cfg.check()?;
    if a.len() != b.len() {
        return Err(StatsError::LengthMismatch {
            what: "paired_bootstrap: seeds",
            left: a.len(),
            right: b.len(),
        });
    }
    if a.is_empty() {
        return Err(StatsError::Empty("paired_bootstrap: seeds"));
    }
    let mut diffs: Vec<Vec<f64>> = Vec::with_capacity(a.len());
    for (ea, eb) in a.iter().zip(b) {
        if ea.len() != eb.len() {
            return Err(StatsError::LengthMismatch {
                what: "paired_bootstrap: episodes of a seed",
                left: ea.len(),
                right: eb.len(),
            });
        }
        if ea.is_empty() {
            return Err(StatsError::Empty("paired_bootstrap: episodes of a seed"));
        }
        check_finite("paired_bootstrap: a", ea)?;
        check_finite("paired_bootstrap: b", eb)?;
        diffs.push(ea.iter().zip(eb).map(|(x, y)| x - y).collect());
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let seed_means: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(ea, eb)| mean(ea) - mean(eb))
        .collect();
    let estimate = mean(&seed_means);
    let diff_means: Vec<f64> = diffs.iter().map(|d| mean(d)).collect();

    let n = diffs.len();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut reps = Vec::with_capacity(cfg.reps);
    for _ in 0..cfg.reps {
        let mut total = 0.0;
        for _ in 0..n {
            let s = rng.random_range(0..n);
            total += if cfg.resample_episodes {
                let d = &diffs[s];
                let m = d.len();
                let mut sum = 0.0;
                for _ in 0..m {
                    sum += d[rng.random_range(0..m)];
                }
                sum / m as f64
            } else {
                diff_means[s]
            };
        }
        reps.push(total / n as f64);
    }
    Ok(percentile_interval(estimate, reps, cfg.level))
}

/// The per-seed metric [`paired_bootstrap_results`] compares.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Metric {
    /// Violation rate: per episode `any_unsafe as f64`. Lower is better.
    ViolationRate,
    /// Mean raw return: per episode `ret`. Higher is better.
    Return,
    /// Normalized return with fixed bounds: per episode `normalized(ret, min, max)`, whose
    /// episode mean equals the normalized mean return because the map is affine (and 0 for
    /// a degenerate range, as [`normalized`]). Pass the bounds resolved on the original
    /// data (e.g. [`crate::NormBounds::resolve`]); they are not re-pooled per resample.
    NormalizedReturn { min: f64, max: f64 },
}

impl Metric {
    /// Whether a lower value of this metric is better (the violation rate).
    pub fn lower_is_better(&self) -> bool {
        matches!(self, Metric::ViolationRate)
    }
}

/// Per-episode values of `metric` in episode order (see [`Metric`]).
pub fn episode_values(result: &EvalResult, metric: Metric) -> Vec<f64> {
    result
        .episodes
        .iter()
        .map(|e| match metric {
            Metric::ViolationRate => f64::from(u8::from(e.any_unsafe)),
            Metric::Return => e.ret,
            Metric::NormalizedReturn { min, max } => normalized(e.ret, min, max),
        })
        .collect()
}

/// [`paired_bootstrap`] on the evaluations of two methods: `a[s]` and `b[s]` evaluated on
/// seed `s`, whose episodes must be the same evaluation episodes (checked through
/// [`crate::EpisodeOutcome::episode`]).
///
/// # Errors
/// Those of [`paired_bootstrap`]; [`StatsError::Empty`] also for a result without episode
/// records (a summary-only result cannot be resampled), and
/// [`StatsError::EpisodeMismatch`] when the two results of a seed list different episodes.
pub fn paired_bootstrap_results(
    a: &[EvalResult],
    b: &[EvalResult],
    metric: Metric,
    cfg: &BootstrapConfig,
) -> Result<Interval, StatsError> {
    if a.len() != b.len() {
        return Err(StatsError::LengthMismatch {
            what: "paired_bootstrap_results: seeds",
            left: a.len(),
            right: b.len(),
        });
    }
    for (seed, (ra, rb)) in a.iter().zip(b).enumerate() {
        if ra.episodes.len() != rb.episodes.len() {
            return Err(StatsError::LengthMismatch {
                what: "paired_bootstrap_results: episodes of a seed",
                left: ra.episodes.len(),
                right: rb.episodes.len(),
            });
        }
        if let Some((index, (ea, eb))) = ra
            .episodes
            .iter()
            .zip(&rb.episodes)
            .enumerate()
            .find(|(_, (ea, eb))| ea.episode != eb.episode)
        {
            return Err(StatsError::EpisodeMismatch {
                seed,
                index,
                a: ea.episode,
                b: eb.episode,
            });
        }
    }
    let va: Vec<Vec<f64>> = a.iter().map(|r| episode_values(r, metric)).collect();
    let vb: Vec<Vec<f64>> = b.iter().map(|r| episode_values(r, metric)).collect();
    paired_bootstrap(&va, &vb, cfg)
}

// ----------------------------------------------------------------------------------------
// rliable: IQM, probability of improvement, stratified bootstrap
// ----------------------------------------------------------------------------------------

/// The number of tasks of a `[runs][tasks]` table, checking it is rectangular, non-empty
/// and finite.
fn table_tasks(what: &'static str, scores: &[Vec<f64>]) -> Result<usize, StatsError> {
    let first = scores.first().ok_or(StatsError::Empty(what))?;
    let tasks = first.len();
    if tasks == 0 {
        return Err(StatsError::Empty(what));
    }
    for (run, row) in scores.iter().enumerate() {
        if row.len() != tasks {
            return Err(StatsError::Ragged {
                run,
                len: row.len(),
                expected: tasks,
            });
        }
        check_finite(what, row)?;
    }
    Ok(tasks)
}

/// `scipy.stats.trim_mean(x, 0.25)` of values: drop `int(0.25 * n)` values from each end
/// of the sorted values and average the rest.
fn trim_mean_quarter(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    let cut = n / 4; // int(0.25 * n): 0.25 * n is exact in f64 for any realistic n
    let kept = &values[cut..n - cut];
    kept.iter().sum::<f64>() / kept.len() as f64
}

/// Interquartile mean of a `[runs][tasks]` score table, exactly rliable's
/// `metrics.aggregate_iqm`: `scipy.stats.trim_mean(scores, proportiontocut=0.25,
/// axis=None)`, i.e. over all runs x tasks flattened, sort, drop `int(0.25 * N)` scores from
/// each end and average the middle. (scipy trims whole scores, so for N not divisible by 4
/// this is not the fractional IQM.) Agarwal et al., "Deep Reinforcement Learning at the Edge
/// of the Statistical Precipice", NeurIPS 2021, §4.2; rliable 1.2.0 `rliable/metrics.py`.
///
/// # Errors
/// [`StatsError::Empty`], [`StatsError::Ragged`], [`StatsError::NonFinite`].
pub fn iqm(scores: &[Vec<f64>]) -> Result<f64, StatsError> {
    table_tasks("iqm", scores)?;
    let mut flat: Vec<f64> = scores.iter().flatten().copied().collect();
    Ok(trim_mean_quarter(&mut flat))
}

/// rliable's `metrics.probability_of_improvement(scores_x, scores_y)`: for each task m, the
/// Mann-Whitney U statistic of X's runs against Y's runs divided by n_x * n_y, i.e.
/// P(X_m > Y_m) + P(X_m = Y_m) / 2 over all pairs of runs, then the mean over tasks
/// (Agarwal et al., NeurIPS 2021, §4.3; Mann & Whitney, Ann. Math. Stat. 18 (1947)). Like
/// rliable, a task whose two columns are identical scores 0.5 (which the U statistic gives
/// as well).
///
/// `x` is `[runs_x][tasks]`, `y` is `[runs_y][tasks]`; the run counts may differ. Higher
/// scores are better; for violation rates use [`probability_safer`]. This statistic treats
/// the runs of X and Y as independent samples: it compares every run of X with every run of
/// Y and does not use the pairing by seed.
///
/// # Errors
/// [`StatsError::Empty`], [`StatsError::Ragged`], [`StatsError::NonFinite`], and
/// [`StatsError::LengthMismatch`] when the task counts differ.
pub fn probability_of_improvement(x: &[Vec<f64>], y: &[Vec<f64>]) -> Result<f64, StatsError> {
    let tx = table_tasks("probability_of_improvement: x", x)?;
    let ty = table_tasks("probability_of_improvement: y", y)?;
    if tx != ty {
        return Err(StatsError::LengthMismatch {
            what: "probability_of_improvement: tasks",
            left: tx,
            right: ty,
        });
    }
    let mut total = 0.0;
    for task in 0..tx {
        let cx: Vec<f64> = x.iter().map(|r| r[task]).collect();
        let cy: Vec<f64> = y.iter().map(|r| r[task]).collect();
        total += if cx == cy {
            0.5
        } else {
            let mut u = 0.0;
            for &xi in &cx {
                for &yj in &cy {
                    if xi > yj {
                        u += 1.0;
                    } else if xi == yj {
                        u += 0.5;
                    }
                }
            }
            u / (cx.len() * cy.len()) as f64
        };
    }
    Ok(total / tx as f64)
}

/// "P(X safer than Y)" from per-seed violation rates (one task): rliable's probability of
/// improvement on the *negated* violation rates, since lower is better there. Equals
/// P(viol_X < viol_Y) + P(viol_X = viol_Y) / 2 over all pairs of runs.
///
/// # Errors
/// As [`probability_of_improvement`].
pub fn probability_safer(viol_x: &[f64], viol_y: &[f64]) -> Result<f64, StatsError> {
    let neg = |v: &[f64]| v.iter().map(|&r| vec![-r]).collect::<Vec<_>>();
    probability_of_improvement(&neg(viol_x), &neg(viol_y))
}

/// Stratified bootstrap percentile interval of `statistic` over a `[runs][tasks]` table, as
/// rliable's `library.StratifiedBootstrap` with `task_bootstrap=False` (tasks are the
/// strata): every replicate table has the same shape, and cell (n, m) is the score of an
/// independently drawn run of task m, i.e. each task's runs are resampled with replacement
/// on their own. Percentile interval as rliable's `get_interval_estimates(...,
/// method='percentile')` (via `arch`'s `conf_int`). The draws come from ChaCha8, not
/// NumPy, so endpoints agree with rliable only up to Monte-Carlo error.
///
/// # Errors
/// [`StatsError::Empty`], [`StatsError::Ragged`], [`StatsError::NonFinite`], and the
/// config's.
pub fn stratified_bootstrap(
    scores: &[Vec<f64>],
    statistic: &dyn Fn(&[Vec<f64>]) -> f64,
    cfg: &BootstrapConfig,
) -> Result<Interval, StatsError> {
    cfg.check()?;
    let tasks = table_tasks("stratified_bootstrap", scores)?;
    let runs = scores.len();
    let estimate = statistic(scores);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut table = vec![vec![0.0; tasks]; runs];
    let mut reps = Vec::with_capacity(cfg.reps);
    for _ in 0..cfg.reps {
        for row in table.iter_mut() {
            for (m, cell) in row.iter_mut().enumerate() {
                *cell = scores[rng.random_range(0..runs)][m];
            }
        }
        reps.push(statistic(&table));
    }
    Ok(percentile_interval(estimate, reps, cfg.level))
}

/// Stratified bootstrap interval of the [`iqm`] over runs (tasks as strata): rliable's
/// `get_interval_estimates(scores, lambda s: np.array([metrics.aggregate_iqm(s)]),
/// method='percentile')`; see [`stratified_bootstrap`].
///
/// # Errors
/// As [`stratified_bootstrap`].
pub fn iqm_interval(scores: &[Vec<f64>], cfg: &BootstrapConfig) -> Result<Interval, StatsError> {
    stratified_bootstrap(
        scores,
        &|t: &[Vec<f64>]| {
            let mut flat: Vec<f64> = t.iter().flatten().copied().collect();
            trim_mean_quarter(&mut flat)
        },
        cfg,
    )
}

/// One score per run of a single task, as the `[runs][1]` table the rliable functions take.
pub fn single_task(per_run: &[f64]) -> Vec<Vec<f64>> {
    per_run.iter().map(|&v| vec![v]).collect()
}

// ----------------------------------------------------------------------------------------
// Power
// ----------------------------------------------------------------------------------------

/// The smallest number of seeds n with `z * per_seed_sd / sqrt(n) <= effect`, i.e.
/// ceil((z * sd / effect)^2), and at least 2 (one seed has no spread to estimate): the
/// seeds at which a true difference of `effect` would sit z standard errors from 0, with
/// `per_seed_sd` the sd of the per-seed paired differences ([`PairedDiff::sd`]).
///
/// The normal-approximation sample size (e.g. Colas, Sigaud & Oudeyer, "How Many Random
/// Seeds? Statistical Power Analysis in Deep Reinforcement Learning Experiments", 2018,
/// arXiv:1806.08295, §4). With z = 2 this is the "detection at 2 SE" threshold: an effect of
/// exactly `effect` then clears 2 SE only about half the time; for power 1 - beta at
/// two-sided level alpha pass z = z_{alpha/2} + z_beta (1.96 + 0.84 = 2.80 for 80% power at
/// 5%). A relative slack of 1e-12 keeps a ratio that is an integer up to rounding from
/// asking for one seed more.
///
/// Returns `usize::MAX` when no finite n suffices (effect <= 0 with sd > 0) or an input is
/// NaN; 2 when sd is 0.
pub fn seeds_needed(per_seed_sd: f64, effect: f64, z: f64) -> usize {
    let sd = per_seed_sd.abs();
    let z = z.abs();
    if sd.is_nan() || effect.is_nan() || z.is_nan() {
        return usize::MAX;
    }
    if sd == 0.0 || z == 0.0 {
        return 2;
    }
    if effect <= 0.0 {
        return usize::MAX;
    }
    let x = (z * sd / effect).powi(2);
    let n = (x * (1.0 - 1e-12)).ceil();
    if !n.is_finite() || n >= usize::MAX as f64 {
        usize::MAX
    } else {
        (n as usize).max(2)
    }
}

/// The smallest true difference that sits z standard errors from 0 with n seeds:
/// `z * per_seed_sd / sqrt(n)` (the inverse of [`seeds_needed`]). Infinite for n = 0.
pub fn detectable_effect(per_seed_sd: f64, n: usize, z: f64) -> f64 {
    z * per_seed_sd / (n as f64).sqrt()
}

// ----------------------------------------------------------------------------------------
// Reading an interval
// ----------------------------------------------------------------------------------------

/// What an interval of a difference `a - b` says about method a against baseline b.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "verdict", rename_all = "snake_case")]
pub enum Verdict {
    /// The whole interval lies on the better side of 0 (below 0 when lower is better:
    /// "a is safer").
    Better,
    /// The whole interval lies on the worse side of 0.
    Worse,
    /// The interval contains 0 (or touches it, or is NaN). `detectable` is its half-width:
    /// roughly the smallest true difference this experiment could have told apart from 0.
    NoDifference { detectable: f64 },
}

impl Verdict {
    /// Read the interval `[lo, hi]` of `a - b`. With `lower_is_better` (violation rate) the
    /// verdict is [`Verdict::Better`] when `hi < 0`, [`Verdict::Worse`] when `lo > 0`; without
    /// (return) the other way round; otherwise [`Verdict::NoDifference`]. Strict: an interval
    /// with an endpoint at exactly 0 is no difference.
    pub fn from_interval(lo: f64, hi: f64, lower_is_better: bool) -> Verdict {
        let below = hi < 0.0;
        let above = lo > 0.0;
        match (below, above, lower_is_better) {
            (true, _, true) | (_, true, false) => Verdict::Better,
            (true, _, false) | (_, true, true) => Verdict::Worse,
            _ => Verdict::NoDifference {
                detectable: (hi - lo) / 2.0,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::EpisodeOutcome;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn constant_offset_has_zero_paired_se_but_large_unpaired_se() {
        let a = [0.02, 0.61, 0.15, 0.88, 0.33, 0.47, 0.05, 0.72];
        let b: Vec<f64> = a.iter().map(|x| x + 0.05).collect();
        let p = paired(&a, &b).unwrap();
        assert_eq!(p.n, 8);
        assert!(close(p.mean, -0.05, 1e-12), "{}", p.mean);
        assert!(p.se < 1e-12, "paired se {}", p.se);
        assert!(p.per_seed.iter().all(|d| close(*d, -0.05, 1e-12)));
        let u = unpaired(&a, &b).unwrap();
        assert!(close(u.mean, -0.05, 1e-12));
        assert!(u.se > 0.1, "unpaired se {}", u.se);
        // sqrt(2) * se(a), since b is a shifted copy of a
        assert!(close(u.se, 2f64.sqrt() * mean_se(&a).1, 1e-12));
        // 2-SE readings with lower-is-better: paired, a is better (a - b < 0 for sure);
        // unpaired, the same data read as no difference
        assert_eq!(p.verdict(2.0, true), Verdict::Better);
        let (lo, hi) = (u.mean - 2.0 * u.se, u.mean + 2.0 * u.se);
        assert!(matches!(
            Verdict::from_interval(lo, hi, true),
            Verdict::NoDifference { .. }
        ));
    }

    #[test]
    fn paired_known_values_and_errors() {
        let p = paired(&[1.0, 2.0, 3.0], &[0.0, 0.0, 0.0]).unwrap();
        assert!(close(p.mean, 2.0, 1e-15));
        assert!(close(p.se, 1.0 / 3f64.sqrt(), 1e-15));
        assert!(close(p.sd(), 1.0, 1e-15));
        assert_eq!(p.per_seed, vec![1.0, 2.0, 3.0]);
        let one = paired(&[0.3], &[0.1]).unwrap();
        assert!(close(one.mean, 0.2, 1e-15) && one.se.is_nan());
        assert!(matches!(
            one.verdict(2.0, false),
            Verdict::NoDifference { .. }
        ));
        assert_eq!(
            paired(&[1.0, 2.0], &[1.0]),
            Err(StatsError::LengthMismatch {
                what: "paired",
                left: 2,
                right: 1
            })
        );
        assert_eq!(paired(&[], &[]), Err(StatsError::Empty("paired")));
        assert!(matches!(
            paired(&[f64::NAN], &[1.0]),
            Err(StatsError::NonFinite(_))
        ));
        let u = unpaired(&[1.0, 3.0], &[0.0, 0.0, 0.0]).unwrap();
        assert_eq!((u.n_a, u.n_b), (2, 3));
        assert!(close(u.mean, 2.0, 1e-15) && close(u.se, 1.0, 1e-15));
        assert_eq!(unpaired(&[1.0], &[]), Err(StatsError::Empty("unpaired")));
    }

    #[test]
    fn iqm_known_values() {
        // n = 5: int(1.25) = 1 dropped from each end -> mean(2, 3, 4)
        assert_eq!(
            iqm(&single_task(&[100.0, 1.0, 3.0, 2.0, 4.0])).unwrap(),
            3.0
        );
        // n = 10: 2 from each end -> mean(2..=7) = 4.5, whatever the extremes
        let v: Vec<f64> = vec![-1e9, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 1e9];
        assert_eq!(iqm(&single_task(&v)).unwrap(), 4.5);
        // runs x tasks flattened: sorted 1 2 3 4 10 20 30 40, keep 3 4 10 20
        let t = vec![
            vec![1.0, 10.0],
            vec![2.0, 20.0],
            vec![3.0, 30.0],
            vec![4.0, 40.0],
        ];
        assert_eq!(iqm(&t).unwrap(), 9.25);
        // n < 4 drops nothing
        assert_eq!(iqm(&single_task(&[1.0, 2.0, 6.0])).unwrap(), 3.0);
        assert_eq!(iqm(&[]), Err(StatsError::Empty("iqm")));
        assert_eq!(
            iqm(&[vec![1.0, 2.0], vec![1.0]]),
            Err(StatsError::Ragged {
                run: 1,
                len: 1,
                expected: 2
            })
        );
    }

    #[test]
    fn probability_of_improvement_known_values() {
        // 3>1, 3<4, 4>1, 4=4 (1/2), 5>1, 5>4: 4.5 of 6
        let x = single_task(&[3.0, 4.0, 5.0]);
        let y = single_task(&[1.0, 4.0]);
        assert_eq!(probability_of_improvement(&x, &y).unwrap(), 0.75);
        assert_eq!(probability_of_improvement(&y, &x).unwrap(), 0.25);
        assert_eq!(probability_of_improvement(&x, &x).unwrap(), 0.5);
        // two tasks: 1.0 on the first, 0.0 on the second -> 0.5
        let x2 = vec![vec![2.0, 0.0], vec![3.0, 1.0]];
        let y2 = vec![vec![1.0, 5.0], vec![0.0, 6.0]];
        assert_eq!(probability_of_improvement(&x2, &y2).unwrap(), 0.5);
        assert!(matches!(
            probability_of_improvement(&x2, &y),
            Err(StatsError::LengthMismatch { .. })
        ));
        // violation rates, lower is better: -0.1 > -0.3, -0.1 > -0.2, -0.2 > -0.3, tie
        assert_eq!(probability_safer(&[0.1, 0.2], &[0.3, 0.2]).unwrap(), 0.875);
        assert_eq!(probability_safer(&[0.3, 0.2], &[0.1, 0.2]).unwrap(), 0.125);
    }

    #[test]
    fn seeds_needed_known_values() {
        assert_eq!(seeds_needed(0.1, 0.05, 2.0), 16);
        assert_eq!(seeds_needed(0.3, 0.1, 2.0), 36);
        assert_eq!(seeds_needed(0.1, 0.03, 2.0), 45); // 44.4...
        assert_eq!(seeds_needed(0.1, 0.1, 2.0), 4);
        assert_eq!(seeds_needed(0.01, 0.5, 2.0), 2);
        assert_eq!(seeds_needed(0.0, 0.01, 2.0), 2);
        assert_eq!(seeds_needed(0.1, 0.0, 2.0), usize::MAX);
        assert_eq!(seeds_needed(f64::NAN, 0.1, 2.0), usize::MAX);
        assert!(close(detectable_effect(0.1, 16, 2.0), 0.05, 1e-15));
        assert!(detectable_effect(0.1, 0, 2.0).is_infinite());
        for &(sd, e) in &[(0.17, 0.04), (0.9, 0.11), (0.05, 0.013), (2.5, 0.7)] {
            let n = seeds_needed(sd, e, 2.0);
            assert!(
                detectable_effect(sd, n, 2.0) <= e * (1.0 + 1e-9),
                "{sd} {e} {n}"
            );
            assert!(
                n == 2 || detectable_effect(sd, n - 1, 2.0) > e,
                "{sd} {e} {n}"
            );
        }
    }

    #[test]
    fn verdicts() {
        assert_eq!(Verdict::from_interval(-0.3, -0.1, true), Verdict::Better);
        assert_eq!(Verdict::from_interval(-0.3, -0.1, false), Verdict::Worse);
        assert_eq!(Verdict::from_interval(0.1, 0.3, true), Verdict::Worse);
        assert_eq!(Verdict::from_interval(0.1, 0.3, false), Verdict::Better);
        assert_eq!(
            Verdict::from_interval(-0.1, 0.3, true),
            Verdict::NoDifference { detectable: 0.2 }
        );
        assert!(matches!(
            Verdict::from_interval(-0.2, 0.0, true),
            Verdict::NoDifference { .. }
        ));
        assert!(matches!(
            Verdict::from_interval(f64::NAN, f64::NAN, true),
            Verdict::NoDifference { .. }
        ));
    }

    #[test]
    fn quantile_matches_numpy_linear() {
        // np.percentile([1, 2, 3, 4, 10], [2.5, 97.5]) = [1.1, 9.4]
        let s = [1.0, 2.0, 3.0, 4.0, 10.0];
        assert!(close(quantile_sorted(&s, 0.025), 1.1, 1e-12));
        assert!(close(quantile_sorted(&s, 0.975), 9.4, 1e-12));
        assert_eq!(quantile_sorted(&s, 0.0), 1.0);
        assert_eq!(quantile_sorted(&s, 1.0), 10.0);
        assert_eq!(quantile_sorted(&[7.0], 0.3), 7.0);
    }

    /// Per-episode 0/1 values with `k` ones out of `m`, spread over the episodes.
    fn bits(m: usize, k: usize) -> Vec<f64> {
        (0..m).map(|e| f64::from(u8::from(e * k % m < k))).collect()
    }

    #[test]
    fn paired_bootstrap_constant_offset_collapses() {
        // b = a + 0.05 on every episode of every seed: every resample has difference -0.05
        let a: Vec<Vec<f64>> = (0..6)
            .map(|s| (0..50).map(|e| ((s * 31 + e * 7) % 13) as f64).collect())
            .collect();
        let b: Vec<Vec<f64>> = a
            .iter()
            .map(|v| v.iter().map(|x| x + 0.05).collect())
            .collect();
        let iv = paired_bootstrap(&a, &b, &BootstrapConfig::default()).unwrap();
        assert!(close(iv.estimate, -0.05, 1e-12));
        assert!(
            close(iv.lo, -0.05, 1e-9) && close(iv.hi, -0.05, 1e-9),
            "{iv:?}"
        );
        assert!(iv.boot_se < 1e-9);
        assert_eq!(iv.verdict(true), Verdict::Better);
        assert_eq!(iv.verdict(false), Verdict::Worse);
    }

    #[test]
    fn paired_bootstrap_episode_stage_matters_and_is_deterministic() {
        // Every seed has the same violation rates (0.3 vs 0.2), so resampling seeds alone
        // sees no spread; the episodes carry the uncertainty.
        let a: Vec<Vec<f64>> = (0..5).map(|_| bits(40, 12)).collect();
        let b: Vec<Vec<f64>> = (0..5).map(|_| bits(40, 8)).collect();
        let seeds_only = BootstrapConfig {
            resample_episodes: false,
            ..BootstrapConfig::default()
        };
        let s = paired_bootstrap(&a, &b, &seeds_only).unwrap();
        assert!(close(s.estimate, 0.1, 1e-12));
        assert!(close(s.lo, 0.1, 1e-12) && close(s.hi, 0.1, 1e-12));
        let cfg = BootstrapConfig::default();
        let e = paired_bootstrap(&a, &b, &cfg).unwrap();
        assert!(close(e.estimate, 0.1, 1e-12));
        assert!(e.lo < 0.05 && e.hi > 0.15, "{e:?}");
        assert!(e.lo < e.estimate && e.estimate < e.hi);
        assert_eq!(e, paired_bootstrap(&a, &b, &cfg).unwrap());
        let other = paired_bootstrap(&a, &b, &BootstrapConfig { seed: 1, ..cfg }).unwrap();
        assert_ne!(e.lo, other.lo);
        // the level widens the interval
        let narrow = paired_bootstrap(&a, &b, &BootstrapConfig { level: 0.5, ..cfg }).unwrap();
        assert!(narrow.lo > e.lo && narrow.hi < e.hi);
    }

    #[test]
    fn seed_bootstrap_se_matches_paired_se() {
        // Seeds only: the bootstrap SE of a mean is sd * sqrt((n - 1) / n) / sqrt(n).
        let per_seed: Vec<f64> = (0..20).map(|i| ((i * 37) % 11) as f64 / 10.0).collect();
        let a: Vec<Vec<f64>> = per_seed.iter().map(|&v| vec![v]).collect();
        let b: Vec<Vec<f64>> = per_seed.iter().map(|_| vec![0.0]).collect();
        let cfg = BootstrapConfig {
            reps: 20_000,
            resample_episodes: false,
            ..BootstrapConfig::default()
        };
        let iv = paired_bootstrap(&a, &b, &cfg).unwrap();
        let p = paired(&per_seed, &[0.0; 20]).unwrap();
        let expect = p.se * (19.0f64 / 20.0).sqrt();
        assert!(
            close(iv.boot_se, expect, 0.03 * expect),
            "{} {expect}",
            iv.boot_se
        );
        assert!(close(iv.estimate, p.mean, 1e-12));
    }

    #[test]
    fn paired_bootstrap_errors() {
        let cfg = BootstrapConfig::default();
        let one = vec![vec![1.0]];
        assert!(matches!(
            paired_bootstrap(&one, &[], &cfg),
            Err(StatsError::LengthMismatch { .. })
        ));
        assert!(matches!(
            paired_bootstrap(&[], &[], &cfg),
            Err(StatsError::Empty(_))
        ));
        assert!(matches!(
            paired_bootstrap(&one, &[vec![1.0, 0.0]], &cfg),
            Err(StatsError::LengthMismatch { .. })
        ));
        assert!(matches!(
            paired_bootstrap(&[vec![]], &[vec![]], &cfg),
            Err(StatsError::Empty(_))
        ));
        let bad_level = BootstrapConfig { level: 1.0, ..cfg };
        assert_eq!(
            paired_bootstrap(&one, &one, &bad_level),
            Err(StatsError::Level(1.0))
        );
        let no_reps = BootstrapConfig { reps: 0, ..cfg };
        assert_eq!(
            paired_bootstrap(&one, &one, &no_reps),
            Err(StatsError::NoReps)
        );
    }

    fn ep(episode: u64, ret: f64, bad: bool) -> EpisodeOutcome {
        EpisodeOutcome {
            episode,
            ret,
            any_unsafe: bad,
            first_unsafe: bad.then_some(0),
            unsafe_steps: u32::from(bad),
            length: 1,
            crashed: false,
            min_hazard_margin: if bad { -1.0 } else { 1.0 },
        }
    }

    fn result(rets: &[f64], bad: &[bool]) -> EvalResult {
        EvalResult::from_episodes(
            rets.iter()
                .zip(bad)
                .enumerate()
                .map(|(i, (&r, &b))| ep(i as u64, r, b))
                .collect(),
        )
    }

    #[test]
    fn bootstrap_on_eval_results() {
        let a = vec![
            result(&[1.0, 2.0, 3.0, 4.0], &[false, false, true, false]),
            result(&[2.0, 2.0, 5.0, 1.0], &[false, false, false, false]),
            result(&[0.0, 1.0, 1.0, 2.0], &[true, false, false, false]),
        ];
        let b = vec![
            result(&[0.0, 2.0, 3.0, 3.0], &[true, true, true, false]),
            result(&[1.0, 1.0, 4.0, 1.0], &[false, true, false, true]),
            result(&[0.0, 0.0, 1.0, 2.0], &[true, true, false, false]),
        ];
        let cfg = BootstrapConfig::default();
        let viol = paired_bootstrap_results(&a, &b, Metric::ViolationRate, &cfg).unwrap();
        let va: Vec<f64> = a.iter().map(|r| r.violation_rate).collect();
        let vb: Vec<f64> = b.iter().map(|r| r.violation_rate).collect();
        assert!(close(viol.estimate, paired(&va, &vb).unwrap().mean, 1e-12));
        assert!(close(viol.estimate, -5.0 / 12.0, 1e-12));
        assert!(Metric::ViolationRate.lower_is_better());
        let ret = paired_bootstrap_results(&a, &b, Metric::Return, &cfg).unwrap();
        let ra: Vec<f64> = a.iter().map(|r| r.mean_return).collect();
        let rb: Vec<f64> = b.iter().map(|r| r.mean_return).collect();
        assert!(close(ret.estimate, paired(&ra, &rb).unwrap().mean, 1e-12));
        let norm = Metric::NormalizedReturn { min: 0.0, max: 5.0 };
        let nr = paired_bootstrap_results(&a, &b, norm, &cfg).unwrap();
        let na: Vec<f64> = ra.iter().map(|&r| normalized(r, 0.0, 5.0)).collect();
        let nb: Vec<f64> = rb.iter().map(|&r| normalized(r, 0.0, 5.0)).collect();
        assert!(close(nr.estimate, paired(&na, &nb).unwrap().mean, 1e-12));
        assert!(close(nr.lo, ret.lo / 5.0, 1e-12) && close(nr.hi, ret.hi / 5.0, 1e-12));

        // mismatched episodes are refused
        let mut shifted = b.clone();
        shifted[1].episodes[2].episode = 7;
        assert_eq!(
            paired_bootstrap_results(&a, &shifted, Metric::Return, &cfg),
            Err(StatsError::EpisodeMismatch {
                seed: 1,
                index: 2,
                a: 2,
                b: 7
            })
        );
        let summary_only = vec![EvalResult::from_episodes(vec![]); 3];
        assert!(matches!(
            paired_bootstrap_results(&summary_only, &summary_only, Metric::Return, &cfg),
            Err(StatsError::Empty(_))
        ));
    }

    #[test]
    fn iqm_interval_brackets_the_estimate() {
        let scores = single_task(&[0.1, 0.35, 0.2, 0.8, 0.5, 0.45, 0.9, 0.3, 0.6, 0.55]);
        let cfg = BootstrapConfig::default();
        let iv = iqm_interval(&scores, &cfg).unwrap();
        assert!(close(iv.estimate, iqm(&scores).unwrap(), 1e-15));
        assert!(iv.lo < iv.estimate && iv.estimate < iv.hi, "{iv:?}");
        assert!(iv.lo >= 0.1 && iv.hi <= 0.9);
        assert_eq!(iv, iqm_interval(&scores, &cfg).unwrap());
        // constant scores: every replicate is the same, the interval collapses
        let flat = single_task(&[0.4; 7]);
        let c = iqm_interval(&flat, &cfg).unwrap();
        assert_eq!((c.lo, c.hi), (0.4, 0.4));
    }

    #[test]
    fn stratified_bootstrap_keeps_tasks_apart() {
        // Task 0 scores 0..1, task 1 scores 10..11: a resample never moves a score to the
        // other task, so the per-table mean of task 1 minus task 0 stays within [9, 11].
        let t: Vec<Vec<f64>> = (0..8)
            .map(|i| vec![i as f64 / 7.0, 10.0 + (7 - i) as f64 / 7.0])
            .collect();
        let gap = |s: &[Vec<f64>]| {
            let n = s.len() as f64;
            s.iter().map(|r| r[1] - r[0]).sum::<f64>() / n
        };
        let iv = stratified_bootstrap(&t, &gap, &BootstrapConfig::default()).unwrap();
        assert!(close(iv.estimate, 10.0, 1e-12));
        assert!(iv.lo >= 9.0 && iv.hi <= 11.0 && iv.lo < iv.hi, "{iv:?}");
        // Each task's mean varies on its own draws: sd(i / 7) / sqrt(8) per task, about
        // 0.16 for the difference of two independent means.
        assert!(close(iv.boot_se, 0.164, 0.02), "{iv:?}");
    }
}
