//! One training run: validate, then [`rci_pipeline::train_checkpointed`] (the one way to train
//! on a dataset, with mid-run checkpoints), checkpoint, evaluate.
//! Synchronous; the service calls it on a blocking thread.
//!
//! A run is named by what determines it (the dataset's bytes and the spec), so the same Train
//! request always means the same run: after a crash or a SIGTERM it resumes from the run's
//! last checkpoint (`runs/<run_id>/partial/`, at most `checkpoint_every` updates old), and
//! once finished it is answered from `run.json` without training again.
//!
//! TrainMany is the same runs, several at once: the unfinished ones train as one stacked
//! model ([`rci_pipeline::train_stack_checkpointed`]), each in its own folder with its own
//! checkpoint, so a TrainMany and a Train of one of its specs name, resume and cache the
//! same run.

use std::path::{Path, PathBuf};

use rci_bc::{Bc, BcAgent, BcMode};
use rci_bcql::Bcql;
use rci_env_rpc::JobEnv;
use rci_eval::{EvalConfig, evaluate_on};
use rci_pipeline::{
    Checkpoints, DataEnv, DatasetRun, DatasetRunError, EvalRecord, LearnerPreset, Outcome,
    RUN_FILE, RunRecord, StoredDataset, train_checkpointed, train_stack_checkpointed_on,
};
use rci_proto::{FieldError, v1};
use rci_rollout::Policy;

use crate::LearnerConfig;

pub use rci_service::spec::{MAX_EVAL_EPISODES, MAX_UPDATES};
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

/// The XXH3 of a dataset file's bytes, the part of every run id that names the data.
fn dataset_hash(dataset: &Path) -> Result<u64, LearnError> {
    let bytes = std::fs::read(dataset).map_err(internal)?;
    Ok(xxhash_rust::xxh3::xxh3_64(&bytes))
}

/// The run a Train spec means: the dataset's hash and every spec field.
fn run_id_for(dataset_hash: u64, spec: &v1::TrainSpec) -> String {
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    h.update(&dataset_hash.to_le_bytes());
    h.update(spec.preset.as_bytes());
    for v in [
        spec.budget_percentile.to_bits(),
        spec.updates,
        spec.eval_episodes,
        spec.seed,
    ] {
        h.update(&v.to_le_bytes());
    }
    // only a BC baseline hashes its learner, so BCQ-L's run ids stay what they were
    if !rci_service::spec::is_bcql(&spec.learner) {
        h.update(spec.learner.as_bytes());
    }
    // likewise a named evaluation env: another env is another answer
    if let Some(e) = &spec.eval_env {
        for part in [&e.address, &e.name, &e.config_json] {
            h.update(&(part.len() as u64).to_le_bytes());
            h.update(part.as_bytes());
        }
    }
    // and a client's own configuration or budget (the dataset's path is not the run: its
    // bytes are, and they are hashed above)
    if !spec.bcql_config_json.is_empty() {
        h.update(b"bcql_config_json");
        h.update(&(spec.bcql_config_json.len() as u64).to_le_bytes());
        h.update(spec.bcql_config_json.as_bytes());
    }
    if let Some(d) = spec.budget {
        h.update(b"budget");
        h.update(&d.to_bits().to_le_bytes());
    }
    format!("run-{:016x}", h.digest())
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

/// Where PutDataset keeps the datasets clients send, inside the data dir.
const UPLOADS_DIR: &str = "datasets";
/// The largest dataset PutDataset takes.
pub const MAX_DATASET_BYTES: u64 = 1 << 30;

/// The folder of sent datasets (created on first use).
pub(crate) fn uploads_dir(cfg: &LearnerConfig) -> Result<PathBuf, LearnError> {
    let dir = cfg.data_dir.join(UPLOADS_DIR);
    std::fs::create_dir_all(&dir).map_err(internal)?;
    Ok(dir)
}

/// A sent dataset, written to `tmp` (inside [`uploads_dir`]) with the XXH3 of its bytes:
/// checked to be a dataset the learner can train on, then named by that hash. The same bytes
/// sent twice, or by two learners sharing the data dir, are one file.
pub(crate) fn keep_dataset(
    cfg: &LearnerConfig,
    tmp: &Path,
    hash: u64,
) -> Result<PathBuf, LearnError> {
    let dir = uploads_dir(cfg)?;
    let out = dir.join(format!("{hash:016x}.parquet"));
    let kept = read_stored(tmp).and_then(|_| {
        if out.exists() {
            let _ = std::fs::remove_file(tmp);
            Ok(())
        } else {
            std::fs::rename(tmp, &out).map_err(internal)
        }
    });
    if let Err(e) = kept {
        let _ = std::fs::remove_file(tmp);
        return Err(match e {
            LearnError::Invalid(f) => LearnError::from(FieldError::new("data", f.problem)),
            e => e,
        });
    }
    out.canonicalize().map_err(internal)
}

/// `path` resolved, and inside the dataset root or among the datasets clients sent.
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
    let sent = uploads_dir(cfg)?.canonicalize().map_err(internal)?;
    if !p.starts_with(&root) && !p.starts_with(&sent) {
        return Err(LearnError::from(FieldError::new(
            "dataset_path",
            format!(
                "{path} is outside the dataset root {} and the sent datasets {}",
                root.display(),
                sent.display()
            ),
        )));
    }
    Ok(p)
}

fn eval(
    env: &JobEnv,
    agent: &mut dyn Policy,
    episodes: u64,
    seed: u64,
) -> Result<v1::EvalResult, LearnError> {
    let r = evaluate_on(env, agent, &EvalConfig::new(episodes, seed))
        .map_err(|e| internal(format!("evaluating on env `{}`: {e}", env.name())))?;
    tracing::info!(
        episodes,
        violation_rate = r.violation_rate,
        mean_return = r.mean_return,
        "evaluated"
    );
    Ok(v1::EvalResult {
        episodes,
        violation_rate: r.violation_rate,
        mean_return: r.mean_return,
        return_se: r.return_se,
    })
}

/// A finished run's evaluation as its spec asks (none for `eval_episodes = 0`).
fn planned_eval(p: &Planned, agent: &mut dyn Policy) -> Result<Option<v1::EvalResult>, LearnError> {
    match &p.eval {
        Some((env, _)) if p.spec.eval_episodes > 0 => {
            eval(env, agent, p.spec.eval_episodes, p.spec.seed).map(Some)
        }
        _ => Ok(None),
    }
}

/// The data's env as the service layer names envs (native config, or a remote job's).
fn data_env_json(env: &DataEnv) -> serde_json::Value {
    match env {
        DataEnv::Native(c) => serde_json::to_value(c).expect("env configs serialize"),
        DataEnv::Foreign { foreign } => foreign.config.clone(),
    }
}

/// Where `spec`'s run is evaluated (`rci_env_rpc::eval`), checked now, before any training;
/// `None` when it evaluates nothing and names no env. The second part is what `run.json`
/// records as its `eval_env` (a named server; the data's own env is recorded already).
fn eval_target(
    ds: &StoredDataset,
    spec: &v1::TrainSpec,
    field: &str,
) -> Result<Option<(JobEnv, Option<serde_json::Value>)>, LearnError> {
    if spec.eval_episodes == 0 && spec.eval_env.is_none() {
        return Ok(None);
    }
    let named_field = format!("{field}.eval_env");
    let named = spec
        .eval_env
        .as_ref()
        .map(|w| rci_env_rpc::eval::named_env(w, &named_field))
        .transpose()?;
    let env = rci_env_rpc::eval::eval_env(
        ds.env.name(),
        &data_env_json(&ds.env),
        (ds.batch.obs_dim, ds.batch.act_dim),
        named,
        &named_field,
        "dataset_path",
    )?;
    let record = spec
        .eval_env
        .is_some()
        .then(|| serde_json::to_value(&env).expect("env configs serialize"));
    Ok(Some((env, record)))
}

/// A checked Train spec: the run it asks for and the folder it lives in.
struct Planned {
    spec: v1::TrainSpec,
    run: DatasetRun,
    run_id: String,
    dir: PathBuf,
    /// Where it is evaluated, and what `run.json` records of that (see [`eval_target`]).
    eval: Option<(JobEnv, Option<serde_json::Value>)>,
}

/// Check `spec` (its fields named under `field`) and name its run.
fn plan(
    cfg: &LearnerConfig,
    ds: &StoredDataset,
    data_hash: u64,
    spec: &v1::TrainSpec,
    field: &str,
) -> Result<Planned, LearnError> {
    let preset = rci_service::spec::check_train(spec, field).map_err(LearnError::Invalid)?;
    let preset: LearnerPreset = preset
        .parse()
        .map_err(|e: String| LearnError::from(FieldError::new(format!("{field}.preset"), e)))?;
    let base = (!spec.bcql_config_json.is_empty())
        .then(|| serde_json::from_str::<rci_bcql::BcqlConfig>(&spec.bcql_config_json))
        .transpose()
        .map_err(|e| {
            LearnError::from(FieldError::new(
                format!("{field}.bcql_config_json"),
                format!("not a BCQ-L configuration: {e}"),
            ))
        })?;
    let run = DatasetRun {
        preset,
        budget_percentile: spec.budget_percentile,
        updates: (spec.updates > 0).then_some(spec.updates as usize),
        seed: spec.seed,
        cost_mask: None,
        base,
        budget: spec.budget,
    };
    let run_id = run_id_for(data_hash, spec);
    let dir = cfg.data_dir.join("runs").join(&run_id);
    // a finished run answers from its record; only a run still to train checks its env
    let eval = if dir.join(RUN_FILE).exists() {
        None
    } else {
        eval_target(ds, spec, field)?
    };
    Ok(Planned {
        spec: spec.clone(),
        run,
        run_id,
        dir,
        eval,
    })
}

fn read_stored(path: &Path) -> Result<StoredDataset, LearnError> {
    StoredDataset::read(path).map_err(|e| match e {
        DatasetRunError::Read { .. }
        | DatasetRunError::UnknownEnv { .. }
        | DatasetRunError::EnvConfig { .. }
        | DatasetRunError::Method { .. } => LearnError::from(FieldError::new("dataset_path", e)),
        other => internal(other),
    })
}

/// A training error as the caller's fault (the field named under `field`) or ours.
fn train_error(e: DatasetRunError, field: &str) -> LearnError {
    match e {
        DatasetRunError::Budget(_) => {
            LearnError::from(FieldError::new(format!("{field}.budget_percentile"), e))
        }
        DatasetRunError::Dataset(_) => LearnError::from(FieldError::new("dataset_path", e)),
        other => internal(other),
    }
}

fn log_progress(log: &rci_bcql::TrainLog) {
    tracing::info!(
        update = log.update,
        lambda = log.lambda,
        q_c = log.q_c,
        updates_per_s = log.updates_per_s,
        "bcql progress"
    )
}

fn stopped(run_id: &str, update: u64) -> LearnError {
    LearnError::Stopped(format!(
        "the learner is shutting down: run {run_id} is checkpointed at update {update}; the same Train request resumes it"
    ))
}

pub(crate) fn train(
    cfg: &LearnerConfig,
    dataset: &str,
    spec: &v1::TrainSpec,
    stop: &dyn Fn() -> bool,
) -> Result<v1::TrainResponse, LearnError> {
    rci_service::spec::check_train(spec, "spec").map_err(LearnError::Invalid)?;
    if !spec.dataset_path.is_empty() {
        return Err(LearnError::from(FieldError::new(
            "spec.dataset_path",
            "is TrainMany's; Train's dataset is the request's dataset_path",
        )));
    }
    let path = dataset_path(cfg, dataset)?;
    let ds = read_stored(&path)?;
    let p = plan(cfg, &ds, dataset_hash(&path)?, spec, "spec")?;
    if let Some(done) = finished(&p.dir, &p.run_id)? {
        tracing::info!(run_id = %p.run_id, "already trained; answering from run.json");
        return Ok(done);
    }
    let _claim = Claim::take(&p.run_id)?;
    if let Some(mode) = bc_mode(&spec.learner) {
        return train_bc(&path, &ds, &p, mode, stop);
    }
    tracing::info!(run_id = %p.run_id, env = %ds.env, method = %ds.method, "training BCQ-Lagrangian");
    let partial = p.dir.join(PARTIAL_DIR);
    std::fs::create_dir_all(&p.dir).map_err(internal)?;
    let ckpt = Checkpoints {
        dir: &partial,
        every: cfg.checkpoint_every.max(1),
        stop,
    };
    let outcome = train_checkpointed(
        &ds,
        &p.run,
        rci_nn::default_device(),
        Some(&ckpt),
        &mut |log| log_progress(log),
    )
    .map_err(|e| train_error(e, "spec"))?;
    match outcome {
        Outcome::Finished(t) => finish(&path, &ds, &p, *t),
        Outcome::Stopped { update } => Err(stopped(&p.run_id, update)),
    }
}

/// TrainMany: every spec's Train answer, the runs not yet finished trained as one stack.
pub(crate) fn train_many(
    cfg: &LearnerConfig,
    dataset: &str,
    specs: &[v1::TrainSpec],
    stop: &dyn Fn() -> bool,
) -> Result<Vec<v1::TrainResponse>, LearnError> {
    rci_service::spec::check_train_many(specs, "specs")?;
    // the stack's datasets in the order the specs first name them
    let mut stores: Vec<(String, PathBuf, StoredDataset, u64)> = Vec::new();
    let mut which = Vec::with_capacity(specs.len());
    for (i, s) in specs.iter().enumerate() {
        let name = if s.dataset_path.is_empty() {
            dataset
        } else {
            s.dataset_path.as_str()
        };
        if let Some(at) = stores.iter().position(|(n, ..)| n == name) {
            which.push(at);
            continue;
        }
        let path = dataset_path(cfg, name).map_err(|e| match e {
            LearnError::Invalid(f) if !s.dataset_path.is_empty() => LearnError::Invalid(
                FieldError::new(format!("specs[{i}].dataset_path"), f.problem),
            ),
            e => e,
        })?;
        let ds = read_stored(&path)?;
        let hash = dataset_hash(&path)?;
        stores.push((name.to_string(), path, ds, hash));
        which.push(stores.len() - 1);
    }
    let plans = specs
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let (_, _, ds, hash) = &stores[which[i]];
            plan(cfg, ds, *hash, s, &format!("specs[{i}]"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut answers: Vec<Option<v1::TrainResponse>> = Vec::with_capacity(plans.len());
    for p in &plans {
        answers.push(finished(&p.dir, &p.run_id)?);
    }
    // each distinct unfinished run once, however often the request names it
    let mut todo: Vec<usize> = Vec::new();
    for (i, p) in plans.iter().enumerate() {
        if answers[i].is_none() && !todo.iter().any(|&j| plans[j].run_id == p.run_id) {
            todo.push(i);
        }
    }
    if !todo.is_empty() {
        let _claims = todo
            .iter()
            .map(|&i| Claim::take(&plans[i].run_id))
            .collect::<Result<Vec<_>, _>>()?;
        let ds0 = &stores[which[todo[0]]].2;
        tracing::info!(runs = todo.len(), cached = plans.len() - todo.len(), datasets = stores.len(), env = %ds0.env, method = %ds0.method, "training BCQ-Lagrangian runs as one stack");
        let partials: Vec<PathBuf> = todo
            .iter()
            .map(|&i| plans[i].dir.join(PARTIAL_DIR))
            .collect();
        for &i in &todo {
            std::fs::create_dir_all(&plans[i].dir).map_err(internal)?;
        }
        let ckpts: Vec<Checkpoints<'_>> = partials
            .iter()
            .map(|dir| Checkpoints {
                dir,
                every: cfg.checkpoint_every.max(1),
                stop,
            })
            .collect();
        let runs: Vec<DatasetRun> = todo.iter().map(|&i| plans[i].run.clone()).collect();
        let datasets: Vec<&StoredDataset> = stores.iter().map(|(_, _, ds, _)| ds).collect();
        let todo_which: Vec<usize> = todo.iter().map(|&i| which[i]).collect();
        let outcomes = train_stack_checkpointed_on(
            &datasets,
            &todo_which,
            &runs,
            rci_nn::default_device(),
            &ckpts,
            &mut |k, log| {
                if k == 0 {
                    log_progress(log)
                }
            },
        )
        .map_err(|e| train_error(e, "specs"))?;
        let mut halted = None;
        for (&i, outcome) in todo.iter().zip(outcomes) {
            match outcome {
                Outcome::Finished(t) => {
                    let (_, path, ds, _) = &stores[which[i]];
                    answers[i] = Some(finish(path, ds, &plans[i], *t)?)
                }
                Outcome::Stopped { update } => {
                    halted.get_or_insert(stopped(&plans[i].run_id, update));
                }
            }
        }
        if let Some(e) = halted {
            return Err(e);
        }
    }
    // a run named twice has one answer
    for i in 0..plans.len() {
        if answers[i].is_none() {
            let j = todo
                .iter()
                .copied()
                .find(|&j| plans[j].run_id == plans[i].run_id)
                .expect("every unfinished run was trained");
            answers[i] = answers[j].clone();
        }
    }
    Ok(answers
        .into_iter()
        .map(|a| a.expect("every spec answered"))
        .collect())
}

/// A finished training: save the run, evaluate it, and write `run.json` last.
fn finish(
    path: &Path,
    ds: &StoredDataset,
    p: &Planned,
    trained: rci_pipeline::Trained,
) -> Result<v1::TrainResponse, LearnError> {
    let (learner, budget, env) = (trained.learner, trained.budget, ds.env.clone());
    let lambda_max = trained.lambda_max;
    let dir = &p.dir;
    learner.save(dir).map_err(internal)?;
    let info = RunRecord {
        dataset: path.display().to_string(),
        env,
        eval_env: p.eval.as_ref().and_then(|(_, r)| r.clone()),
        method: ds.method.to_string(),
        budget_percentile: p.spec.budget_percentile,
        budget,
        preset: preset_name(&p.run),
        updates: trained.cfg.updates as u64,
        seed: p.spec.seed,
        lambda: Some(learner.lambda()),
        lambda_max: Some(lambda_max),
        eval: None,
        baseline: None,
    };
    let eval = planned_eval(p, &mut learner.agent())?;
    let info = RunRecord {
        eval: eval.as_ref().map(|e| EvalRecord {
            episodes: e.episodes,
            violation_rate: e.violation_rate,
            mean_return: e.mean_return,
            return_se: e.return_se,
        }),
        ..info
    };
    // run.json last: its presence means the run is finished
    info.write(dir).map_err(internal)?;
    let _ = std::fs::remove_dir_all(dir.join(PARTIAL_DIR));
    Ok(response(p.run_id.clone(), &info))
}

/// What `run.json` names the configuration by: the preset, or `custom` for a client's own.
fn preset_name(run: &DatasetRun) -> String {
    match run.base {
        Some(_) => "custom".into(),
        None => run.preset.name().into(),
    }
}

/// The BC baseline a spec's `learner` names; `None`: BCQ-L (`check_train` refused the rest).
fn bc_mode(learner: &str) -> Option<BcMode> {
    match learner {
        "bc-all" => Some(BcMode::All),
        "bc-safe" => Some(BcMode::Safe),
        _ => None,
    }
}

/// A BC baseline's run: trained whole (seconds at these sizes, so no mid-run checkpoints;
/// a shutdown before it starts refuses it), saved, evaluated, `run.json` last. Its
/// hyperparameters: OSRL's `BCTrainConfig` under `paper`, the embedded default's BC under
/// `quick`; `updates` and `seed` from the spec.
fn train_bc(
    path: &Path,
    ds: &StoredDataset,
    p: &Planned,
    mode: BcMode,
    stop: &dyn Fn() -> bool,
) -> Result<v1::TrainResponse, LearnError> {
    if stop() {
        return Err(LearnError::Stopped(format!(
            "the learner is shutting down: run {} did not start; the same Train request starts it",
            p.run_id
        )));
    }
    let name = rci_pipeline::baseline_name(mode);
    tracing::info!(run_id = %p.run_id, env = %ds.env, baseline = %name, "training a behaviour-cloning baseline");
    let mut cfg = match p.run.preset {
        LearnerPreset::Paper => rci_bc::BcConfig::osrl(),
        _ => rci_bc::BcConfig::default_preset(),
    };
    cfg.seed = p.spec.seed;
    if let Some(u) = p.run.updates {
        cfg.updates = u;
    }
    let field = |e: rci_bc::BcError| LearnError::from(FieldError::new("spec.learner", e));
    let mut bc = Bc::new(
        cfg,
        ds.batch.obs_dim,
        ds.batch.act_dim,
        rci_nn::default_device(),
    )
    .map_err(internal)?;
    bc.train(&ds.batch, mode, &mut |log| {
        tracing::info!(update = log.update, loss = log.loss, "bc progress")
    })
    .map_err(field)?;
    std::fs::create_dir_all(&p.dir).map_err(internal)?;
    bc.save(&p.dir).map_err(internal)?;
    let eval = planned_eval(p, &mut bc.agent())?;
    let info = RunRecord {
        dataset: path.display().to_string(),
        env: ds.env.clone(),
        eval_env: p.eval.as_ref().and_then(|(_, r)| r.clone()),
        method: ds.method.to_string(),
        budget_percentile: p.spec.budget_percentile,
        budget: 0.0,
        preset: p.run.preset.name().into(),
        updates: bc.updates_done,
        seed: p.spec.seed,
        lambda: None,
        lambda_max: None,
        eval: eval.as_ref().map(|e| EvalRecord {
            episodes: e.episodes,
            violation_rate: e.violation_rate,
            mean_return: e.mean_return,
            return_se: e.return_se,
        }),
        baseline: Some(name),
    };
    // run.json last: its presence means the run is finished
    info.write(&p.dir).map_err(internal)?;
    Ok(response(p.run_id.clone(), &info))
}

/// The partial checkpoint's folder inside a run's folder.
const PARTIAL_DIR: &str = "partial";

fn response(run_id: String, info: &RunRecord) -> v1::TrainResponse {
    v1::TrainResponse {
        run_id,
        budget: info.budget,
        updates: info.updates,
        lambda: info.lambda.unwrap_or(0.0),
        lambda_max: info.lambda_max.unwrap_or(0.0),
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
    let Some(info) = RunRecord::read(dir).map_err(internal)? else {
        return Ok(None);
    };
    Ok((info.lambda.is_some() || info.baseline.is_some())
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
    let info = RunRecord::read(&dir)
        .map_err(internal)?
        .ok_or_else(|| LearnError::NotFound(format!("run `{run_id}`")))?;
    let device = rci_nn::default_device();
    let mut agent: Box<dyn Policy> = match &info.baseline {
        None => Box::new(Bcql::load(&dir, device).map_err(internal)?.agent()),
        Some(_) => Box::new(BcAgent::load(&dir, device).map_err(internal)?),
    };
    let env: JobEnv = match (&info.eval_env, &info.env) {
        (Some(named), _) => serde_json::from_value(named.clone()).map_err(internal)?,
        (None, DataEnv::Native(c)) => JobEnv::Native(c.clone()),
        (None, DataEnv::Foreign { foreign }) if foreign.env == "remote" => {
            serde_json::from_value(foreign.config.clone()).map_err(internal)?
        }
        (None, DataEnv::Foreign { foreign }) => {
            return Err(LearnError::from(FieldError::new(
                "run_id",
                format!(
                    "run `{run_id}` trained on `{}` data with no env server named to \
                     evaluate on (train it again with eval_env set)",
                    foreign.env
                ),
            )));
        }
    };
    eval(&env, agent.as_mut(), episodes, seed)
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
