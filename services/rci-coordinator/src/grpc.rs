//! The gRPC handlers: validation, store calls, conversions. Store errors map to a
//! `Status` in one place ([`store_status`]).

use std::pin::Pin;
use std::sync::Arc;

use rci_costs::{CostConfig, CostMethod};
use rci_jobs::{Completion, JobRecord, JobState, NewJob, StoreError, split_episodes};
use rci_proto::v1::actor_registry_server::ActorRegistry;
use rci_proto::v1::coordinator_server::Coordinator;
use rci_proto::v1::{self};
use rci_rollout::EnvSource;
use rci_service::now_ms;
use rci_service::spec::FieldError;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use crate::{State, StoredSpec};

#[derive(Debug, Clone)]
pub(crate) struct Api {
    pub state: Arc<State>,
}

pub(crate) fn store_status(e: StoreError) -> Status {
    match e {
        StoreError::NotFound(what) => Status::not_found(format!("{what} not found")),
        StoreError::Exists(what) => Status::already_exists(format!("{what} already exists")),
        other => Status::internal(other.to_string()),
    }
}

fn state_to_wire(s: JobState) -> v1::JobState {
    match s {
        JobState::Queued => v1::JobState::Queued,
        JobState::Running => v1::JobState::Running,
        JobState::Succeeded => v1::JobState::Succeeded,
        JobState::Failed => v1::JobState::Failed,
        JobState::Cancelled => v1::JobState::Cancelled,
    }
}

pub(crate) fn job_to_wire(j: &JobRecord) -> v1::Job {
    v1::Job {
        job_id: j.job_id.clone(),
        state: state_to_wire(j.state) as i32,
        stage: j.stage.clone(),
        env: j.env.clone(),
        cost_method: j.method.clone(),
        seed: j.seed,
        episodes: j.episodes,
        shards_total: j.shards_total,
        shards_done: j.shards_done,
        episodes_done: j.episodes_done,
        steps_done: j.steps_done,
        output_path: j.output_path.clone().unwrap_or_default(),
        error: j.error.clone().unwrap_or_default(),
        created_ms: j.created_ms,
        updated_ms: j.updated_ms,
        train: j
            .result_json
            .as_deref()
            .and_then(|r| serde_json::from_str::<crate::TrainResult>(r).ok())
            .map(|r| r.to_wire()),
        train_many: j
            .result_json
            .as_deref()
            .and_then(|r| serde_json::from_str::<Vec<crate::TrainResult>>(r).ok())
            .map(|rs| rs.iter().map(crate::TrainResult::to_wire).collect())
            .unwrap_or_default(),
    }
}

/// Validate a submission into the spec the store keeps, naming the first bad field.
pub(crate) fn validate_submission(
    r: &v1::SubmitJobRequest,
    cfg: &crate::CoordinatorConfig,
) -> Result<StoredSpec, FieldError> {
    let (default_shard, max_shards, has_learner) =
        (cfg.shard_episodes, cfg.max_shards, cfg.learner.is_some());
    let g = r
        .generate
        .as_ref()
        .ok_or_else(|| FieldError::new("generate", "is required"))?;
    let generate = rci_env_rpc::spec::job_config(g, "generate")?;
    let method: CostMethod = r
        .cost_method
        .parse()
        .map_err(|e: rci_costs::CostError| FieldError::new("cost_method", e.to_string()))?;
    let cost_config: CostConfig = if r.cost_config_json.trim().is_empty() {
        CostConfig::default()
    } else {
        serde_json::from_str(&r.cost_config_json)
            .map_err(|e| FieldError::new("cost_config_json", e.to_string()))?
    };
    // Refused here, not after the rollout it would otherwise waste.
    if let Some((field, why)) = cost_config.decomp.invalid_field() {
        return Err(FieldError::new(
            format!("cost_config_json.decomp.{field}"),
            why,
        ));
    }
    if let Some(remote) = generate.env.remote() {
        let needs_labels = !matches!(method, CostMethod::Vanilla | CostMethod::Sparse);
        if !remote.spec.reports_unsafe && needs_labels {
            return Err(FieldError::new(
                "cost_method",
                format!(
                    "`{}` learns from stop labels, and `{}` reports no unsafe signal, so every \
                     episode would be unlabeled (vanilla or sparse; label later with rci \
                     dataset import)",
                    method.name(),
                    remote.name
                ),
            ));
        }
        if method == CostMethod::Oracle && !remote.spec.reports_margin {
            return Err(FieldError::new(
                "cost_method",
                format!(
                    "oracle reads the distance to the unsafe set, which `{}` does not report",
                    remote.name
                ),
            ));
        }
    }
    let shard_episodes = if r.shard_episodes == 0 {
        default_shard.max(1)
    } else {
        r.shard_episodes
    };
    let shards = generate.episodes.div_ceil(shard_episodes);
    if shards > max_shards {
        return Err(FieldError::new(
            "shard_episodes",
            format!("{shard_episodes} gives {shards} shards, more than the limit of {max_shards}"),
        ));
    }
    // The resource bound: a shard's worst case (every episode at full length) must fit.
    let (obs_dim, act_dim) = generate.env.dims();
    let per_episode =
        generate.env.max_steps() as u64 * rci_core::row_bytes(obs_dim, act_dim) as u64;
    let shard_bytes = shard_episodes.min(generate.episodes) * per_episode;
    if shard_bytes > cfg.max_shard_bytes {
        let field = if per_episode > cfg.max_shard_bytes {
            "generate.env_config_json"
        } else {
            "shard_episodes"
        };
        return Err(FieldError::new(
            field,
            format!(
                "a shard of {} episodes of up to {} steps takes up to {shard_bytes} bytes, more \
                 than this coordinator's max_shard_bytes {}",
                shard_episodes.min(generate.episodes),
                generate.env.max_steps(),
                cfg.max_shard_bytes
            ),
        ));
    }
    // A job evaluates on the env it rolled out on; another env is the learner's Train.
    if let Some(field) = r
        .train
        .iter()
        .chain(&r.train_many)
        .any(|t| t.eval_env.is_some())
        .then_some(if r.train.is_some() {
            "train.eval_env"
        } else {
            "train_many[].eval_env"
        })
    {
        return Err(FieldError::new(
            field,
            "a job's runs evaluate on the job's own env; to evaluate on another env server, \
             call the learner's Train on the job's dataset",
        ));
    }
    // A job trains on the dataset it wrote, with a preset at a percentile; the rest is for a
    // client that calls the learner itself (`rci sweep --cluster`).
    for (i, t) in r.train.iter().chain(&r.train_many).enumerate() {
        let at = if r.train.is_some() {
            "train".to_string()
        } else {
            format!("train_many[{i}]")
        };
        for (set, name) in [
            (!t.bcql_config_json.is_empty(), "bcql_config_json"),
            (t.budget.is_some(), "budget"),
            (!t.dataset_path.is_empty(), "dataset_path"),
        ] {
            if set {
                return Err(FieldError::new(
                    format!("{at}.{name}"),
                    "a job trains on its own dataset with a preset at a budget percentile; \
                     call the learner's Train or TrainMany for this",
                ));
            }
        }
    }
    let train = match &r.train {
        None => None,
        Some(t) => {
            let preset = rci_service::spec::check_train(t, "train")?;
            if !has_learner {
                return Err(FieldError::new(
                    "train",
                    "this coordinator has no learner configured (--learner)",
                ));
            }
            Some(crate::TrainStored::from_wire(t, preset))
        }
    };
    let train_many = if r.train_many.is_empty() {
        Vec::new()
    } else {
        if r.train.is_some() {
            return Err(FieldError::new(
                "train_many",
                "give `train` or `train_many`, not both",
            ));
        }
        let preset = rci_service::spec::check_train_many(&r.train_many, "train_many")?;
        if !has_learner {
            return Err(FieldError::new(
                "train_many",
                "this coordinator has no learner configured (--learner)",
            ));
        }
        r.train_many
            .iter()
            .map(|t| crate::TrainStored::from_wire(t, preset))
            .collect()
    };
    Ok(StoredSpec {
        generate,
        method,
        cost_config,
        shard_episodes,
        train,
        train_many,
    })
}

/// A remote env's spec comes from its server: ask it (one session of one env), so a job is
/// accepted only for an env that exists and answers, and every lease carries what it said.
async fn describe_remote_env(r: &mut v1::SubmitJobRequest) -> Result<(), FieldError> {
    let Some(remote) = r.generate.as_mut().and_then(|g| g.remote_env.as_mut()) else {
        return Ok(());
    };
    if remote.spec.is_some() {
        return Err(FieldError::new(
            "generate.remote_env.spec",
            "is filled by the coordinator from the env server; leave it unset",
        ));
    }
    rci_env_rpc::spec::check_remote_env(remote, "generate.remote_env")?;
    let spec = rci_env_rpc::describe(&remote.address, &remote.name, &remote.config_json)
        .await
        .map_err(|e| FieldError::new("generate.remote_env", e))?;
    tracing::info!(address = %remote.address, name = %remote.name, ?spec, "remote env described");
    remote.spec = Some(spec.to_wire());
    Ok(())
}

fn job_id(field: &str, id: &str) -> Result<(), Status> {
    if id.is_empty() {
        Err(Status::from(FieldError::new(field, "is required")))
    } else {
        Ok(())
    }
}

type JobStream = Pin<Box<dyn Stream<Item = Result<v1::Job, Status>> + Send>>;
type LabelStream = Pin<Box<dyn Stream<Item = Result<v1::LabelResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Coordinator for Api {
    async fn submit_job(
        &self,
        request: Request<v1::SubmitJobRequest>,
    ) -> Result<Response<v1::Job>, Status> {
        let mut r = request.into_inner();
        let cfg = &self.state.cfg;
        describe_remote_env(&mut r).await?;
        let spec = validate_submission(&r, cfg)?;
        let id = match r.request_id.as_str() {
            "" => format!("job-{}", uuid::Uuid::new_v4().simple()),
            key => {
                // `job-` + 48 stays within the 64 characters services allow in file names.
                rci_service::file_safe_id("request_id", key, 48)?;
                format!("job-{key}")
            }
        };
        let new = NewJob {
            job_id: id.clone(),
            kind: "generate".into(),
            spec_json: serde_json::to_string(&spec).map_err(|e| Status::internal(e.to_string()))?,
            env: spec.generate.env.name().into(),
            method: spec.method.name().into(),
            seed: spec.generate.seed,
            episodes: spec.generate.episodes,
        };
        let shards = split_episodes(spec.generate.episodes, spec.shard_episodes);
        let job = match self.state.store.create_job(&new, &shards, now_ms()) {
            Ok(job) => job,
            // A retry of the same keyed submission: the job it made, whatever its state.
            Err(StoreError::Exists(_)) if !r.request_id.is_empty() => {
                let existing = self
                    .state
                    .store
                    .get_job(&id)
                    .map_err(store_status)?
                    .ok_or_else(|| Status::internal("job vanished"))?;
                if existing.spec_json != new.spec_json {
                    return Err(Status::already_exists(format!(
                        "request_id: `{}` was used for a different submission ({id})",
                        r.request_id
                    )));
                }
                tracing::info!(job_id = %id, "resubmission of a keyed job; returning it");
                return Ok(Response::new(job_to_wire(&existing)));
            }
            Err(e) => return Err(store_status(e)),
        };
        tracing::info!(
            job_id = %id,
            env = %new.env,
            method = %new.method,
            seed = new.seed,
            episodes = new.episodes,
            shards = shards.len(),
            "job submitted"
        );
        Ok(Response::new(job_to_wire(&job)))
    }

    async fn get_job(
        &self,
        request: Request<v1::GetJobRequest>,
    ) -> Result<Response<v1::Job>, Status> {
        let id = request.into_inner().job_id;
        job_id("job_id", &id)?;
        let job = self
            .state
            .store
            .get_job(&id)
            .map_err(store_status)?
            .ok_or_else(|| Status::not_found(format!("job `{id}` not found")))?;
        Ok(Response::new(job_to_wire(&job)))
    }

    type WatchJobStream = JobStream;

    async fn watch_job(
        &self,
        request: Request<v1::GetJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let id = request.into_inner().job_id;
        job_id("job_id", &id)?;
        let first = self
            .state
            .store
            .get_job(&id)
            .map_err(store_status)?
            .ok_or_else(|| Status::not_found(format!("job `{id}` not found")))?;
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        let state = self.state.clone();
        tokio::spawn(async move {
            let poll = std::time::Duration::from_millis(state.cfg.poll_ms.max(10));
            let mut last = first;
            if tx.send(Ok(job_to_wire(&last))).await.is_err() {
                return;
            }
            while !last.state.is_terminal() {
                tokio::time::sleep(poll).await;
                let now = match state.store.get_job(&id) {
                    Ok(Some(j)) => j,
                    Ok(None) => return,
                    Err(e) => {
                        let _ = tx.send(Err(store_status(e))).await;
                        return;
                    }
                };
                if now != last {
                    if tx.send(Ok(job_to_wire(&now))).await.is_err() {
                        return;
                    }
                    last = now;
                }
            }
        });
        Ok(Response::new(
            Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx)) as JobStream,
        ))
    }

    async fn cancel_job(
        &self,
        request: Request<v1::GetJobRequest>,
    ) -> Result<Response<v1::Job>, Status> {
        let id = request.into_inner().job_id;
        job_id("job_id", &id)?;
        let job = self
            .state
            .store
            .cancel_job(&id, now_ms())
            .map_err(store_status)?;
        tracing::info!(job_id = %id, state = %job.state, "cancel requested");
        if job.state == rci_jobs::JobState::Cancelled {
            // Like a finished job's, a cancelled job's spooled shards are no longer needed.
            let state = self.state.clone();
            tokio::spawn(async move { crate::driver::release_spool(&state, &id).await });
        }
        Ok(Response::new(job_to_wire(&job)))
    }

    type LabelTrajectoriesStream = LabelStream;

    async fn label_trajectories(
        &self,
        request: Request<tonic::Streaming<v1::LabelRequest>>,
    ) -> Result<Response<Self::LabelTrajectoriesStream>, Status> {
        let rx = crate::label::label(&self.state, request.into_inner()).await?;
        Ok(Response::new(
            Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx)) as LabelStream,
        ))
    }

    async fn list_jobs(
        &self,
        request: Request<v1::ListJobsRequest>,
    ) -> Result<Response<v1::ListJobsResponse>, Status> {
        let limit = match request.into_inner().limit {
            0 => 100,
            n => n.min(10_000),
        };
        let jobs = self.state.store.list_jobs(limit).map_err(store_status)?;
        Ok(Response::new(v1::ListJobsResponse {
            jobs: jobs.iter().map(job_to_wire).collect(),
        }))
    }
}

#[tonic::async_trait]
impl ActorRegistry for Api {
    async fn register(
        &self,
        request: Request<v1::RegisterRequest>,
    ) -> Result<Response<v1::RegisterResponse>, Status> {
        let r = request.into_inner();
        let id = format!("actor-{}", uuid::Uuid::new_v4().simple());
        self.state
            .store
            .register_actor(&id, &r.name, now_ms())
            .map_err(store_status)?;
        tracing::info!(actor_id = %id, name = %r.name, threads = r.threads, "actor registered");
        Ok(Response::new(v1::RegisterResponse {
            actor_id: id,
            heartbeat_interval_ms: (self.state.cfg.heartbeat_s * 1000.0) as u64,
        }))
    }

    async fn heartbeat(
        &self,
        request: Request<v1::HeartbeatRequest>,
    ) -> Result<Response<v1::HeartbeatResponse>, Status> {
        let r = request.into_inner();
        job_id("actor_id", &r.actor_id)?;
        let working_on = r
            .working_on
            .as_ref()
            .map(|l| (l.job_id.as_str(), l.shard_id, l.attempt));
        let leases = self
            .state
            .store
            .heartbeat(&r.actor_id, working_on, now_ms(), self.state.ttl_ms())
            .map_err(store_status)?;
        Ok(Response::new(v1::HeartbeatResponse { leases }))
    }

    async fn pull_work(
        &self,
        request: Request<v1::PullWorkRequest>,
    ) -> Result<Response<v1::PullWorkResponse>, Status> {
        let id = request.into_inner().actor_id;
        job_id("actor_id", &id)?;
        let Some(l) = self
            .state
            .store
            .lease_shard(&id, now_ms(), self.state.ttl_ms())
            .map_err(store_status)?
        else {
            return Ok(Response::new(v1::PullWorkResponse { lease: None }));
        };
        let spec: StoredSpec = serde_json::from_str(&l.spec_json)
            .map_err(|e| Status::internal(format!("stored spec of {}: {e}", l.job_id)))?;
        self.state.metrics.shards_leased.inc();
        if l.after_expiry {
            self.state.metrics.lease_expiries.inc();
        }
        tracing::info!(
            job_id = %l.job_id,
            shard_id = l.shard_id,
            attempt = l.attempt,
            actor_id = %id,
            after_expiry = l.after_expiry,
            "shard leased"
        );
        Ok(Response::new(v1::PullWorkResponse {
            lease: Some(v1::ShardLease {
                job_id: l.job_id,
                shard_id: l.shard_id,
                attempt: l.attempt,
                episode_start: l.episodes.start,
                episode_end: l.episodes.end,
                generate: Some(rci_env_rpc::spec::job_spec(&spec.generate)),
                deadline_ms: l.deadline_ms,
            }),
        }))
    }

    async fn complete_shard(
        &self,
        request: Request<v1::CompleteShardRequest>,
    ) -> Result<Response<v1::CompleteShardResponse>, Status> {
        let r = request.into_inner();
        job_id("job_id", &r.job_id)?;
        let c = self
            .state
            .store
            .complete_shard(
                &r.job_id,
                r.shard_id,
                &r.actor_id,
                r.episodes,
                r.steps,
                now_ms(),
            )
            .map_err(store_status)?;
        tracing::info!(
            job_id = %r.job_id,
            shard_id = r.shard_id,
            attempt = r.attempt,
            actor_id = %r.actor_id,
            outcome = ?c,
            "shard completion"
        );
        if c == Completion::Recorded {
            self.state.metrics.shards_completed.inc();
            self.state.wake.notify_one();
        }
        Ok(Response::new(v1::CompleteShardResponse {
            recorded: c == Completion::Recorded,
        }))
    }

    async fn fail_shard(
        &self,
        request: Request<v1::FailShardRequest>,
    ) -> Result<Response<v1::FailShardResponse>, Status> {
        let r = request.into_inner();
        job_id("job_id", &r.job_id)?;
        let released = self
            .state
            .store
            .release_shard(&r.job_id, r.shard_id, r.attempt, &r.error, now_ms())
            .map_err(store_status)?;
        self.state.metrics.shard_failures.inc();
        tracing::warn!(
            job_id = %r.job_id,
            shard_id = r.shard_id,
            attempt = r.attempt,
            actor_id = %r.actor_id,
            error = %r.error,
            released = ?released,
            "shard failed by actor"
        );
        if released == rci_jobs::Release::JobFailed {
            tracing::error!(job_id = %r.job_id, shard_id = r.shard_id, "job failed: shard out of attempts");
            self.state.wake.notify_one();
        }
        Ok(Response::new(v1::FailShardResponse {}))
    }
}
