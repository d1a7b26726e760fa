//! BCQ-L on one stored dataset: the one way to train on a dataset, shared by `rci learn`, the
//! learner service and stage 5 of [`crate::run`].
//!
//! Three decisions live here and nowhere else:
//! * the learner's configuration for a run ([`learner_config`]): the preset, the run's seed,
//!   the horizon of the env that made the data (the budget's q_thres conversion), and no
//!   multiplier for Vanilla;
//! * the budget: the paper's rule, P_q of the per-trajectory episodic (undiscounted) costs
//!   under the dataset's own costs ([`budget_for`]);
//! * what a stored dataset must say about itself to be trained on ([`StoredDataset::read`]):
//!   a simulator to evaluate in, its configuration, and which cost method filled its costs.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use rci_bcql::{Bcql, BcqlConfig, Dataset, Multiplier, StackedBcql, TrainLog};
use rci_core::TrajectoryBatch;
use rci_costs::{BudgetRule, CostMethod};
use rci_envs::{EnvConfig, EnvKind};

/// The file a finished run's folder holds beside its checkpoint ([`RunRecord`]).
pub const RUN_FILE: &str = "run.json";

/// Where a stored dataset's trajectories come from, as far as training and evaluating on it
/// need to know. Untagged, so a native run record reads exactly as before.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub enum DataEnv {
    /// One of rci's simulators, with the configuration the data was simulated with.
    Native(EnvConfig),
    /// Envs from elsewhere; evaluating on them needs an env server, which the service layer
    /// reaches (this crate knows no gRPC).
    Foreign { foreign: ForeignEnv },
}

/// A dataset of envs that are not rci's simulators.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ForeignEnv {
    /// The metadata's env: `remote` (rolled out on an env server by a job) or `user`
    /// (imported, or labeled over gRPC).
    pub env: String,
    /// The metadata's `env_config` as stored: for `remote`, the server's address, the env's
    /// name and settings and the spec it declared (`rci_env_rpc::JobEnv`).
    pub config: serde_json::Value,
    /// The horizon the budget's q_thres conversion uses: the server's declared time limit,
    /// or for `user` data the longest raw episode (nobody recorded a time limit).
    pub episode_len: usize,
}

impl DataEnv {
    /// The native simulator, if the data has one.
    pub fn native(&self) -> Option<&EnvConfig> {
        match self {
            DataEnv::Native(c) => Some(c),
            DataEnv::Foreign { .. } => None,
        }
    }

    pub fn kind(&self) -> Option<EnvKind> {
        self.native().map(EnvConfig::kind)
    }

    /// `highway`, `reach`, `remote` or `user`.
    pub fn name(&self) -> &str {
        match self {
            DataEnv::Native(c) => c.kind().name(),
            DataEnv::Foreign { foreign } => &foreign.env,
        }
    }

    /// Episode length limit in steps (see [`ForeignEnv::episode_len`]).
    pub fn episode_len(&self) -> usize {
        match self {
            DataEnv::Native(c) => c.max_steps(),
            DataEnv::Foreign { foreign } => foreign.episode_len,
        }
    }
}

impl fmt::Display for DataEnv {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What a run folder records besides the checkpoint: what it trained on and how, and its
/// answer. The learner service writes it last, so its presence means the run is finished;
/// `rci learn --save` writes the same, and `rci policy serve` reads `env` from it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunRecord {
    pub dataset: String,
    /// Where the data came from (a native config reads as it always did).
    pub env: DataEnv,
    /// Where the run is evaluated when that is not `env`: an env server, as the service
    /// layer names it (`rci_env_rpc::JobEnv` JSON). Set for data from outside (`user`)
    /// evaluated on the user's server; absent: on `env` itself.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval_env: Option<serde_json::Value>,
    pub method: String,
    pub budget_percentile: f64,
    pub budget: f64,
    pub preset: String,
    pub updates: u64,
    pub seed: u64,
    /// The finished run's answer (absent in folders from before runs were resumable).
    #[serde(default)]
    pub lambda: Option<f64>,
    /// The largest lambda over its logged updates and the final one (absent in older runs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda_max: Option<f64>,
    #[serde(default)]
    pub eval: Option<EvalRecord>,
    /// A behaviour-cloning baseline's name (`bc-all`, `bc-safe`) when the run is one (its
    /// checkpoint is `rci_bc`'s, it has no budget or multiplier); absent: BCQ-L.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub baseline: Option<String>,
}

/// A run's online evaluation, as recorded.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalRecord {
    pub episodes: u64,
    pub violation_rate: f64,
    pub mean_return: f64,
    pub return_se: f64,
}

impl RunRecord {
    /// Write `dir/run.json` through a temp file and a rename: a reader sees the whole record
    /// or none.
    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        let tmp = dir.join(format!("{RUN_FILE}.tmp"));
        std::fs::write(&tmp, serde_json::to_string_pretty(self)?)?;
        std::fs::rename(&tmp, dir.join(RUN_FILE))
    }

    /// The record in `dir`, or `None` when it has none.
    pub fn read(dir: &Path) -> std::io::Result<Option<Self>> {
        match std::fs::read_to_string(dir.join(RUN_FILE)) {
            Ok(json) => Ok(Some(serde_json::from_str(&json)?)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }
}

/// The BCQ-L hyperparameters a run on a stored dataset starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LearnerPreset {
    /// Small enough for 2 CPU cores ([`BcqlConfig::quick`]); the caller sets the length.
    #[default]
    Quick,
    /// The paper's Table 1 for the dataset's task (GPU scale).
    Paper,
    /// The BCQ-L of `rci run`'s embedded default ([`crate::PipelineConfig::default_for`]:
    /// critics and actor 64x64, VAE 128, 3,000 updates), so a stored dataset can be trained
    /// exactly as the main job trains it (and compared with other learners on it).
    Default,
}

impl LearnerPreset {
    pub fn name(self) -> &'static str {
        match self {
            Self::Quick => "quick",
            Self::Paper => "paper",
            Self::Default => "default",
        }
    }

    /// [`Self::config`] for a dataset's env: an env from elsewhere takes Highway's tables
    /// (the paper's, and the embedded default's; `quick` is the same for every task).
    pub fn config_for(self, env: &DataEnv) -> BcqlConfig {
        self.config(env.kind().unwrap_or(EnvKind::Highway))
    }

    /// The preset's configuration for `kind` (the paper's tables differ by task), evaluated
    /// as the pipeline evaluates ([`rci_bcql::EvalLatent::BEST_OF_10`]).
    pub fn config(self, kind: EnvKind) -> BcqlConfig {
        let mut c = match (self, kind) {
            (Self::Default, _) => crate::PipelineConfig::default_for(kind).bcql,
            (Self::Quick, _) => BcqlConfig::quick(),
            (Self::Paper, EnvKind::Highway) => BcqlConfig::paper_highway(),
            (Self::Paper, EnvKind::Reach) => BcqlConfig::paper_reach(),
        };
        c.eval_latent = rci_bcql::EvalLatent::BEST_OF_10;
        if self == Self::Paper {
            // As `PipelineConfig::paper`: bf16 operands where the CPU has matrix units.
            c.matmul = rci_nn::MatmulPrecision::Auto;
        }
        c
    }
}

impl fmt::Display for LearnerPreset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for LearnerPreset {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "quick" | "" => Ok(Self::Quick),
            "paper" => Ok(Self::Paper),
            "default" => Ok(Self::Default),
            other => Err(format!(
                "unknown preset `{other}` (quick, paper or default)"
            )),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetRunError {
    #[error("{path}: {source}")]
    Read {
        path: PathBuf,
        source: rci_data::DataError,
    },
    #[error("{path}: env `{env}` has no simulator to evaluate in")]
    UnknownEnv { path: PathBuf, env: String },
    #[error(
        "{path}: env `{env}` is not one of rci's simulators (this needs highway or reach data)"
    )]
    NotNative { path: PathBuf, env: String },
    #[error("{path} is a {found} dataset, not {want}")]
    WrongEnv {
        path: PathBuf,
        found: EnvKind,
        want: EnvKind,
    },
    #[error("{path}: the stored env config does not parse: {source}")]
    EnvConfig {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: the stored env config is outside the simulator's limits: {source}")]
    InvalidEnv {
        path: PathBuf,
        source: rci_envs::EnvError,
    },
    #[error("{path}: metadata `cost_method`: {source}")]
    Method {
        path: PathBuf,
        source: rci_costs::CostError,
    },
    #[error("budget: {0}")]
    Budget(rci_costs::CostError),
    #[error("dataset: {0}")]
    Dataset(rci_bcql::BcqlError),
    #[error("BCQ-L: {0}")]
    Bcql(rci_bcql::BcqlError),
    #[error("checkpoint {path}: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
}

/// A dataset file with what training on it needs to know.
#[derive(Debug, Clone)]
pub struct StoredDataset {
    pub path: PathBuf,
    pub batch: TrajectoryBatch,
    /// The simulator and configuration the data was simulated with (its horizon, its
    /// constants), or the env from elsewhere it came from.
    pub env: DataEnv,
    /// The method whose costs fill the `costs` column; a labeled dataset without one holds
    /// the labeler's own (Sparse).
    pub method: CostMethod,
}

impl StoredDataset {
    pub fn read(path: &Path) -> Result<Self, DatasetRunError> {
        let (batch, meta) =
            rci_data::read_dataset(path).map_err(|source| DatasetRunError::Read {
                path: path.into(),
                source,
            })?;
        let env = match meta.env.as_str() {
            "remote" => {
                let episode_len = meta
                    .env_config
                    .pointer("/remote/spec/max_steps")
                    .and_then(serde_json::Value::as_u64)
                    .filter(|&n| n > 0)
                    .ok_or_else(|| DatasetRunError::UnknownEnv {
                        path: path.into(),
                        env: "remote (its env_config records no remote.spec.max_steps)".into(),
                    })?;
                DataEnv::Foreign {
                    foreign: ForeignEnv {
                        env: meta.env.clone(),
                        config: meta.env_config.clone(),
                        episode_len: episode_len as usize,
                    },
                }
            }
            "user" => DataEnv::Foreign {
                foreign: ForeignEnv {
                    env: meta.env.clone(),
                    config: meta.env_config.clone(),
                    episode_len: recorded_horizon(&batch),
                },
            },
            name => {
                let _: EnvKind = name.parse().map_err(|_| DatasetRunError::UnknownEnv {
                    path: path.into(),
                    env: meta.env.clone(),
                })?;
                let env: EnvConfig =
                    serde_json::from_value(meta.env_config.clone()).map_err(|source| {
                        DatasetRunError::EnvConfig {
                            path: path.into(),
                            source,
                        }
                    })?;
                env.validate()
                    .map_err(|source| DatasetRunError::InvalidEnv {
                        path: path.into(),
                        source,
                    })?;
                DataEnv::Native(env)
            }
        };
        let method = match meta.extra.get("cost_method").and_then(|m| m.as_str()) {
            None => CostMethod::Sparse,
            Some(m) => m.parse().map_err(|source| DatasetRunError::Method {
                path: path.into(),
                source,
            })?,
        };
        Ok(Self {
            path: path.into(),
            batch,
            env,
            method,
        })
    }

    /// The native task, or an error naming the dataset's env for callers that need one of
    /// rci's simulators (sweeps, figures).
    pub fn native(&self) -> Result<(EnvKind, &EnvConfig), DatasetRunError> {
        self.env
            .native()
            .map(|c| (c.kind(), c))
            .ok_or_else(|| DatasetRunError::NotNative {
                path: self.path.clone(),
                env: self.env.name().to_string(),
            })
    }

    /// An error unless the dataset comes from `want`.
    pub fn expect_env(&self, want: EnvKind) -> Result<(), DatasetRunError> {
        let (found, _) = self.native()?;
        if found == want {
            Ok(())
        } else {
            Err(DatasetRunError::WrongEnv {
                path: self.path.clone(),
                found,
                want,
            })
        }
    }
}

/// The horizon of trajectories from outside (`user`: imported or labeled over gRPC), whose
/// time limit nobody recorded: the longest raw episode, the best stand-in (at least 1).
pub fn recorded_horizon(batch: &TrajectoryBatch) -> usize {
    batch
        .episodes
        .iter()
        .map(|e| e.raw_len as usize)
        .max()
        .unwrap_or(1)
        .max(1)
}

/// BCQ-L's configuration for one run on data simulated with `env` under `method`'s costs:
/// `base`'s hyperparameters, the run's `seed`, the env's own episode length (so a dataset
/// generated with another horizon gets its own q_thres conversion), and for Vanilla no
/// multiplier (it trains on reward alone).
pub fn learner_config(
    base: &BcqlConfig,
    env: &EnvConfig,
    method: CostMethod,
    seed: u64,
) -> BcqlConfig {
    learner_config_for(base, env.max_steps(), method, seed)
}

/// [`learner_config`] for data of any env, by its episode length.
pub fn learner_config_for(
    base: &BcqlConfig,
    episode_len: usize,
    method: CostMethod,
    seed: u64,
) -> BcqlConfig {
    let mut cfg = base.clone();
    cfg.seed = seed;
    cfg.episode_len = episode_len;
    if !method.uses_costs() {
        cfg.multiplier = Multiplier::Off;
    }
    cfg
}

/// The paper's budget rule on `costs`: d = the `percentile` of the per-trajectory episodic
/// (undiscounted) costs, converted once to the critic's scale over `cfg.episode_len`.
pub fn budget_for(
    batch: &TrajectoryBatch,
    costs: &[f32],
    rule: BudgetRule,
    percentile: f64,
    cfg: &BcqlConfig,
) -> Result<rci_costs::Budget, DatasetRunError> {
    rci_costs::budget(batch, costs, rule, percentile, cfg.gamma, cfg.episode_len)
        .map_err(DatasetRunError::Budget)
}

/// What one run on a stored dataset asks for.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetRun {
    pub preset: LearnerPreset,
    /// The budget's percentile (0-100) under [`BudgetRule::Episodic`] (the paper's rule).
    pub budget_percentile: f64,
    /// Gradient updates; `None` keeps the preset's.
    pub updates: Option<usize>,
    pub seed: u64,
    /// The cost critic's bootstrap mask; `None` keeps the preset's (`Never`, OSRL's).
    /// `StopOrDone` makes the stop terminal for the cost (the option, for comparison).
    pub cost_mask: Option<rci_bcql::CostMask>,
    /// The whole configuration instead of the preset's (a sweep's own learner, sent to a
    /// learner service); the seed, horizon and multiplier are applied on top as for a preset.
    pub base: Option<BcqlConfig>,
    /// The episodic budget d itself instead of the percentile's.
    pub budget: Option<f64>,
}

/// A finished run: the learner (checkpoint it, evaluate its agent) and what it trained against.
#[derive(Debug)]
pub struct Trained {
    pub learner: Bcql,
    pub cfg: BcqlConfig,
    /// The episodic budget d (before the q_thres conversion).
    pub budget: f64,
    /// The largest lambda over the logged updates and the final one, over the whole training
    /// (a resumed run's from before its checkpoint too).
    pub lambda_max: f64,
}

/// Train BCQ-L on `ds` as `run` asks, on `device`, reporting every logged update.
pub fn train_on_dataset(
    ds: &StoredDataset,
    run: &DatasetRun,
    device: tch::Device,
    on_log: &mut dyn FnMut(&TrainLog),
) -> Result<Trained, DatasetRunError> {
    match train_checkpointed(ds, run, device, None, on_log)? {
        Outcome::Finished(t) => Ok(*t),
        Outcome::Stopped { .. } => unreachable!("no stop without checkpoints"),
    }
}

/// Mid-run checkpoints of one training: every `every` updates the learner is saved to `dir`
/// (written beside it and renamed into place); a run that finds a checkpoint there of its own
/// configuration resumes from it, bit for bit; `stop`, asked after every `every` updates,
/// saves one and ends the run early.
pub struct Checkpoints<'a> {
    pub dir: &'a Path,
    pub every: u64,
    pub stop: &'a dyn Fn() -> bool,
}

impl fmt::Debug for Checkpoints<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Checkpoints")
            .field("dir", &self.dir)
            .field("every", &self.every)
            .finish_non_exhaustive()
    }
}

/// How a checkpointed training ended.
#[derive(Debug)]
pub enum Outcome {
    Finished(Box<Trained>),
    /// `stop` said so; the checkpoint holds `update` updates.
    Stopped {
        update: u64,
    },
}

/// [`train_on_dataset`] with [`Checkpoints`]: the learner service's way, so that a crash or a
/// SIGTERM costs at most `every` updates and a retried request resumes.
pub fn train_checkpointed(
    ds: &StoredDataset,
    run: &DatasetRun,
    device: tch::Device,
    ckpt: Option<&Checkpoints<'_>>,
    on_log: &mut dyn FnMut(&TrainLog),
) -> Result<Outcome, DatasetRunError> {
    let span = tracing::info_span!("learn", env = %ds.env, method = %ds.method, seed = run.seed);
    let _g = span.enter();
    let Started {
        cfg,
        budget,
        mut learner,
        mut lambda_max,
    } = start(ds, run, device, ckpt.map(|c| c.dir))?;
    let data = Dataset::new(&ds.batch, &cfg, device).map_err(DatasetRunError::Dataset)?;
    let total = cfg.updates as u64;
    while learner.updates_done < total {
        let next = match ckpt {
            Some(c) => (learner.updates_done + c.every.max(1)).min(total),
            None => total,
        };
        learner
            .train_until(&data, next, &mut |log| {
                lambda_max = lambda_max.max(log.lambda);
                on_log(log)
            })
            .map_err(DatasetRunError::Bcql)?;
        if let Some(c) = ckpt
            && next < total
        {
            save_checkpoint(&learner, lambda_max, c.dir)?;
            if (c.stop)() {
                tracing::info!(update = next, "stopping early; checkpoint saved");
                return Ok(Outcome::Stopped { update: next });
            }
        }
    }
    let lambda_max = lambda_max.max(learner.lambda());
    Ok(Outcome::Finished(Box::new(Trained {
        learner,
        cfg,
        budget,
        lambda_max,
    })))
}

/// A run's configuration, budget and learner, before its first update of this process.
struct Started {
    cfg: BcqlConfig,
    budget: f64,
    learner: Bcql,
    /// The largest lambda logged so far (a resumed checkpoint's record of it).
    lambda_max: f64,
}

/// `run` on `ds`: resumed from the checkpoint in `dir` if there is one of this run, else new.
fn start(
    ds: &StoredDataset,
    run: &DatasetRun,
    device: tch::Device,
    dir: Option<&Path>,
) -> Result<Started, DatasetRunError> {
    let mut base = match &run.base {
        Some(c) => c.clone(),
        None => run.preset.config_for(&ds.env),
    };
    if let Some(u) = run.updates {
        base.updates = u;
    }
    if let Some(m) = run.cost_mask {
        base.cost_mask = m;
    }
    let cfg = learner_config_for(&base, ds.env.episode_len(), ds.method, run.seed);
    let budget = match run.budget {
        Some(d) => d,
        None => {
            budget_for(
                &ds.batch,
                &ds.batch.costs,
                BudgetRule::Episodic,
                run.budget_percentile,
                &cfg,
            )?
            .d
        }
    };
    let resumed = match dir {
        Some(d) => resume(d, &cfg, budget, device)?,
        None => None,
    };
    let lambda_max = match (&resumed, dir) {
        (Some(_), Some(d)) => read_progress(d)?,
        _ => 0.0,
    };
    let learner = match resumed {
        Some(l) => {
            tracing::info!(update = l.updates_done, dir = %dir.unwrap_or(Path::new("")).display(), seed = run.seed, "resuming from a checkpoint");
            l
        }
        None => {
            tracing::info!(
                budget,
                percentile = run.budget_percentile,
                updates = cfg.updates,
                episode_len = cfg.episode_len,
                seed = run.seed,
                "training BCQ-Lagrangian"
            );
            Bcql::new(
                cfg.clone(),
                ds.batch.obs_dim,
                ds.batch.act_dim,
                budget,
                device,
            )
            .map_err(DatasetRunError::Bcql)?
        }
    };
    Ok(Started {
        cfg,
        budget,
        learner,
        lambda_max,
    })
}

/// Several runs on one dataset as stacked models ([`StackedBcql`]), each with its own
/// [`Checkpoints`] folder: what [`train_checkpointed`] gives for each run alone (equal up to
/// float rounding; bitwise on the CPUs tested), in one pass over the updates. The runs must
/// share the preset and update count (a stack trains one configuration); budgets and seeds
/// may differ. Runs that resume stand at their own checkpoints' updates, so each group at
/// one update count trains as its own stack. `stop` is asked (any run's) after every
/// `every` updates (the smallest); it saves every run's checkpoint and ends them all.
/// `on_log(i, log)` reports run `i` of `runs`.
pub fn train_stack_checkpointed(
    ds: &StoredDataset,
    runs: &[DatasetRun],
    device: tch::Device,
    ckpts: &[Checkpoints<'_>],
    on_log: &mut dyn FnMut(usize, &TrainLog),
) -> Result<Vec<Outcome>, DatasetRunError> {
    train_stack_checkpointed_on(&[ds], &vec![0; runs.len()], runs, device, ckpts, on_log)
}

/// [`train_stack_checkpointed`] on several datasets of one row count (a sweep's cost methods
/// on the same trajectories): run `i` trains on `datasets[which[i]]`. The stack's datasets
/// are in the order the runs first name them, as `rci sweep` stacks them itself, so the
/// same runs in the same order are the same stacked model.
pub fn train_stack_checkpointed_on(
    datasets: &[&StoredDataset],
    which: &[usize],
    runs: &[DatasetRun],
    device: tch::Device,
    ckpts: &[Checkpoints<'_>],
    on_log: &mut dyn FnMut(usize, &TrainLog),
) -> Result<Vec<Outcome>, DatasetRunError> {
    let config = |why: String| DatasetRunError::Bcql(rci_bcql::BcqlError::Config(why));
    if runs.is_empty() || ckpts.len() != runs.len() || which.len() != runs.len() {
        return Err(config(format!(
            "a stack of {} runs needs one checkpoint folder and one dataset index each, not {} \
             and {}",
            runs.len(),
            ckpts.len(),
            which.len()
        )));
    }
    if let Some(w) = which.iter().find(|&&w| w >= datasets.len()) {
        return Err(config(format!(
            "dataset index {w} of {} datasets",
            datasets.len()
        )));
    }
    let ds0 = datasets[which[0]];
    let span = tracing::info_span!("learn stack", env = %ds0.env, method = %ds0.method, runs = runs.len(), datasets = datasets.len());
    let _g = span.enter();
    let mut started = Vec::with_capacity(runs.len());
    for ((r, c), &w) in runs.iter().zip(ckpts).zip(which) {
        started.push(Some(start(datasets[w], r, device, Some(c.dir))?));
    }
    let first = started[0].as_ref().expect("started");
    let (cfg0, total) = (first.cfg.clone(), first.cfg.updates as u64);
    let every = ckpts.iter().map(|c| c.every).min().unwrap_or(1).max(1);
    let stop = || ckpts.iter().any(|c| (c.stop)());
    let mut order: Vec<usize> = (0..runs.len()).collect();
    order.sort_by_key(|&i| started[i].as_ref().map_or(0, |s| s.learner.updates_done));
    let groups: Vec<Vec<usize>> = order
        .chunk_by(|&a, &b| {
            let at = |i: usize| started[i].as_ref().map(|s| s.learner.updates_done);
            at(a) == at(b)
        })
        .map(<[usize]>::to_vec)
        .collect();
    let mut out: Vec<Option<Outcome>> = (0..runs.len()).map(|_| None).collect();
    for (g, group) in groups.iter().enumerate() {
        // the group's datasets in the order its runs first name them
        let mut used: Vec<usize> = Vec::new();
        let local: Vec<usize> = group
            .iter()
            .map(|&i| {
                used.iter().position(|&u| u == which[i]).unwrap_or_else(|| {
                    used.push(which[i]);
                    used.len() - 1
                })
            })
            .collect();
        let data = used
            .iter()
            .map(|&u| Dataset::new(&datasets[u].batch, &cfg0, device))
            .collect::<Result<Vec<_>, _>>()
            .map_err(DatasetRunError::Dataset)?;
        let refs: Vec<&Dataset> = data.iter().collect();
        let parts: Vec<Started> = group
            .iter()
            .map(|&i| started[i].take().expect("each run is in one group"))
            .collect();
        let budgets: Vec<(BcqlConfig, f64)> =
            parts.iter().map(|p| (p.cfg.clone(), p.budget)).collect();
        let mut lambda_max: Vec<f64> = parts.iter().map(|p| p.lambda_max).collect();
        let learners = parts.into_iter().map(|p| p.learner).collect();
        let mut stack = StackedBcql::new(learners, &refs, &local).map_err(DatasetRunError::Bcql)?;
        while stack.updates_done() < total {
            let next = (stack.updates_done() + every).min(total);
            stack
                .train_until(next, &mut |k, log| {
                    lambda_max[k] = lambda_max[k].max(log.lambda);
                    on_log(group[k], log)
                })
                .map_err(DatasetRunError::Bcql)?;
            if next < total {
                for (k, l) in stack.runs().iter().enumerate() {
                    save_checkpoint(l, lambda_max[k], ckpts[group[k]].dir)?;
                }
                if stop() {
                    tracing::info!(update = next, "stopping early; checkpoints saved");
                    for &i in group {
                        out[i] = Some(Outcome::Stopped { update: next });
                    }
                    // the groups not reached keep the checkpoints they resumed from
                    for rest in &groups[g + 1..] {
                        for &i in rest {
                            let update = started[i].as_ref().map_or(0, |s| s.learner.updates_done);
                            out[i] = Some(Outcome::Stopped { update });
                        }
                    }
                    return Ok(out
                        .into_iter()
                        .map(|o| o.expect("every run ended"))
                        .collect());
                }
            }
        }
        for (k, ((&i, learner), (cfg, budget))) in
            group.iter().zip(stack.into_runs()).zip(budgets).enumerate()
        {
            let lambda_max = lambda_max[k].max(learner.lambda());
            out[i] = Some(Outcome::Finished(Box::new(Trained {
                learner,
                cfg,
                budget,
                lambda_max,
            })));
        }
    }
    Ok(out
        .into_iter()
        .map(|o| o.expect("every run ended"))
        .collect())
}

/// The checkpoint in `dir` if there is one of this very configuration and budget.
fn resume(
    dir: &Path,
    cfg: &BcqlConfig,
    budget: f64,
    device: tch::Device,
) -> Result<Option<Bcql>, DatasetRunError> {
    if !dir.join(rci_bcql::checkpoint::STATE_FILE).exists() {
        return Ok(None);
    }
    let l = Bcql::load(dir, device).map_err(|e| DatasetRunError::Checkpoint {
        path: dir.into(),
        reason: e.to_string(),
    })?;
    if l.cfg != *cfg || l.budget_d.to_bits() != budget.to_bits() {
        return Err(DatasetRunError::Checkpoint {
            path: dir.into(),
            reason: "it was saved by a run of another configuration or budget".into(),
        });
    }
    Ok(Some(l))
}

/// What a mid-run checkpoint keeps beside the learner's state: the largest lambda logged
/// before it, which the learner's state does not hold.
const PROGRESS_FILE: &str = "progress.json";

#[derive(serde::Serialize, serde::Deserialize)]
struct Progress {
    lambda_max: f64,
}

/// The largest lambda a checkpoint in `dir` had logged (0 for checkpoints from before it was
/// kept: their run's maximum then counts from the resume on).
fn read_progress(dir: &Path) -> Result<f64, DatasetRunError> {
    match std::fs::read(dir.join(PROGRESS_FILE)) {
        Ok(bytes) => serde_json::from_slice::<Progress>(&bytes)
            .map(|p| p.lambda_max)
            .map_err(|e| DatasetRunError::Checkpoint {
                path: dir.into(),
                reason: format!("{PROGRESS_FILE}: {e}"),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0.0),
        Err(e) => Err(DatasetRunError::Checkpoint {
            path: dir.into(),
            reason: format!("{PROGRESS_FILE}: {e}"),
        }),
    }
}

/// Save to `<dir>.new`, then put it in place of `dir`.
fn save_checkpoint(learner: &Bcql, lambda_max: f64, dir: &Path) -> Result<(), DatasetRunError> {
    let err = |reason: String| DatasetRunError::Checkpoint {
        path: dir.into(),
        reason,
    };
    let mut name = dir.as_os_str().to_owned();
    name.push(".new");
    let fresh = PathBuf::from(name);
    let _ = std::fs::remove_dir_all(&fresh);
    learner.save(&fresh).map_err(|e| err(e.to_string()))?;
    let progress = serde_json::to_vec(&Progress { lambda_max }).map_err(|e| err(e.to_string()))?;
    std::fs::write(fresh.join(PROGRESS_FILE), progress).map_err(|e| err(e.to_string()))?;
    let _ = std::fs::remove_dir_all(dir);
    std::fs::rename(&fresh, dir).map_err(|e| err(e.to_string()))
}
