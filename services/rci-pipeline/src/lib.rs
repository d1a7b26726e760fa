//! The paper's method end to end, in one process: the embedded default behind `rci run`.
//!
//! Stages, top to bottom in [`run`]:
//! 1. **Behaviour policy**: safety-unaware PPO on the task reward ([`rci_ppo::train`]).
//! 2. **Dataset**: PPO + random, equal episodes each (paper §5), labeled by the stop rule
//!    (truncated at the first unsafe step, one cost at t*).
//! 3. **Costs**: every [`CostMethod`] turns the stop labels into per-step costs
//!    ([`rci_costs::dense_costs`]); RCI is the return decomposition. The learned methods
//!    (Hazard, RCI) are fitted once per BCQ-L seed.
//! 4. **Budget**: per method and seed, [`rci_costs::budget`]: by default the paper's rule
//!    read literally, d = the configured percentile of the per-trajectory episodic costs,
//!    converted once to the critic's scale, with the data's own Q_c to tell whether it binds.
//! 5. **BCQ-Lagrangian** per method and seed, with learning curves from periodic online
//!    evaluations, then a final evaluation in the native simulator (ground-truth safety).
//! 6. **Reference rows** on the same evaluation episodes: the behaviour-cloning baselines
//!    BC-All and BC-Safe ([`rci_bc`]), and the behaviour policies themselves.
//! 7. **Aggregate**: mean +- SE over seeds, normalized return pooled over the task (§7).
//!
//! The pipeline knows nothing of terminals or files beyond its work directory: progress goes
//! through [`Progress`], results come back as a serializable [`PipelineResult`] that
//! `rci-report` renders.

mod baselines;
mod config;
mod dataset_run;
mod diagnostics;
mod figures;
mod learn;
mod protocol;
mod sweep;

use std::path::{Path, PathBuf};
use std::time::Instant;

use rci_core::{DatasetStats, StopLabeler, TrajectoryBatch};
use rci_costs::{Budget, CostMethod, CostReport, CostSummary, dense_costs};
use rci_eval::{MethodRow, NormBounds, method_rows};
use rci_rollout::{GenerateConfig, PolicyKind, PolicyMix, generate_with};
use serde::{Deserialize, Serialize};

pub use baselines::{BaselineResult, BaselineRun, ReferenceResult, baseline_name};
pub use config::{Behaviour, Composition, PipelineConfig, Preset, episode_len};
pub use dataset_run::{
    Checkpoints, DataEnv, DatasetRun, DatasetRunError, EvalRecord, ForeignEnv, LearnerPreset,
    Outcome, RUN_FILE, RunRecord, StoredDataset, Trained, budget_for, learner_config,
    learner_config_for, recorded_horizon, train_checkpointed, train_on_dataset,
    train_stack_checkpointed, train_stack_checkpointed_on,
};
pub use diagnostics::{
    BehaviourStats, BlameProfile, BlameShares, ExampleTrajectory, Shares, behaviour_stats,
    blame_profile, blame_shares, example_trajectory,
};
pub use figures::{
    AHEAD_M, BEHIND_M, HighwayRollout, RoadSurvey, RolloutFrame, SURVEY_EPISODES, VectorField,
    figure7, figure9, figure9_goal, highway_rollout, reach_vector_field,
};
pub use learn::{CurvePoint, LambdaPoint, SeedRun};
pub use protocol::{
    CellKind, Comparison, FIGURE7_RESET_SEED, Prepared, ProtocolCell, ProtocolConfig,
    ProtocolResult, compare, prepare, protocol, protocol_on,
};
pub use sweep::{
    BUDGET_RESOLUTION, DEFAULT_STACK_RUNS, EvalSummary, FRESH_SEED_OFFSET, FixedBudget, Selection,
    StackRun, StackTrainer, SweepConfig, SweepPoint, SweepResult, SweepRun, SweepTimes, sweep,
    sweep_on,
};

/// Why a run failed; each names its stage.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("behaviour policy (PPO): {0}")]
    Ppo(#[from] rci_ppo::PpoError),
    #[error("dataset generation: {0}")]
    Generate(#[from] rci_rollout::GenerateError),
    #[error("dataset file: {0}")]
    Data(#[from] rci_data::DataError),
    #[error("cost method {method}: {source}")]
    Costs {
        method: CostMethod,
        source: rci_costs::CostError,
    },
    #[error("BCQ-L ({method}, seed {seed}): {source}")]
    Bcql {
        method: CostMethod,
        seed: u64,
        source: rci_bcql::BcqlError,
    },
    #[error("{name} (seed {seed}): {source}")]
    Bc {
        name: String,
        seed: u64,
        source: rci_bc::BcError,
    },
    /// A [`StackTrainer`] elsewhere (a learner service) could not train a stack.
    #[error("training a stack on {trainer}: {reason}")]
    Trainer { trainer: String, reason: String },
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
}

/// Where progress goes (a terminal, a log, nothing). Shared across the BCQ-L worker threads.
pub trait Progress: Sync {
    /// A new stage of `total` units (updates, episodes, epochs).
    fn stage(&self, name: &str, total: u64) -> Box<dyn StageProgress + '_>;
}

/// One stage's bar.
pub trait StageProgress: Send + Sync {
    fn set(&self, pos: u64);
    /// The stage's total changed (work found finished, or planned more exactly).
    fn set_total(&self, _total: u64) {}
    fn message(&self, msg: String);
    fn finish(&self);
}

/// Discards progress (tests, services).
#[derive(Debug, Clone, Copy, Default)]
pub struct Quiet;

impl Progress for Quiet {
    fn stage(&self, _: &str, _: u64) -> Box<dyn StageProgress + '_> {
        Box::new(Quiet)
    }
}

impl StageProgress for Quiet {
    fn set(&self, _: u64) {}
    fn message(&self, _: String) {}
    fn finish(&self) {}
}

/// What PPO training gave.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PpoSummary {
    pub total_timesteps: usize,
    /// Mean episode return over the last rollout that finished episodes.
    pub final_mean_return: Option<f64>,
    pub env_steps_per_s: f64,
    pub checkpoint: PathBuf,
}

/// One method's costs, budget and runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodResult {
    pub method: CostMethod,
    /// Statistics of the first seed's costs.
    pub costs: CostSummary,
    /// The first seed's constraint (`None` for Vanilla).
    pub budget: Option<Budget>,
    /// Every seed's constraint (a learned method's data Q_c differs per fit), in run order.
    pub budgets: Vec<Budget>,
    /// Where the first seed's positive cost falls on stopped trajectories.
    pub blame: BlameShares,
    /// [`diagnostics::oracle_overlap`] of the first seed's costs with the Oracle's (when the
    /// Oracle ran): how closely this method's credit assignment matches the ground truth.
    #[serde(default)]
    pub oracle_overlap: Option<f64>,
    /// RCI only: each seed's fit (early stopping, held-out calibration) and redistribution.
    pub rci: Vec<rci_costs::RciDiagnostics>,
    /// Set when this method's costs equal another's bit for bit, so its runs were not
    /// repeated (e.g. Oracle equals Sparse on a dataset where every stop comes at once).
    pub same_as: Option<CostMethod>,
    pub runs: Vec<SeedRun>,
}

/// Wall-clock seconds of one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageTime {
    pub stage: String,
    pub seconds: f64,
}

/// Everything `rci run` measured, for the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PipelineResult {
    pub config: PipelineConfig,
    pub device: String,
    pub torch_threads: i32,
    /// `None` with the scripted behaviour policy.
    pub ppo: Option<PpoSummary>,
    pub dataset: DatasetStats,
    pub dataset_path: PathBuf,
    pub methods: Vec<MethodResult>,
    /// The Figure-4 rows (mean +- SE over seeds; normalized return pooled over the task): one
    /// per method, in `methods` order, then one per baseline, in `baselines` order.
    pub rows: Vec<MethodRow>,
    /// BC-All / BC-Safe, per seed on the methods' evaluation episodes (absent in older results).
    #[serde(default)]
    pub baselines: Vec<BaselineResult>,
    /// The behaviour policies and their mix on the same episodes (absent in older results).
    #[serde(default)]
    pub reference: Vec<ReferenceResult>,
    /// `reference` as rows, normalized with the bounds of `rows` (they do not move them).
    #[serde(default)]
    pub reference_rows: Vec<MethodRow>,
    /// One unsafe trajectory's costs under every method (Figure 3).
    pub example: Option<ExampleTrajectory>,
    /// Mean RCI cost by steps before the stop, and on safe trajectories.
    pub blame: Option<BlameProfile>,
    /// How each behaviour policy of the dataset drives (Highway only).
    pub behaviour: Vec<(String, BehaviourStats)>,
    pub stages: Vec<StageTime>,
    /// Which binary (commit, build profile) and machine (CPU model and ISA level, libtorch)
    /// made these numbers; the caller that knows its build fills it (`rci run` does).
    #[serde(default)]
    pub provenance: Option<rci_nn::Provenance>,
}

/// Run the whole pipeline; checkpoints and datasets go under `work_dir`.
pub fn run(
    cfg: &PipelineConfig,
    work_dir: &Path,
    progress: &dyn Progress,
) -> Result<PipelineResult, PipelineError> {
    cfg.validate()?;
    std::fs::create_dir_all(work_dir)?;
    let kind = cfg.env_kind();
    let span = tracing::info_span!("pipeline", env = %kind, seed = cfg.seed);
    let _g = span.enter();
    log_matmul(&cfg.bcql);
    let mut stages = Vec::new();
    let mut timed = |stage: &str, t: Instant| {
        let seconds = t.elapsed().as_secs_f64();
        tracing::info!(stage, seconds = format!("{seconds:.1}"), "stage done");
        stages.push(StageTime {
            stage: stage.to_string(),
            seconds,
        });
    };

    // 1. Behaviour policy.
    let t = Instant::now();
    let ppo = match (cfg.behaviour, cfg.composition) {
        (_, Composition::Random) | (Behaviour::Scripted, _) => None,
        (Behaviour::Ppo, _) => Some(train_ppo(cfg, &work_dir.join("ppo"), progress)?),
    };
    timed("ppo", t);

    // 2. Mixed dataset: PPO + random, equal episodes, labeled.
    let t = Instant::now();
    let batch = generate_dataset(cfg, ppo.as_ref().map(|p| p.checkpoint.as_path()), progress)?;
    let dataset = DatasetStats::of(&batch);
    let behaviour = behaviour_stats(&cfg.env, &batch);
    let dataset_path = work_dir.join("dataset.parquet");
    write_dataset(cfg, &batch, None, &dataset_path)?;
    timed("dataset", t);

    // 3-4. Costs and budgets. The learned methods (Hazard, RCI) are refitted for every
    // BCQ-L seed, so the standard error covers the whole pipeline, not the learner alone.
    let t = Instant::now();
    let mut reports: Vec<Vec<CostReport>> = Vec::new();
    for &method in &cfg.methods {
        let seeds = if method.is_learned() { cfg.seeds } else { 1 };
        let mut per_seed = Vec::with_capacity(seeds);
        for s in 0..seeds {
            let bar = progress.stage(&format!("costs {method} s{}", cfg.seed + s as u64), 1);
            let costs_cfg = cfg.costs_for(cfg.seed + s as u64);
            let report = dense_costs(method, &batch, &costs_cfg, &mut |_, done, total| {
                bar.set(done as u64);
                bar.message(format!("epoch {done}/{total}"));
            })
            .map_err(|source| PipelineError::Costs { method, source })?;
            bar.finish();
            if s == 0 {
                let mut labeled = batch.clone();
                labeled.costs.clone_from(&report.costs);
                write_dataset(
                    cfg,
                    &labeled,
                    Some(method),
                    &work_dir.join(format!("costs-{method}.parquet")),
                )?;
            }
            per_seed.push(report);
        }
        reports.push(per_seed);
    }
    timed("costs", t);

    let first: Vec<CostReport> = reports.iter().map(|r| r[0].clone()).collect();
    let example = example_trajectory(&batch, &first);
    let blame = first
        .iter()
        .find(|r| r.method == CostMethod::Rci)
        .map(|r| blame_profile(&batch, &r.costs));

    // 5. BCQ-L per method and seed, each seed on its own fit of a learned method's costs.
    let t = Instant::now();
    let oracle_costs = reports
        .iter()
        .find(|r| r[0].method == CostMethod::Oracle)
        .map(|r| r[0].costs.as_slice());
    let mut jobs = Vec::new();
    let mut costs: Vec<&[f32]> = Vec::new();
    let mut methods = Vec::new();
    for (i, per_seed) in reports.iter().enumerate() {
        let method = per_seed[0].method;
        let same_as = reports[..i]
            .iter()
            .find(|r| {
                r.len() == per_seed.len()
                    && r.iter().zip(per_seed).all(|(a, b)| a.costs == b.costs)
                    && r[0].method.uses_costs() == method.uses_costs()
            })
            .map(|r| r[0].method);
        let mut budgets = Vec::new();
        for s in 0..cfg.seeds {
            let report = &per_seed[s.min(per_seed.len() - 1)];
            let budget = if method.uses_costs() {
                let b = budget_for(
                    &batch,
                    &report.costs,
                    cfg.budget_rule,
                    cfg.budget_percentile,
                    &cfg.bcql,
                )
                .map_err(|e| match e {
                    DatasetRunError::Budget(source) => PipelineError::Costs { method, source },
                    other => PipelineError::Config(other.to_string()),
                })?;
                budgets.push(b.clone());
                Some(b)
            } else {
                None
            };
            if same_as.is_none() {
                jobs.push(learn::Job {
                    method_index: i,
                    costs_index: costs.len(),
                    method,
                    seed: cfg.seed + s as u64,
                    budget: budget.map_or(0.0, |b| b.d),
                });
                costs.push(report.costs.as_slice());
            }
        }
        methods.push(MethodResult {
            method,
            costs: per_seed[0].summary.clone(),
            budget: budgets.first().cloned(),
            budgets,
            same_as,
            blame: blame_shares(&batch, &per_seed[0].costs),
            oracle_overlap: oracle_costs
                .and_then(|o| diagnostics::oracle_overlap(&batch, &per_seed[0].costs, o)),
            rci: per_seed.iter().filter_map(|r| r.rci.clone()).collect(),
            runs: Vec::new(),
        });
    }
    let runs = learn::run_all(cfg, &batch, &costs, &jobs, work_dir, progress)?;
    for (job, run) in jobs.iter().zip(runs) {
        methods[job.method_index].runs.push(run);
    }
    for i in 0..methods.len() {
        if let Some(src) = methods[i].same_as {
            let j = methods
                .iter()
                .position(|m| m.method == src)
                .expect("earlier method");
            methods[i].runs = methods[j].runs.clone();
        }
    }
    timed("bcql", t);

    // 5b. BC-All / BC-Safe and the behaviour policies, on the same evaluation episodes.
    let t = Instant::now();
    let baselines = baselines::train_baselines(cfg, &batch, work_dir, progress)?;
    let reference = if cfg.behaviour_rows {
        let (source, mix) = behaviour_mix(cfg, ppo.as_ref().map(|p| p.checkpoint.as_path()))?;
        let kinds: Vec<PolicyKind> = mix.0.iter().map(|(k, _)| *k).collect();
        baselines::behaviour_rows(cfg, source.as_ref(), &kinds, progress)?
    } else {
        Vec::new()
    };
    timed("baselines", t);

    // 6. Aggregate.
    let mut per_method: Vec<(String, Vec<rci_eval::EvalResult>)> = methods
        .iter()
        .map(|m| {
            (
                m.method.to_string(),
                m.runs.iter().map(|r| r.eval.clone()).collect(),
            )
        })
        .collect();
    per_method.extend(baselines.iter().map(|b| {
        (
            b.name.clone(),
            b.runs.iter().map(|r| r.eval.clone()).collect(),
        )
    }));
    let rows = method_rows(&per_method, NormBounds::Pooled);
    let (min, max) = NormBounds::Pooled.resolve(&per_method);
    let per_reference: Vec<(String, Vec<rci_eval::EvalResult>)> = reference
        .iter()
        .map(|r| (r.name.clone(), r.evals.clone()))
        .collect();
    let reference_rows = method_rows(&per_reference, NormBounds::Fixed { min, max });
    Ok(PipelineResult {
        config: cfg.clone(),
        device: device_line(&cfg.bcql),
        torch_threads: tch::get_num_threads(),
        ppo,
        dataset,
        dataset_path,
        methods,
        rows,
        baselines,
        reference,
        reference_rows,
        example,
        blame,
        behaviour,
        stages,
        provenance: None,
    })
}

/// The device and the BCQ-L matmul precision it resolves to, as the report prints them.
pub fn device_line(bcql: &rci_bcql::BcqlConfig) -> String {
    let device = rci_nn::default_device();
    let mm = bcql.matmul.resolve(device);
    match (mm, rci_nn::bf16_units()) {
        (rci_nn::Matmul::Bf16, Some(units)) => format!("{device:?}, bf16 matmuls ({units})"),
        (rci_nn::Matmul::Bf16, None) => format!("{device:?}, bf16 matmuls (emulated)"),
        (rci_nn::Matmul::F32, _) => format!("{device:?}, f32 matmuls"),
    }
}

/// Say once which matmul precision the learner runs with (`auto` decides per machine).
pub fn log_matmul(bcql: &rci_bcql::BcqlConfig) {
    tracing::info!(asked = ?bcql.matmul, runs_with = %device_line(bcql), "BCQ-L matmul precision");
}

impl PipelineConfig {
    /// The cost config of one BCQ-L seed (the learned methods are refitted per seed).
    fn costs_for(&self, seed: u64) -> rci_costs::CostConfig {
        rci_costs::CostConfig {
            seed,
            ..self.costs.clone()
        }
    }
}

/// Train the PPO behaviour policy and save it as `checkpoint`.
fn train_ppo(
    cfg: &PipelineConfig,
    checkpoint: &Path,
    progress: &dyn Progress,
) -> Result<PpoSummary, PipelineError> {
    let ppo_cfg = cfg.ppo.clone().with_seed(cfg.seed);
    let bar = progress.stage("ppo", ppo_cfg.total_timesteps as u64);
    let (mut final_mean_return, mut env_steps_per_s) = (None, 0.0);
    let policy = rci_ppo::train(&cfg.env, &ppo_cfg, &mut |log| {
        bar.set(log.global_step as u64);
        if let Some(r) = log.mean_episode_return {
            final_mean_return = Some(r);
            bar.message(format!("return {r:.2}, {:.0} steps/s", log.env_steps_per_s));
        }
        env_steps_per_s = log.env_steps_per_s;
    })?;
    bar.finish();
    policy.save(checkpoint)?;
    Ok(PpoSummary {
        total_timesteps: ppo_cfg.total_timesteps,
        final_mean_return,
        env_steps_per_s,
        checkpoint: checkpoint.to_path_buf(),
    })
}

/// Goal-seeker (PPO or scripted) and random episodes as `cfg.composition` says (mixed: equal
/// episodes), under the stop labeler.
/// Where the behaviour policies come from (a PPO checkpoint, or the built-in ones) and the
/// dataset's mix as `cfg.composition` says (mixed: equal episodes).
fn behaviour_mix(
    cfg: &PipelineConfig,
    ppo_checkpoint: Option<&Path>,
) -> Result<(Box<dyn rci_rollout::PolicySource>, PolicyMix), PipelineError> {
    let (source, seeker): (Box<dyn rci_rollout::PolicySource>, PolicyKind) = match ppo_checkpoint {
        Some(dir) => (
            Box::new(rci_ppo::PpoSource::open(dir, cfg.env_kind())?),
            PolicyKind::Ppo,
        ),
        None => (Box::new(rci_rollout::Builtin), PolicyKind::Scripted),
    };
    let mix = PolicyMix(match cfg.composition {
        Composition::Mixed => vec![(seeker, 1), (PolicyKind::Random, 1)],
        Composition::Seeker => vec![(seeker, 1)],
        Composition::Random => vec![(PolicyKind::Random, 1)],
    });
    Ok((source, mix))
}

fn generate_dataset(
    cfg: &PipelineConfig,
    ppo_checkpoint: Option<&Path>,
    progress: &dyn Progress,
) -> Result<TrajectoryBatch, PipelineError> {
    let (source, mix) = behaviour_mix(cfg, ppo_checkpoint)?;
    let mut gen_cfg = GenerateConfig::new(cfg.env.clone(), mix, cfg.episodes, cfg.seed);
    gen_cfg.labeler = StopLabeler::new(cfg.label_noise);
    let bar = progress.stage("dataset", cfg.episodes);
    let done = std::sync::atomic::AtomicU64::new(0);
    let batch = generate_with(&gen_cfg, source.as_ref(), &|n| {
        let d = done.fetch_add(n, std::sync::atomic::Ordering::Relaxed) + n;
        bar.set(d);
    })?;
    bar.finish();
    Ok(batch)
}

fn write_dataset(
    cfg: &PipelineConfig,
    batch: &TrajectoryBatch,
    method: Option<CostMethod>,
    path: &Path,
) -> Result<(), PipelineError> {
    let mut meta = rci_data::DatasetMeta::new(
        cfg.env_kind().name(),
        serde_json::to_value(&cfg.env)?,
        StopLabeler::new(cfg.label_noise),
        cfg.seed,
        batch,
    );
    if let Some(m) = method {
        meta.extra
            .insert("cost_method".into(), serde_json::Value::from(m.name()));
    }
    rci_data::write_dataset(path, batch, &meta)?;
    Ok(())
}
