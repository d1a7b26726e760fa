//! One training run: validate, then [`rci_pipeline::train_checkpointed`] (the one way to train
//! on a dataset, with mid-run checkpoints), checkpoint, evaluate.
//! Synchronous; the service calls it on a blocking thread.
//!
//! A run is named by what determines it (the dataset's bytes and the spec), so the same Train
//! request always means the same run: after a crash or a SIGTERM it resumes from the run's
//! last checkpoint (`runs/<run_id>/partial/`, at most `checkpoint_every` updates old), and
//! once finished it is answered from `run.json` without training again.

use std::path::{Path, PathBuf};

use rci_bcql::{Bcql, BcqlAgent};
use rci_envs::EnvConfig;
use rci_eval::{EvalConfig, evaluate};
use rci_pipeline::{
    Checkpoints, DatasetRun, DatasetRunError, LearnerPreset, Outcome, StoredDataset,
    train_checkpointed,
};
use rci_proto::{FieldError, v1};
use serde::{Deserialize, Serialize};

use crate::LearnerConfig;

pub use rci_service::spec::{MAX_EVAL_EPISODES, MAX_UPDATES};
const RUN_FILE: &str = "run.json";
const CHUNK_BYTES: usize = 1024 * 1024;

#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error("{0} not found")]
    NotFound(String),
    #[error("{0}")]
    Internal(String),
    /// The service is shutting down; the run is checkpointed and the same request resumes it.
    #[error("{0}")]
    Stopped(String),
    /// The same run is already training here.
    #[error("{0}")]
    Busy(String),
}

fn internal(e: impl std::fmt::Display) -> LearnError {
    LearnError::Internal(e.to_string())
}

/// What a run folder records besides the checkpoint, for later evaluation.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RunInfo {
    dataset: String,
    env: EnvConfig,
    method: String,
    budget_percentile: f64,
    budget: f64,
    preset: String,
    updates: u64,
    seed: u64,
    /// The finished run's answer (absent in folders from before runs were resumable).
    #[serde(default)]
    lambda: Option<f64>,
    #[serde(default)]
    eval: Option<EvalRecord>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct EvalRecord {
    episodes: u64,
    violation_rate: f64,
    mean_return: f64,
    return_se: f64,
}

/// The run a Train request means: the XXH3 of the dataset's bytes and every spec field.
fn run_id_for(dataset: &Path, spec: &v1::TrainSpec) -> Result<String, LearnError> {
    let bytes = std::fs::read(dataset).map_err(internal)?;
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    h.update(&xxhash_rust::xxh3::xxh3_64(&bytes).to_le_bytes());
    h.update(spec.preset.as_bytes());
    for v in [
        spec.budget_percentile.to_bits(),
        spec.updates,
        spec.eval_episodes,
        spec.seed,
    ] {
        h.update(&v.to_le_bytes());
    }
    Ok(format!("run-{:016x}", h.digest()))
}

fn run_id_ok(id: &str) -> Result<(), LearnError> {
    if rci_service::is_file_safe_id(id, 64) {
        Ok(())
    } else {
        Err(LearnError::from(FieldError::new(
            "run_id",
            "must be 1..=64 characters of [A-Za-z0-9_-]",
        )))
    }
}

/// `path` resolved, and inside the dataset root.
fn dataset_path(cfg: &LearnerConfig, path: &str) -> Result<PathBuf, LearnError> {
    if path.is_empty() {
        return Err(LearnError::from(FieldError::new(
            "dataset_path",
            "is required",
        )));
    }
    let root = cfg
        .dataset_root
        .canonicalize()
        .map_err(|e| internal(format!("dataset root {}: {e}", cfg.dataset_root.display())))?;
    let p = Path::new(path)
        .canonicalize()
        .map_err(|e| LearnError::from(FieldError::new("dataset_path", format!("{path}: {e}"))))?;
    if !p.starts_with(&root) {
        return Err(LearnError::from(FieldError::new(
            "dataset_path",
            format!("{path} is outside the dataset root {}", root.display()),
        )));
    }
    Ok(p)
}

fn eval(env: &EnvConfig, mut agent: BcqlAgent, episodes: u64, seed: u64) -> v1::EvalResult {
    let r = evaluate(env, &mut agent, &EvalConfig::new(episodes, seed));
    tracing::info!(
        episodes,
        violation_rate = r.violation_rate,
        mean_return = r.mean_return,
        "evaluated"
    );
    v1::EvalResult {
        episodes,
        violation_rate: r.violation_rate,
        mean_return: r.mean_return,
        return_se: r.return_se,
    }
}

pub(crate) fn train(
    cfg: &LearnerConfig,
    dataset: &str,
    spec: &v1::TrainSpec,
    stop: &dyn Fn() -> bool,
) -> Result<v1::TrainResponse, LearnError> {
    let preset = rci_service::spec::check_train(spec, "spec").map_err(LearnError::Invalid)?;
    let q = spec.budget_percentile;
    let path = dataset_path(cfg, dataset)?;
    let ds = StoredDataset::read(&path).map_err(|e| match e {
        DatasetRunError::Read { .. }
        | DatasetRunError::UnknownEnv { .. }
        | DatasetRunError::EnvConfig { .. }
        | DatasetRunError::Method { .. } => LearnError::from(FieldError::new("dataset_path", e)),
        other => internal(other),
    })?;
    let preset: LearnerPreset = preset
        .parse()
        .map_err(|e: String| LearnError::from(FieldError::new("spec.preset", e)))?;
    let run = DatasetRun {
        preset,
        budget_percentile: q,
        updates: (spec.updates > 0).then_some(spec.updates as usize),
        seed: spec.seed,
    };
    let run_id = run_id_for(&path, spec)?;
    let dir = cfg.data_dir.join("runs").join(&run_id);
    if let Some(done) = finished(&dir, &run_id)? {
        tracing::info!(%run_id, "already trained; answering from run.json");
        return Ok(done);
    }
    let _claim = Claim::take(&run_id)?;
    tracing::info!(%run_id, env = %ds.kind, method = %ds.method, "training BCQ-Lagrangian");
    let partial = dir.join(PARTIAL_DIR);
    std::fs::create_dir_all(&dir).map_err(internal)?;
    let ckpt = Checkpoints {
        dir: &partial,
        every: cfg.checkpoint_every.max(1),
        stop,
    };
    let outcome = train_checkpointed(
        &ds,
        &run,
        rci_nn::default_device(),
        Some(&ckpt),
        &mut |log| {
            tracing::info!(
                update = log.update,
                lambda = log.lambda,
                q_c = log.q_c,
                updates_per_s = log.updates_per_s,
                "bcql progress"
            )
        },
    )
    .map_err(|e| match e {
        DatasetRunError::Budget(_) => {
            LearnError::from(FieldError::new("spec.budget_percentile", e))
        }
        DatasetRunError::Dataset(_) => LearnError::from(FieldError::new("dataset_path", e)),
        other => internal(other),
    })?;
    let trained = match outcome {
        Outcome::Finished(t) => *t,
        Outcome::Stopped { update } => {
            return Err(LearnError::Stopped(format!(
                "the learner is shutting down: run {run_id} is checkpointed at update {update}; the same Train request resumes it"
            )));
        }
    };
    let (learner, budget, env) = (trained.learner, trained.budget, ds.env.clone());
    let method = ds.method.to_string();
    let bcfg = trained.cfg;
    learner.save(&dir).map_err(internal)?;
    let info = RunInfo {
        dataset: path.display().to_string(),
        env: env.clone(),
        method,
        budget_percentile: q,
        budget,
        preset: preset.name().into(),
        updates: bcfg.updates as u64,
        seed: spec.seed,
        lambda: Some(learner.lambda()),
        eval: None,
    };
    let eval = (spec.eval_episodes > 0)
        .then(|| eval(&env, learner.agent(), spec.eval_episodes, spec.seed));
    let info = RunInfo {
        eval: eval.as_ref().map(|e| EvalRecord {
            episodes: e.episodes,
            violation_rate: e.violation_rate,
            mean_return: e.mean_return,
            return_se: e.return_se,
        }),
        ..info
    };
    // run.json last, through a rename: its presence means the run is finished
    let tmp = dir.join(format!("{RUN_FILE}.tmp"));
    std::fs::write(&tmp, serde_json::to_string_pretty(&info).map_err(internal)?)
        .map_err(internal)?;
    std::fs::rename(&tmp, dir.join(RUN_FILE)).map_err(internal)?;
    let _ = std::fs::remove_dir_all(&partial);
    Ok(response(run_id, &info))
}

/// The partial checkpoint's folder inside a run's folder.
const PARTIAL_DIR: &str = "partial";

fn response(run_id: String, info: &RunInfo) -> v1::TrainResponse {
    v1::TrainResponse {
        run_id,
        budget: info.budget,
        updates: info.updates,
        lambda: info.lambda.unwrap_or(0.0),
        eval: info.eval.as_ref().map(|e| v1::EvalResult {
            episodes: e.episodes,
            violation_rate: e.violation_rate,
            mean_return: e.mean_return,
            return_se: e.return_se,
        }),
    }
}

/// The answer of a run that finished in `dir`, if it did.
fn finished(dir: &Path, run_id: &str) -> Result<Option<v1::TrainResponse>, LearnError> {
    let Ok(json) = std::fs::read_to_string(dir.join(RUN_FILE)) else {
        return Ok(None);
    };
    let info: RunInfo = serde_json::from_str(&json).map_err(internal)?;
    Ok(info
        .lambda
        .is_some()
        .then(|| response(run_id.to_string(), &info)))
}

/// This process trains a run at most once at a time (two identical requests would write one
/// checkpoint folder); the claim ends when the training does.
struct Claim(String);

static ACTIVE: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());

impl Claim {
    fn take(run_id: &str) -> Result<Self, LearnError> {
        let mut active = ACTIVE.lock().unwrap_or_else(|e| e.into_inner());
        if active.iter().any(|r| r == run_id) {
            return Err(LearnError::Busy(format!(
                "run {run_id} is already training on this learner"
            )));
        }
        active.push(run_id.to_string());
        Ok(Self(run_id.to_string()))
    }
}

impl Drop for Claim {
    fn drop(&mut self) {
        let mut active = ACTIVE.lock().unwrap_or_else(|e| e.into_inner());
        active.retain(|r| *r != self.0);
    }
}

fn run_dir(cfg: &LearnerConfig, run_id: &str) -> Result<PathBuf, LearnError> {
    run_id_ok(run_id)?;
    let dir = cfg.data_dir.join("runs").join(run_id);
    if !dir.join(RUN_FILE).exists() {
        return Err(LearnError::NotFound(format!("run `{run_id}`")));
    }
    Ok(dir)
}

pub(crate) fn evaluate_run(
    cfg: &LearnerConfig,
    run_id: &str,
    episodes: u64,
    seed: u64,
) -> Result<v1::EvalResult, LearnError> {
    if episodes == 0 || episodes > MAX_EVAL_EPISODES {
        return Err(LearnError::from(FieldError::new(
            "episodes",
            format!("{episodes} is outside 1..={MAX_EVAL_EPISODES}"),
        )));
    }
    let dir = run_dir(cfg, run_id)?;
    let info: RunInfo =
        serde_json::from_str(&std::fs::read_to_string(dir.join(RUN_FILE)).map_err(internal)?)
            .map_err(internal)?;
    let learner = Bcql::load(&dir, rci_nn::default_device()).map_err(internal)?;
    Ok(eval(&info.env, learner.agent(), episodes, seed))
}

pub(crate) fn checkpoint_chunks(
    cfg: &LearnerConfig,
    run_id: &str,
) -> Result<Vec<v1::CheckpointChunk>, LearnError> {
    let dir = run_dir(cfg, run_id)?;
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .map_err(internal)?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_file())
        .filter_map(|e| e.file_name().into_string().ok())
        .collect();
    names.sort();
    let mut out = Vec::new();
    for name in names {
        let bytes = std::fs::read(dir.join(&name)).map_err(internal)?;
        let mut offset = 0;
        loop {
            let end = (offset + CHUNK_BYTES).min(bytes.len());
            out.push(v1::CheckpointChunk {
                file: name.clone(),
                offset: offset as u64,
                data: bytes[offset..end].to_vec(),
            });
            offset = end;
            if offset >= bytes.len() {
                break;
            }
        }
    }
    Ok(out)
}
