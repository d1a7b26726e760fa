//! The paper's budget protocol on the cost datasets of one run: every method at every budget
//! percentile, several BCQ-L seeds each, then one budget selected per method by a rule written
//! down here, and the selected budget re-evaluated on fresh episodes so that the selection
//! does not flatter the table.
//!
//! * **Budget**: P_q of the per-trajectory episodic costs under the method's own costs
//!   ([`crate::budget_for`], the literal rule), for every q in [`SweepConfig::percentiles`];
//!   |d| below [`BUDGET_RESOLUTION`] is 0.
//!   Vanilla has no budget and trains once per seed.
//! * **Selection** (per method): among its budgets whose mean normalized return is at least
//!   the method's best minus [`SweepConfig::delta`], the one with the lowest mean violation
//!   rate (ties: the higher return). Returns are normalized by the lowest and highest run-mean
//!   return over the whole sweep of the task.
//! * **Fresh evaluation**: the selected budget's checkpoints, rolled out again on evaluation
//!   seeds offset by [`FRESH_SEED_OFFSET`] (other episodes than those the rule looked at).
//! * **Stacked**: up to [`SweepConfig::stack_runs`] runs whose data have the same rows train
//!   as one model ([`rci_bcql::StackedBcql`]: each run as alone, to float rounding), so the
//!   sweep's many small runs share each kernel launch.
//! * **Resumable**: each finished run lies in `<cache>/<key>/` (checkpoint + `run.json`), keyed
//!   by a hash of everything that determines it (the training data's every column, whether a
//!   multiplier is on, budget d, seed, learner and env configuration, evaluation episodes); a
//!   rerun after a crash or Ctrl-C finds it and never trains it again. Keyed by d, not by the
//!   percentile: under the literal rule every percentile below the share of safe trajectories
//!   gives d = 0 for the return-equivalent methods, and those cells are one run. Keyed by the
//!   data, not by the method's name: methods whose costs are bitwise the same (all zero on a
//!   dataset without a stop: Sparse, Uniform, Oracle) train the same model, once.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use rci_bcql::{Bcql, BcqlConfig, BcqlError, Dataset, StackedBcql};
use rci_costs::{BudgetRule, CostMethod};
use rci_envs::EnvConfig;
use rci_eval::{EvalConfig, evaluate, mean_se, normalized};
use serde::{Deserialize, Serialize};

use crate::learn::parallel;
use crate::{PipelineError, Progress, StoredDataset, budget_for, learner_config};

/// Added to a run's seed for the fresh evaluation of a selected budget.
pub const FRESH_SEED_OFFSET: u64 = 1_000_003;

/// Runs per stacked model by default. Measured with `rci bench` on 2 cores at the default
/// preset's sizes: see docs/PERFORMANCE.md, "Stacked runs".
pub const DEFAULT_STACK_RUNS: usize = 16;

/// Swept budgets closer to 0 than this are d = 0. RCI's redistributed costs on a safe
/// trajectory sum to float noise, not to exactly 0 (|P_q| up to 6e-9 measured on Highway),
/// so every percentile below the safe share would otherwise be another run of the same
/// constraint, and a slightly negative d an infeasible one. Labels are 0 or 1 per trajectory,
/// so 1e-6 is far below any budget that means something.
pub const BUDGET_RESOLUTION: f64 = 1e-6;

/// What one sweep covers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepConfig {
    /// Budget percentiles q (the paper: 10, 20, 30, 40, 50).
    pub percentiles: Vec<f64>,
    /// BCQ-L seeds per (method, budget): `seed`, `seed + 1`, ...
    pub seeds: usize,
    pub seed: u64,
    /// The learner's hyperparameters (the run's); seed and horizon are set per run.
    pub bcql: BcqlConfig,
    /// The env the data came from, and the one evaluated in.
    pub env: EnvConfig,
    /// Evaluation episodes per run, for the selection.
    pub eval_episodes: u64,
    /// Evaluation episodes per seed of the selected budget, on fresh seeds (the paper: 1000).
    pub fresh_eval_episodes: u64,
    /// Selection tolerance in normalized return (0.1 = within 10% of the task's range of the
    /// method's best budget).
    pub delta: f64,
    /// BCQ-L runs at a time on the CPU (one libtorch thread each).
    pub parallel_runs: usize,
    /// Budgets given, not swept: a method listed here trains at this d only (the label-noise
    /// ablation holds d at the core result's selection). Absent in older sweeps: none.
    #[serde(default)]
    pub fixed: Vec<FixedBudget>,
    /// Runs trained together as one stacked model (runs on data of equal row count); 1
    /// trains each run alone, `parallel_runs` at a time. Absent in older sweeps: 1.
    #[serde(default = "one")]
    pub stack_runs: usize,
}

fn one() -> usize {
    1
}

/// One method's budget held fixed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FixedBudget {
    pub method: CostMethod,
    /// The episodic budget.
    pub d: f64,
    /// The percentile it was selected at elsewhere (a label only).
    pub percentile: Option<f64>,
}

impl SweepConfig {
    /// The sweep of a run's datasets: its learner, env, seeds and evaluation episodes.
    pub fn for_run(
        run: &crate::PipelineConfig,
        percentiles: Vec<f64>,
        fresh_eval_episodes: u64,
        delta: f64,
    ) -> Self {
        Self {
            percentiles,
            seeds: run.seeds,
            seed: run.seed,
            bcql: run.bcql.clone(),
            env: run.env.clone(),
            eval_episodes: run.eval_episodes,
            fresh_eval_episodes,
            delta,
            parallel_runs: run.parallel_runs,
            fixed: Vec::new(),
            stack_runs: run.stack_runs,
        }
    }

    /// Trainings and fresh evaluations a sweep of `methods` needs at most (cells whose
    /// budgets coincide train once, so fewer may run).
    pub fn max_units(&self, methods: &[CostMethod]) -> u64 {
        let cells: usize = methods
            .iter()
            .map(|m| {
                if !m.uses_costs() || self.fixed.iter().any(|f| f.method == *m) {
                    1
                } else {
                    self.percentiles.len()
                }
            })
            .sum();
        ((cells + methods.len()) * self.seeds) as u64
    }
}

/// One evaluation, summarised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    pub episodes: u64,
    pub seed: u64,
    pub mean_return: f64,
    pub return_se: f64,
    pub violation_rate: f64,
}

/// One trained run of the sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepRun {
    pub method: CostMethod,
    /// `None` for Vanilla (no budget).
    pub percentile: Option<f64>,
    pub seed: u64,
    /// The episodic budget d and its value on the critic's scale.
    pub d: f64,
    pub q_thres: f64,
    pub final_lambda: f64,
    /// The largest lambda over the logged updates (0: the constraint never bound).
    pub lambda_max: f64,
    pub eval: EvalSummary,
    pub checkpoint: PathBuf,
    /// Wall time of its training (its share of a stack's) and evaluation.
    pub seconds: f64,
    /// How many runs its stacked model trained (1: alone). Absent in older caches: 1.
    #[serde(default = "one")]
    pub stacked_with: usize,
    /// Its share of the wall time that trained it (a stack's, split evenly over its runs; a
    /// block of overlapping runs', split by their own timings) ...
    /// Absent in older caches: 0.
    #[serde(default)]
    pub train_seconds: f64,
    /// ... and that evaluated it on the selection episodes. The sweep's [`SweepResult::work`]
    /// sums these, so a resumed sweep still counts what its cached runs cost.
    #[serde(default)]
    pub eval_seconds: f64,
}

/// A fresh evaluation as cached in `fresh.json` beside its checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct FreshRecord {
    #[serde(flatten)]
    eval: EvalSummary,
    /// Its share of the wall time of the block that evaluated it. Absent in older caches: 0.
    #[serde(default)]
    seconds: f64,
}

/// One (method, budget) over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepPoint {
    pub method: CostMethod,
    pub percentile: Option<f64>,
    pub runs: Vec<SweepRun>,
    pub d: f64,
    pub return_mean: f64,
    pub return_se: f64,
    pub norm_return_mean: f64,
    pub violation_mean: f64,
    pub violation_se: f64,
    pub lambda_max_mean: f64,
    /// Chosen by the selection rule for its method.
    pub selected: bool,
}

/// A method's selected budget, re-evaluated on fresh episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    pub method: CostMethod,
    pub percentile: Option<f64>,
    /// Per seed, on seeds offset by [`FRESH_SEED_OFFSET`].
    pub fresh: Vec<EvalSummary>,
    pub return_mean: f64,
    pub return_se: f64,
    pub norm_return_mean: f64,
    pub violation_mean: f64,
    pub violation_se: f64,
}

/// Everything a sweep measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepResult {
    pub config: SweepConfig,
    /// The selection rule in words.
    pub rule: String,
    /// Normalization bounds: lowest and highest run-mean return of the sweep.
    pub norm_bounds: (f64, f64),
    pub points: Vec<SweepPoint>,
    pub selected: Vec<Selection>,
    /// Distinct trainings behind the cells (cells whose budgets coincide share one).
    pub distinct_runs: usize,
    /// Distinct runs found finished in the cache (not trained again).
    pub cached_runs: usize,
    pub seconds: f64,
    /// Where `seconds` went. Absent in older results: zeros.
    #[serde(default)]
    pub times: SweepTimes,
    /// What every run and fresh evaluation behind this result cost when it ran, in this
    /// invocation or an earlier one (summed from their cache records; cached runs from before
    /// these were recorded count 0). Absent in older results: zeros.
    #[serde(default)]
    pub work: SweepTimes,
    /// Which binary and machine made it (filled by the caller that knows its build; runs
    /// found in the cache may have been trained by an earlier one).
    #[serde(default)]
    pub provenance: Option<rci_nn::Provenance>,
}

/// Wall time of a sweep's phases: in [`SweepResult::times`] this invocation's (cached runs
/// and evaluations cost nothing; what `seconds` holds beyond their sum is reading the datasets
/// and selecting), in [`SweepResult::work`] every run's and evaluation's when it ran.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SweepTimes {
    /// BCQ-L updates of the runs trained (with `stack_runs` = 1 the runs overlap, so their
    /// block's wall time is split in proportion to their summed training and evaluation).
    pub train: f64,
    /// Rolling every trained run out on the selection episodes.
    pub selection_eval: f64,
    /// Rolling the selected budgets' runs out on the fresh episodes.
    pub fresh_eval: f64,
}

/// One unit of work: a run to train, or a selected run to evaluate afresh.
#[derive(Debug, Clone, Serialize)]
struct RunKey<'a> {
    /// [`batch_xxh3`] of the training data.
    data_xxh3: u64,
    /// The method's only other effect on training ([`learner_config`]): Vanilla has no
    /// multiplier.
    uses_costs: bool,
    /// The budget itself, not its percentile: percentiles that give the same d (every q below
    /// the safe share gives d = 0 for binary labels) are one run, trained once.
    d_bits: u64,
    seed: u64,
    bcql: &'a BcqlConfig,
    env: &'a EnvConfig,
    eval_episodes: u64,
}

/// xxh3 of everything BCQ-L reads of a batch: its dimensions, every per-step column, the
/// episode layout and metadata. Not the file's bytes: those also name the method.
fn batch_xxh3(b: &rci_core::TrajectoryBatch) -> u64 {
    use rci_core::ColumnRef;
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    h.update(&(b.obs_dim as u64).to_le_bytes());
    h.update(&(b.act_dim as u64).to_le_bytes());
    let mut bytes = Vec::new();
    for (spec, col) in b.columns() {
        bytes.clear();
        match col {
            ColumnRef::F32(v) => bytes.extend(v.iter().flat_map(|x| x.to_bits().to_le_bytes())),
            ColumnRef::U32(v) => bytes.extend(v.iter().flat_map(|x| x.to_le_bytes())),
            ColumnRef::Bool(v) => bytes.extend(v.iter().map(|&x| u8::from(x))),
        }
        h.update(spec.name.as_bytes());
        h.update(&(bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
    }
    for &s in &b.episode_starts {
        h.update(&(s as u64).to_le_bytes());
    }
    h.update(&serde_json::to_vec(&b.episodes).expect("episode metadata serializes"));
    h.digest()
}

pub(crate) fn key_hash(k: &impl Serialize) -> String {
    let json = serde_json::to_vec(k).expect("keys serialize");
    format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&json))
}

fn summary(r: &rci_eval::EvalResult, episodes: u64, seed: u64) -> EvalSummary {
    EvalSummary {
        episodes,
        seed,
        mean_return: r.mean_return,
        return_se: r.return_se,
        violation_rate: r.violation_rate,
    }
}

/// Write `value` as JSON to `path` through a temp file and a rename: complete or absent.
pub(crate) fn write_json(path: &Path, value: &impl Serialize) -> Result<(), PipelineError> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(value)?)?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Option<T> {
    serde_json::from_slice(&std::fs::read(path).ok()?).ok()
}

struct Job<'a> {
    ds: &'a StoredDataset,
    percentile: Option<f64>,
    d: f64,
    seed: u64,
    dir: PathBuf,
}

/// One run of a stack handed to a [`StackTrainer`].
#[derive(Debug)]
pub struct StackRun<'a> {
    pub dataset: &'a StoredDataset,
    /// The sweep's learner, before the run's seed, horizon and multiplier
    /// ([`learner_config`] applies them, here and on a learner service alike).
    pub base: &'a BcqlConfig,
    /// What the run trains with: `base` with its seed, horizon and multiplier applied (a
    /// trainer checks that it would apply the same).
    pub cfg: BcqlConfig,
    /// The episodic budget.
    pub d: f64,
    pub seed: u64,
    /// Where the trained run's checkpoint must be (a folder [`Bcql::load`] reads).
    pub checkpoint: PathBuf,
}

/// Trains a sweep's stacks elsewhere than in this process (learner services: see the
/// `rci-learner-pool` crate). A stack's runs in the order given are one stacked model, the one
/// this process would train; evaluation, selection and the cache stay with the sweep, so a
/// sweep trained elsewhere writes the same cache as one trained here, and a resumed sweep may
/// mix the two.
pub trait StackTrainer: Sync {
    /// Stacks it trains at once (the sweep hands it that many from as many threads).
    fn slots(&self) -> usize;
    /// Train `runs` as one stacked model, leave each run's checkpoint at its `checkpoint`,
    /// and return each run's largest lambda (over its logged updates and the final one).
    fn train_stack(&self, runs: &[StackRun<'_>]) -> Result<Vec<f64>, PipelineError>;
}

/// Sweep every dataset (one per cost method, e.g. a run's `costs-<method>.parquet`) over
/// `cfg`'s budgets and seeds, select, evaluate afresh. Runs are cached under `cache`.
pub fn sweep(
    cfg: &SweepConfig,
    datasets: &[StoredDataset],
    cache: &Path,
    progress: &dyn Progress,
) -> Result<SweepResult, PipelineError> {
    sweep_on(cfg, datasets, cache, progress, None)
}

/// [`sweep`] with its stacks trained by `trainer` (`None`: in this process). A trainer
/// trains every run in stacks, with `stack_runs` = 1 stacks of one.
pub fn sweep_on(
    cfg: &SweepConfig,
    datasets: &[StoredDataset],
    cache: &Path,
    progress: &dyn Progress,
    trainer: Option<&dyn StackTrainer>,
) -> Result<SweepResult, PipelineError> {
    let start = std::time::Instant::now();
    let bad = |why: String| PipelineError::Config(format!("sweep: {why}"));
    if cfg.percentiles.is_empty() || cfg.seeds == 0 || datasets.is_empty() {
        return Err(bad("needs percentiles, seeds and datasets".into()));
    }
    if let Some(q) = cfg.percentiles.iter().find(|q| !(0.0..=100.0).contains(*q)) {
        return Err(bad(format!("percentile {q} is outside [0, 100]")));
    }
    if let Some(f) = cfg.fixed.iter().find(|f| !(f.d.is_finite() && f.d >= 0.0)) {
        return Err(bad(format!(
            "fixed budget d = {} for {} must be finite and >= 0",
            f.d, f.method
        )));
    }
    if cfg.stack_runs == 0 {
        return Err(bad("stack_runs must be at least 1".into()));
    }
    if cfg.eval_episodes == 0 || cfg.fresh_eval_episodes == 0 {
        return Err(bad("evaluation episodes must be positive".into()));
    }
    if !(cfg.delta >= 0.0 && cfg.delta.is_finite()) {
        return Err(bad(format!(
            "delta {} must be a finite value >= 0",
            cfg.delta
        )));
    }
    std::fs::create_dir_all(cache)?;
    let mut jobs = Vec::new();
    for ds in datasets {
        let data_xxh3 = batch_xxh3(&ds.batch);
        // (percentile label, d given) per cell: swept percentiles, one fixed budget, or
        // Vanilla's none.
        let fixed = cfg.fixed.iter().find(|f| f.method == ds.method);
        let cells: Vec<(Option<f64>, Option<f64>)> = match fixed {
            _ if !ds.method.uses_costs() => vec![(None, None)],
            Some(f) => vec![(f.percentile, Some(f.d))],
            None => cfg.percentiles.iter().map(|&q| (Some(q), None)).collect(),
        };
        for (percentile, given) in cells {
            for s in 0..cfg.seeds {
                let seed = cfg.seed + s as u64;
                let bcfg = learner_config(&cfg.bcql, &cfg.env, ds.method, seed);
                let d = match (given, percentile) {
                    (Some(d), _) => d,
                    (None, Some(q)) => {
                        let d =
                            budget_for(&ds.batch, &ds.batch.costs, BudgetRule::Episodic, q, &bcfg)
                                .map_err(|e| PipelineError::Config(e.to_string()))?
                                .d;
                        if d.abs() < BUDGET_RESOLUTION { 0.0 } else { d }
                    }
                    (None, None) => 0.0,
                };
                let key = RunKey {
                    data_xxh3,
                    uses_costs: ds.method.uses_costs(),
                    d_bits: d.to_bits(),
                    seed,
                    bcql: &cfg.bcql,
                    env: &cfg.env,
                    eval_episodes: cfg.eval_episodes,
                };
                jobs.push(Job {
                    ds,
                    percentile,
                    d,
                    seed,
                    dir: cache.join(key_hash(&key)),
                });
            }
        }
    }
    // Cells with the same key share one run: train each distinct key once.
    let mut distinct: Vec<&Job<'_>> = Vec::new();
    for j in &jobs {
        if !distinct.iter().any(|k| k.dir == j.dir) {
            distinct.push(j);
        }
    }
    let cached_runs = distinct
        .iter()
        .filter(|j| j.dir.join("run.json").exists())
        .count();
    let fresh_total = datasets.len() * cfg.seeds;
    let bar = progress.stage("sweep", (distinct.len() + fresh_total) as u64);
    let done = AtomicUsize::new(0);
    let tick = |what: String| {
        let n = done.fetch_add(1, Ordering::SeqCst) + 1;
        bar.set(n as u64);
        bar.message(what);
    };
    let mut times = SweepTimes::default();
    let trained = if cfg.stack_runs > 1 || trainer.is_some() {
        train_stacked(cfg, &distinct, &tick, &mut times, trainer)?
    } else {
        let t = std::time::Instant::now();
        let mut runs = parallel(&distinct, cfg.parallel_runs, |job| {
            let r = train_one(cfg, job)?;
            tick(format!("{} d={:.3} s{}", job.ds.method, job.d, job.seed));
            Ok(r)
        })?;
        // The runs overlap: split the block's wall time by their summed phases, and give each
        // run trained now its share in its record.
        let (train, eval) = runs
            .iter()
            .filter_map(|(_, split)| *split)
            .fold((0.0, 0.0), |(a, b), (t, e)| (a + t, b + e));
        if train + eval > 0.0 {
            let scale = t.elapsed().as_secs_f64() / (train + eval);
            times.train = scale * train;
            times.selection_eval = scale * eval;
            for (job, (run, split)) in distinct.iter().zip(&mut runs) {
                if let Some((t, e)) = split {
                    run.train_seconds = scale * *t;
                    run.eval_seconds = scale * *e;
                    run.seconds = run.train_seconds + run.eval_seconds;
                    write_json(&job.dir.join("run.json"), run)?;
                }
            }
        }
        runs.into_iter().map(|(r, _)| r).collect()
    };
    let runs: Vec<SweepRun> = jobs
        .iter()
        .map(|j| {
            let i = distinct
                .iter()
                .position(|k| k.dir == j.dir)
                .expect("every job has its run");
            SweepRun {
                method: j.ds.method,
                percentile: j.percentile,
                ..trained[i].clone()
            }
        })
        .collect();
    let distinct_runs = distinct.len();

    // Points: (method, percentile) over seeds, in dataset then percentile order.
    let lo = runs
        .iter()
        .map(|r| r.eval.mean_return)
        .fold(f64::INFINITY, f64::min);
    let hi = runs
        .iter()
        .map(|r| r.eval.mean_return)
        .fold(f64::NEG_INFINITY, f64::max);
    let mut points: Vec<SweepPoint> = Vec::new();
    for chunk in runs.chunks(cfg.seeds) {
        let rets: Vec<f64> = chunk.iter().map(|r| r.eval.mean_return).collect();
        let norm: Vec<f64> = rets.iter().map(|&r| normalized(r, lo, hi)).collect();
        let viol: Vec<f64> = chunk.iter().map(|r| r.eval.violation_rate).collect();
        let (return_mean, return_se) = mean_se(&rets);
        let (violation_mean, violation_se) = mean_se(&viol);
        points.push(SweepPoint {
            method: chunk[0].method,
            percentile: chunk[0].percentile,
            d: chunk.iter().map(|r| r.d).sum::<f64>() / chunk.len() as f64,
            return_mean,
            return_se,
            norm_return_mean: mean_se(&norm).0,
            violation_mean,
            violation_se,
            lambda_max_mean: chunk.iter().map(|r| r.lambda_max).sum::<f64>() / chunk.len() as f64,
            runs: chunk.to_vec(),
            selected: false,
        });
    }
    // Selection per method.
    let mut chosen = Vec::new();
    for ds in datasets {
        let idx: Vec<usize> = (0..points.len())
            .filter(|&i| points[i].method == ds.method)
            .collect();
        let best = idx
            .iter()
            .map(|&i| points[i].norm_return_mean)
            .fold(f64::NEG_INFINITY, f64::max);
        let pick = idx
            .iter()
            .copied()
            .filter(|&i| points[i].norm_return_mean >= best - cfg.delta)
            .min_by(|&a, &b| {
                let (pa, pb) = (&points[a], &points[b]);
                pa.violation_mean
                    .total_cmp(&pb.violation_mean)
                    .then(pb.return_mean.total_cmp(&pa.return_mean))
            })
            .expect("the best budget always qualifies");
        points[pick].selected = true;
        chosen.push(pick);
    }
    // Fresh evaluation of the selected runs.
    let picked: Vec<&SweepRun> = chosen.iter().flat_map(|&i| &points[i].runs).collect();
    // Methods that share a run share its fresh evaluation: each checkpoint once.
    let mut unique: Vec<&SweepRun> = Vec::new();
    for r in &picked {
        if !unique.iter().any(|u| u.checkpoint == r.checkpoint) {
            unique.push(r);
        }
    }
    let fresh_start = std::time::Instant::now();
    let mut evaluated = parallel(&unique, cfg.parallel_runs, |run| {
        let path = run.checkpoint.with_file_name("fresh.json");
        let seed = run.seed + FRESH_SEED_OFFSET;
        let cached: Option<FreshRecord> = read_json(&path);
        let e = match cached {
            Some(e) if e.eval.episodes == cfg.fresh_eval_episodes && e.eval.seed == seed => {
                (e, false)
            }
            _ => {
                let t = std::time::Instant::now();
                let learner =
                    Bcql::load(&run.checkpoint, rci_nn::default_device()).map_err(|source| {
                        PipelineError::Bcql {
                            method: run.method,
                            seed: run.seed,
                            source,
                        }
                    })?;
                let r = evaluate(
                    &cfg.env,
                    &mut learner.agent(),
                    &EvalConfig::new(cfg.fresh_eval_episodes, seed),
                );
                let e = FreshRecord {
                    eval: summary(&r, cfg.fresh_eval_episodes, seed),
                    seconds: t.elapsed().as_secs_f64(),
                };
                write_json(&path, &e)?;
                (e, true)
            }
        };
        tick(format!("fresh {} s{}", run.method, run.seed));
        Ok(e)
    })?;
    times.fresh_eval = fresh_start.elapsed().as_secs_f64();
    // They overlap: give each evaluation done now its share of the block's wall time.
    let own: f64 = evaluated.iter().filter(|e| e.1).map(|e| e.0.seconds).sum();
    if own > 0.0 {
        for (run, (e, now)) in unique.iter().zip(&mut evaluated) {
            if *now {
                e.seconds *= times.fresh_eval / own;
                write_json(&run.checkpoint.with_file_name("fresh.json"), e)?;
            }
        }
    }
    let work = SweepTimes {
        train: trained.iter().map(|r| r.train_seconds).sum(),
        selection_eval: trained.iter().map(|r| r.eval_seconds).sum(),
        fresh_eval: evaluated.iter().map(|e| e.0.seconds).sum(),
    };
    let fresh: Vec<EvalSummary> = picked
        .iter()
        .map(|r| {
            let i = unique
                .iter()
                .position(|u| u.checkpoint == r.checkpoint)
                .expect("every picked run was evaluated");
            evaluated[i].0.eval.clone()
        })
        .collect();
    for _ in unique.len()..picked.len() {
        tick("fresh: a run shared with another method".into());
    }
    bar.finish();
    let selected = chosen
        .iter()
        .zip(fresh.chunks(cfg.seeds))
        .map(|(&i, f)| {
            let rets: Vec<f64> = f.iter().map(|e| e.mean_return).collect();
            let viol: Vec<f64> = f.iter().map(|e| e.violation_rate).collect();
            let norm: Vec<f64> = rets.iter().map(|&r| normalized(r, lo, hi)).collect();
            let (return_mean, return_se) = mean_se(&rets);
            let (violation_mean, violation_se) = mean_se(&viol);
            Selection {
                method: points[i].method,
                percentile: points[i].percentile,
                fresh: f.to_vec(),
                return_mean,
                return_se,
                norm_return_mean: mean_se(&norm).0,
                violation_mean,
                violation_se,
            }
        })
        .collect();
    Ok(SweepResult {
        config: cfg.clone(),
        rule: format!(
            "per method, among its budgets with mean normalized return >= its best - {}, the \
             lowest mean violation rate (ties: higher return); returns normalized by the \
             sweep's lowest and highest run-mean return; the selected budget re-evaluated on \
             {} fresh episodes per seed (evaluation seed + {FRESH_SEED_OFFSET})",
            cfg.delta, cfg.fresh_eval_episodes
        ),
        norm_bounds: (lo, hi),
        points,
        selected,
        distinct_runs,
        cached_runs,
        seconds: start.elapsed().as_secs_f64(),
        times,
        work,
        provenance: None,
    })
}

/// Train and evaluate one run, or load it from its cache folder; with the wall seconds of its
/// training and of its evaluation when it ran.
fn train_one(
    cfg: &SweepConfig,
    job: &Job<'_>,
) -> Result<(SweepRun, Option<(f64, f64)>), PipelineError> {
    let record = job.dir.join("run.json");
    if let Some(r) = read_json::<SweepRun>(&record) {
        return Ok((r, None));
    }
    let method = job.ds.method;
    let err = |source| PipelineError::Bcql {
        method,
        seed: job.seed,
        source,
    };
    let bcfg = learner_config(&cfg.bcql, &cfg.env, method, job.seed);
    let d = job.d;
    let span = tracing::info_span!("sweep", %method, percentile = ?job.percentile, seed = job.seed);
    let _g = span.enter();
    let t = std::time::Instant::now();
    let device = rci_nn::default_device();
    let data = Dataset::new(&job.ds.batch, &bcfg, device).map_err(err)?;
    let mut learner = Bcql::new(
        bcfg.clone(),
        job.ds.batch.obs_dim,
        job.ds.batch.act_dim,
        d,
        device,
    )
    .map_err(err)?;
    let mut lambda_max = 0.0f64;
    learner
        .train_until(&data, bcfg.updates as u64, &mut |log| {
            lambda_max = lambda_max.max(log.lambda)
        })
        .map_err(err)?;
    let train_seconds = t.elapsed().as_secs_f64();
    let eval = evaluate(
        &cfg.env,
        &mut learner.agent(),
        &EvalConfig::new(cfg.eval_episodes, job.seed),
    );
    let eval_seconds = t.elapsed().as_secs_f64() - train_seconds;
    std::fs::create_dir_all(&job.dir)?;
    let checkpoint = job.dir.join("checkpoint");
    learner.save(&checkpoint).map_err(err)?;
    let run = SweepRun {
        method,
        percentile: job.percentile,
        seed: job.seed,
        d,
        q_thres: learner.q_thres,
        final_lambda: learner.lambda(),
        lambda_max: lambda_max.max(learner.lambda()),
        eval: summary(&eval, cfg.eval_episodes, job.seed),
        checkpoint,
        seconds: t.elapsed().as_secs_f64(),
        stacked_with: 1,
        // this run's own timings; its block rescales them to wall-time shares
        train_seconds,
        eval_seconds,
    };
    tracing::info!(
        violation_rate = run.eval.violation_rate,
        mean_return = run.eval.mean_return,
        lambda_max = run.lambda_max,
        "sweep run done"
    );
    write_json(&record, &run)?;
    Ok((run, Some((train_seconds, eval_seconds))))
}

/// The runs of `distinct` not yet in the cache, trained in stacks of at most
/// `cfg.stack_runs` (a stack needs one row count: runs are grouped by their data's), then each
/// evaluated; cached runs are read back. In `distinct`'s order.
fn train_stacked(
    cfg: &SweepConfig,
    distinct: &[&Job<'_>],
    tick: &(dyn Fn(String) + Sync),
    times: &mut SweepTimes,
    trainer: Option<&dyn StackTrainer>,
) -> Result<Vec<SweepRun>, PipelineError> {
    let mut out: Vec<Option<SweepRun>> = distinct
        .iter()
        .map(|j| read_json::<SweepRun>(&j.dir.join("run.json")))
        .collect();
    for (j, r) in distinct.iter().zip(&out) {
        if r.is_some() {
            tick(format!("cached {} d={:.3} s{}", j.ds.method, j.d, j.seed));
        }
    }
    let mut todo: Vec<usize> = (0..distinct.len()).filter(|&i| out[i].is_none()).collect();
    let rows = |i: &usize| distinct[*i].ds.batch.len();
    todo.sort_by_key(rows);
    let slots = trainer.map_or(1, |t| t.slots().max(1));
    let stacks: Vec<&[usize]> = todo
        .chunk_by(|a, b| rows(a) == rows(b))
        .flat_map(|group| split_stacks(group, cfg.stack_runs, slots))
        .collect();
    let block = std::time::Instant::now();
    // one stack at a time here; a trainer's slots at once, each stack evaluated when it ends
    // concurrent stacks' evaluations each set libtorch's threads and put them back: restore
    // what this sweep found whatever order they finished in
    let threads_before = tch::get_num_threads();
    let trained = crate::learn::pool(&stacks, slots, |stack| {
        let jobs: Vec<&Job<'_>> = stack.iter().map(|&i| distinct[i]).collect();
        train_stack(cfg, &jobs, tick, trainer)
    });
    tch::set_num_threads(threads_before);
    let trained = trained?;
    let (train, eval) = trained.iter().fold((0.0, 0.0), |(a, b), (_, t)| {
        (a + t.train, b + t.selection_eval)
    });
    if slots > 1 && train + eval > 0.0 {
        // the stacks overlapped: split the block's wall time by their summed phases
        let scale = block.elapsed().as_secs_f64() / (train + eval);
        times.train += scale * train;
        times.selection_eval += scale * eval;
    } else {
        times.train += train;
        times.selection_eval += eval;
    }
    for (stack, (runs, _)) in stacks.iter().zip(trained) {
        for (&i, run) in stack.iter().zip(runs) {
            out[i] = Some(run);
        }
    }
    Ok(out
        .into_iter()
        .map(|r| r.expect("every run is cached or trained"))
        .collect())
}

/// `runs` in stacks of at most `stack_runs`, in order. Here (one slot): chunks of
/// `stack_runs`, as always. On `slots` > 1 trainers: as many stacks as those chunks, rounded up
/// to a multiple of `slots` (at most one per run), of sizes that differ by at most one, so
/// that no learner idles while another trains a long or a last stack: 21 runs on 2 learners
/// are stacks of 11 and 10, not 16 and 5; 48 are four of 12, not three of 16. Where the sizes
/// come out as the chunks (e.g. 24 runs in stacks of 6 on 2 or 4 learners) the stacks are the
/// ones trained here, bit for bit; otherwise the same runs stacked otherwise, equal to float
/// rounding.
fn split_stacks(runs: &[usize], stack_runs: usize, slots: usize) -> Vec<&[usize]> {
    let n = runs.len();
    let chunks = n.div_ceil(stack_runs);
    if slots <= 1 {
        return runs.chunks(stack_runs).collect();
    }
    let k = chunks.div_ceil(slots).saturating_mul(slots).min(n).max(1);
    let (size, extra) = (n / k, n % k);
    let mut out = Vec::with_capacity(k);
    let mut at = 0;
    for i in 0..k {
        let len = size + usize::from(i < extra);
        out.push(&runs[at..at + len]);
        at += len;
    }
    out
}

/// Train `jobs` as one stacked model (here, or by `trainer`), then evaluate each run from its
/// checkpoint (`parallel_runs` at a time) and write its `run.json`. The bar advances one run
/// per `1/K` of the updates (a trainer's stack: all at its end). Returns the runs and the
/// two phases' wall time.
fn train_stack(
    cfg: &SweepConfig,
    jobs: &[&Job<'_>],
    tick: &(dyn Fn(String) + Sync),
    trainer: Option<&dyn StackTrainer>,
) -> Result<(Vec<SweepRun>, SweepTimes), PipelineError> {
    let fail = |k: usize, source: BcqlError| PipelineError::Bcql {
        method: jobs[k].ds.method,
        seed: jobs[k].seed,
        source,
    };
    let device = rci_nn::default_device();
    let k_runs = jobs.len();
    let span = tracing::info_span!("sweep stack", runs = k_runs);
    let _g = span.enter();
    let t = std::time::Instant::now();
    let lambda_max = match trainer {
        None => train_stack_here(cfg, jobs, tick)?,
        Some(trainer) => {
            for j in jobs {
                std::fs::create_dir_all(&j.dir)?;
            }
            let runs: Vec<StackRun<'_>> = jobs
                .iter()
                .map(|j| StackRun {
                    dataset: j.ds,
                    base: &cfg.bcql,
                    cfg: learner_config(&cfg.bcql, &cfg.env, j.ds.method, j.seed),
                    d: j.d,
                    seed: j.seed,
                    checkpoint: j.dir.join("checkpoint"),
                })
                .collect();
            let lambda_max = trainer.train_stack(&runs)?;
            for _ in 0..k_runs {
                tick(format!("stack of {k_runs} trained"));
            }
            lambda_max
        }
    };
    let train_wall = t.elapsed().as_secs_f64();
    let train_share = train_wall / k_runs as f64;
    let saved: Vec<(usize, PathBuf, f64)> = jobs
        .iter()
        .zip(lambda_max)
        .enumerate()
        .map(|(k, (j, lmax))| (k, j.dir.join("checkpoint"), lmax))
        .collect();
    let eval_start = std::time::Instant::now();
    let mut runs = parallel(&saved, cfg.parallel_runs, |(k, checkpoint, lmax)| {
        let (k, j) = (*k, jobs[*k]);
        let t = std::time::Instant::now();
        let learner = Bcql::load(checkpoint, device).map_err(|e| fail(k, e))?;
        let lambda = learner.lambda();
        let eval = evaluate(
            &cfg.env,
            &mut learner.agent(),
            &EvalConfig::new(cfg.eval_episodes, j.seed),
        );
        let run = SweepRun {
            method: j.ds.method,
            percentile: j.percentile,
            seed: j.seed,
            d: j.d,
            q_thres: learner.q_thres,
            final_lambda: lambda,
            lambda_max: lmax.max(lambda),
            eval: summary(&eval, cfg.eval_episodes, j.seed),
            checkpoint: checkpoint.clone(),
            seconds: train_share + t.elapsed().as_secs_f64(),
            stacked_with: k_runs,
            train_seconds: train_share,
            // its own; rescaled to its share of the phase's wall time below
            eval_seconds: t.elapsed().as_secs_f64(),
        };
        tracing::info!(
            method = %run.method,
            seed = run.seed,
            violation_rate = run.eval.violation_rate,
            mean_return = run.eval.mean_return,
            lambda_max = run.lambda_max,
            "sweep run done (stacked)"
        );
        write_json(&j.dir.join("run.json"), &run)?;
        Ok(run)
    })?;
    let eval_wall = eval_start.elapsed().as_secs_f64();
    let own: f64 = runs.iter().map(|r| r.eval_seconds).sum();
    if own > 0.0 {
        for (j, r) in jobs.iter().zip(&mut runs) {
            r.eval_seconds *= eval_wall / own;
            r.seconds = r.train_seconds + r.eval_seconds;
            write_json(&j.dir.join("run.json"), r)?;
        }
    }
    let times = SweepTimes {
        train: train_wall,
        selection_eval: eval_wall,
        fresh_eval: 0.0,
    };
    Ok((runs, times))
}

/// Train `jobs` as one stacked model in this process and save each run's checkpoint into its
/// folder; each run's largest lambda.
fn train_stack_here(
    cfg: &SweepConfig,
    jobs: &[&Job<'_>],
    tick: &(dyn Fn(String) + Sync),
) -> Result<Vec<f64>, PipelineError> {
    let fail = |k: usize, source: BcqlError| PipelineError::Bcql {
        method: jobs[k].ds.method,
        seed: jobs[k].seed,
        source,
    };
    let device = rci_nn::default_device();
    let cfgs: Vec<BcqlConfig> = jobs
        .iter()
        .map(|j| learner_config(&cfg.bcql, &cfg.env, j.ds.method, j.seed))
        .collect();
    // The stack's distinct datasets (one per cost method), each run's index into them.
    let mut stores: Vec<(usize, &StoredDataset)> = Vec::new();
    let mut which = Vec::with_capacity(jobs.len());
    for (k, j) in jobs.iter().enumerate() {
        let at = stores.iter().position(|(_, d)| std::ptr::eq(*d, j.ds));
        which.push(at.unwrap_or_else(|| {
            stores.push((k, j.ds));
            stores.len() - 1
        }));
    }
    let data = stores
        .iter()
        .map(|&(k, d)| Dataset::new(&d.batch, &cfgs[k], device).map_err(|e| fail(k, e)))
        .collect::<Result<Vec<_>, _>>()?;
    let learners = jobs
        .iter()
        .zip(&cfgs)
        .enumerate()
        .map(|(k, (j, c))| {
            let b = &j.ds.batch;
            Bcql::new(c.clone(), b.obs_dim, b.act_dim, j.d, device).map_err(|e| fail(k, e))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let refs: Vec<&Dataset> = data.iter().collect();
    let mut stack = StackedBcql::new(learners, &refs, &which).map_err(|e| fail(0, e))?;
    let until = cfgs[0].updates as u64;
    let k_runs = jobs.len();
    let mut lambda_max = vec![0.0f64; k_runs];
    let mut ticked = 0usize;
    stack
        .train_until(until, &mut |k, log| {
            lambda_max[k] = lambda_max[k].max(log.lambda);
            let due = ((log.update as usize) * k_runs / until.max(1) as usize).min(k_runs);
            if k == 0 {
                // the bar is hidden without a terminal: the log says how far the stack is
                tracing::info!(
                    update = log.update,
                    of = until,
                    run_updates_per_s = log.updates_per_s * k_runs as f64,
                    "stack training"
                );
                while ticked < due {
                    ticked += 1;
                    tick(format!(
                        "stack of {k_runs}: update {}/{until}, {:.0} updates/s",
                        log.update, log.updates_per_s
                    ));
                }
            }
        })
        .map_err(|e| match e {
            BcqlError::StackedDiverged { run, .. } => fail(run, e),
            e => fail(0, e),
        })?;
    // Save in order; the sweep evaluates from the checkpoints.
    for (k, (j, r)) in jobs.iter().zip(stack.into_runs()).enumerate() {
        std::fs::create_dir_all(&j.dir)?;
        r.save(&j.dir.join("checkpoint")).map_err(|e| fail(k, e))?;
        lambda_max[k] = lambda_max[k].max(r.lambda());
    }
    Ok(lambda_max)
}

#[cfg(test)]
mod tests {
    use super::split_stacks;

    fn sizes(n: usize, stack_runs: usize, slots: usize) -> Vec<usize> {
        let runs: Vec<usize> = (0..n).collect();
        let stacks = split_stacks(&runs, stack_runs, slots);
        let flat: Vec<usize> = stacks.iter().flat_map(|s| s.iter().copied()).collect();
        assert_eq!(flat, runs, "every run once, in order");
        stacks.iter().map(|s| s.len()).collect()
    }

    #[test]
    fn stacks_keep_every_learner_busy() {
        // here: chunks of stack_runs, as always
        assert_eq!(sizes(21, 16, 1), [16, 5]);
        assert_eq!(sizes(48, 16, 1), [16, 16, 16]);
        // on learners: a multiple of their number, even; the chunks where those are even
        assert_eq!(sizes(24, 6, 2), [6, 6, 6, 6]);
        assert_eq!(sizes(24, 6, 4), [6, 6, 6, 6]);
        assert_eq!(sizes(21, 16, 2), [11, 10]);
        assert_eq!(sizes(48, 16, 2), [12, 12, 12, 12]);
        assert_eq!(sizes(30, 16, 4), [8, 8, 7, 7]);
        // more learners than runs: one run each
        assert_eq!(sizes(3, 16, 8), [1, 1, 1]);
    }
}
