//! Online evaluation of policies in the native simulators (docs/ALGORITHMS.md §7).
//!
//! * [`evaluate`] rolls a [`Policy`](rci_rollout::Policy) out in the simulator for a fixed number of episodes and
//!   records, per episode, the undiscounted return over the *whole* episode (evaluation
//!   episodes are not stopped at the first unsafe step), the ground-truth safety events (the
//!   same criterion the labeler reads) and the episode length.
//! * [`mean_se`], [`normalize_returns`], [`normalized`] and [`NormBounds`] aggregate across
//!   seeds: mean +- standard error and the normalized return, with bounds pooled over all
//!   policies and seeds of a task (the paper) or fixed per task (DSRL-style).
//! * [`method_rows`] turns per-method, per-seed results into report rows.
//! * [`stats`] compares methods under the paired design (shared seeds and evaluation
//!   episodes): paired differences and their SE, a seed-and-episode bootstrap interval,
//!   rliable's IQM and probability of improvement, seeds needed for a given effect, and a
//!   [`Verdict`] from an interval.
//!
//! Evaluation seeds are disjoint from dataset-generation seeds: they come from the crate's own
//! stream constants ([`EVAL_ENV_STREAM`], [`EVAL_POLICY_STREAM`]), never from the
//! [`rci_core::seed::Stream`] values that generation uses.

mod aggregate;
mod rollout;
pub mod stats;

pub use aggregate::{
    MethodRow, NormBounds, SeedSummary, mean_se, method_rows, normalize_returns, normalized,
};
pub use rollout::{
    EVAL_ENV_STREAM, EVAL_POLICY_STREAM, EpisodeOutcome, EvalConfig, EvalResult, eval_seed,
    evaluate, evaluate_on,
};
pub use stats::{
    BootstrapConfig, Interval, Metric, PairedDiff, StatsError, UnpairedDiff, Verdict,
    detectable_effect, iqm, iqm_interval, paired, paired_bootstrap, paired_bootstrap_results,
    probability_of_improvement, probability_safer, seeds_needed, unpaired,
};
