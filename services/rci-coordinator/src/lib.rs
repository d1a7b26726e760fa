//! The coordinator: the front door for labeling jobs and the dispatcher of their shards.
//!
//! * `rci.v1.Coordinator`: submit (validated field by field; a refused job stores nothing),
//!   get, watch (a stream of snapshots), cancel, list.
//! * `rci.v1.ActorRegistry`: actors register, heartbeat, lease shards (episode-id ranges)
//!   and report them done; the ledger is [`rci_jobs::Store`].
//! * A driver task finalizes jobs whose shards are all done: it asks the redistributor for
//!   the job's dense costs, checks that every episode id arrived exactly once and in order,
//!   and writes the dataset with [`rci_data::write_dataset`]. Running jobs resume after a
//!   restart because all of this state is in the store.

mod driver;
mod grpc;
mod label;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use rci_costs::{CostConfig, CostMethod};
use rci_env_rpc::JobEnv;
use rci_jobs::Store;
use rci_proto::MAX_MESSAGE_BYTES;
use rci_proto::v1::actor_registry_server::ActorRegistryServer;
use rci_proto::v1::coordinator_server::CoordinatorServer;
use rci_rollout::GenerateConfig;
use serde::{Deserialize, Serialize};
use tokio::net::TcpListener;
use tokio::sync::{Notify, watch};

rci_service::service_config! {
    /// Settings of the coordinator.
    pub struct CoordinatorConfig, flags CoordinatorFlags {
        /// The job store (`jobs.sqlite`) and job outputs (`jobs/<id>/dataset.parquet`).
        data_dir: PathBuf = PathBuf::from("out/coordinator"),
        /// Redistributor address.
        redistributor: String = "127.0.0.1:50053".into(),
        /// Learner address; jobs that ask for training are refused without one.
        learner: Option<String> = None,
        /// Seconds a shard lease lasts without a heartbeat.
        lease_ttl_s: f64 = 30.0,
        /// Seconds between actor heartbeats (told to actors on registration).
        heartbeat_s: f64 = 5.0,
        /// Episodes per shard when a submission does not say.
        shard_episodes: u64 = 256,
        /// Most shards one job may have.
        max_shards: u64 = 100_000,
        /// Most bytes one shard may take (episodes x steps x row bytes, at the env's full
        /// episode length), checked at submission: a shard travels as one shared-memory sample
        /// or one spooled upload, so it must fit the deployment's `/dev/shm` (64 MiB in the
        /// compose cluster) with room to spare.
        max_shard_bytes: u64 = 32 << 20,
        /// Lease attempts a shard gets (failed by its actor, or its lease expired) before its
        /// job fails with the last error: a job that makes every actor fail ends.
        max_attempts: u32 = rci_jobs::DEFAULT_MAX_ATTEMPTS,
        /// Bytes of steps (`rci_core::row_bytes` each) a label request holds in memory at
        /// once: it is read, labeled and costed in windows of this size, so a request of any
        /// size costs the coordinator about this much (and one trajectory, if larger).
        label_window_bytes: u64 = 16 << 20,
        /// Bytes of steps a learned cost method fits on, what the redistributor holds while
        /// fitting. RCI fits on a seeded random subset of a larger request's trajectories;
        /// Hazard, applied in the same pass, refuses a larger request.
        label_fit_max_bytes: u64 = 1 << 30,
        /// Bytes of steps one label request may spool to disk in all.
        label_max_bytes: u64 = 64 << 30,
        /// Label requests served at once; one more is answered RESOURCE_EXHAUSTED at once
        /// (each holds a few windows in memory and a redistributor call).
        label_max_concurrent: u32 = 4,
        /// Milliseconds between the driver's scans (and job watchers' polls).
        poll_ms: u64 = 200,
        /// Seconds in-flight work may run on after a shutdown signal.
        grace_s: f64 = 10.0,
        /// Address of the Prometheus `/metrics` endpoint (e.g. 0.0.0.0:9464); unset = off.
        metrics_listen: Option<String> = None,
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("data dir {0}: {1}")]
    DataDir(PathBuf, std::io::Error),
    #[error("job store: {0}")]
    Store(#[from] rci_jobs::StoreError),
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("metrics: {0}")]
    Metrics(#[from] rci_service::metrics::MetricError),
    #[error("security: {0}")]
    Security(#[from] rci_service::SecurityError),
}

/// The coordinator's own metrics (the job store's gauges are read at scrape time).
#[derive(Debug)]
pub(crate) struct CoordinatorMetrics {
    pub shards_leased: prometheus::IntCounter,
    pub shards_completed: prometheus::IntCounter,
    /// Shards handed out again after their lease expired (a dead or hung actor).
    pub lease_expiries: prometheus::IntCounter,
    /// Shards an actor gave back with an error.
    pub shard_failures: prometheus::IntCounter,
}

impl CoordinatorMetrics {
    fn register(m: &rci_service::Metrics) -> Result<Self, rci_service::metrics::MetricError> {
        Ok(Self {
            shards_leased: m.counter("shards_leased_total", "Shard leases handed to actors")?,
            shards_completed: m.counter("shards_completed_total", "Shards recorded done")?,
            lease_expiries: m.counter(
                "lease_expiries_total",
                "Shards leased again after their lease expired (the actor died or hung)",
            )?,
            shard_failures: m.counter(
                "shard_failures_total",
                "Shards an actor failed and gave back",
            )?,
        })
    }

    /// Jobs by state and shards by lease state, read from the store at every scrape.
    fn watch_store(
        m: &rci_service::Metrics,
        state: std::sync::Weak<State>,
    ) -> Result<(), rci_service::metrics::MetricError> {
        let jobs = m.gauges("jobs", "Jobs by state", &["state"])?;
        let shards = m.gauges(
            "shards",
            "Shards of open jobs: pending (waiting for an actor), leased (live lease), expired (lease ran out, not yet re-leased)",
            &["state"],
        )?;
        m.on_scrape(move || {
            let Some(st) = state.upgrade() else { return };
            match st.store.gauges(rci_service::now_ms()) {
                Ok(g) => {
                    for (s, n) in g.jobs {
                        jobs.with_label_values(&[s.name()]).set(n as i64);
                    }
                    for (s, n) in [
                        ("pending", g.shards_pending),
                        ("leased", g.shards_leased),
                        ("expired", g.shards_expired),
                    ] {
                        shards.with_label_values(&[s]).set(n as i64);
                    }
                }
                Err(e) => tracing::warn!(error = %e, "metrics: reading the job store"),
            }
        });
        Ok(())
    }
}

/// A job's spec as the store keeps it (the JSON in `jobs.spec_json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredSpec {
    /// A native env's JSON is the bare `EnvConfig`, as before remote envs existed.
    pub generate: GenerateConfig<JobEnv>,
    pub method: CostMethod,
    pub cost_config: CostConfig,
    pub shard_episodes: u64,
    /// Train on the learner after the dataset is written.
    #[serde(default)]
    pub train: Option<TrainStored>,
    /// Or several trainings, one stacked model on the learner (TrainMany); at most one of
    /// `train` and `train_many` is set.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub train_many: Vec<TrainStored>,
}

/// A job's training: one Train, or one TrainMany of several specs.
#[derive(Debug, Clone, Copy)]
pub enum Training<'a> {
    One(&'a TrainStored),
    Many(&'a [TrainStored]),
}

/// The training part of a job (rci.v1.TrainSpec).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainStored {
    pub budget_percentile: f64,
    pub preset: String,
    pub updates: u64,
    pub eval_episodes: u64,
    pub seed: u64,
    /// `""`/`bcql` or a BC baseline (`bc-all`, `bc-safe`); absent in older jobs: BCQ-L.
    #[serde(default)]
    pub learner: String,
}

impl TrainStored {
    /// The spec as checked at submission (`preset` is the checked name).
    pub fn from_wire(t: &rci_proto::v1::TrainSpec, preset: &str) -> Self {
        Self {
            budget_percentile: t.budget_percentile,
            preset: preset.into(),
            updates: t.updates,
            eval_episodes: t.eval_episodes,
            seed: t.seed,
            learner: t.learner.clone(),
        }
    }

    pub fn to_wire(&self) -> rci_proto::v1::TrainSpec {
        rci_proto::v1::TrainSpec {
            budget_percentile: self.budget_percentile,
            preset: self.preset.clone(),
            updates: self.updates,
            eval_episodes: self.eval_episodes,
            seed: self.seed,
            learner: self.learner.clone(),
            // a job's runs evaluate on the job's own env (submission refuses another), train on
            // its own dataset with a preset and budget percentile (submission refuses the rest)
            eval_env: None,
            bcql_config_json: String::new(),
            budget: None,
            dataset_path: String::new(),
        }
    }
}

/// The learner's report as the store keeps it (`jobs.result_json`): a [`TrainResult`] for a
/// job's `train`, a JSON array of them, in spec order, for its `train_many`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainResult {
    pub run_id: String,
    pub budget: f64,
    pub updates: u64,
    pub lambda: f64,
    /// The largest lambda of the training. Absent in older results: 0.
    #[serde(default)]
    pub lambda_max: f64,
    /// (episodes, violation rate, mean return, standard error)
    pub eval: Option<(u64, f64, f64, f64)>,
}

impl TrainResult {
    pub fn from_wire(r: &rci_proto::v1::TrainResponse) -> Self {
        Self {
            run_id: r.run_id.clone(),
            budget: r.budget,
            updates: r.updates,
            lambda: r.lambda,
            lambda_max: r.lambda_max,
            eval: r
                .eval
                .as_ref()
                .map(|e| (e.episodes, e.violation_rate, e.mean_return, e.return_se)),
        }
    }

    pub fn to_wire(&self) -> rci_proto::v1::TrainResponse {
        rci_proto::v1::TrainResponse {
            run_id: self.run_id.clone(),
            budget: self.budget,
            updates: self.updates,
            lambda: self.lambda,
            lambda_max: self.lambda_max,
            eval: self
                .eval
                .map(|(episodes, violation_rate, mean_return, return_se)| {
                    rci_proto::v1::EvalResult {
                        episodes,
                        violation_rate,
                        mean_return,
                        return_se,
                    }
                }),
        }
    }
}

/// What the handlers and the driver share.
#[derive(Debug)]
pub(crate) struct State {
    pub store: Store,
    pub cfg: CoordinatorConfig,
    /// Poked when a shard completes, so the driver need not wait for its next scan.
    pub wake: Notify,
    /// Train-stage attempts per job that ended in a transport failure (the learner crashed or
    /// restarted mid-request); bounded by `max_attempts`. In memory: a coordinator restart
    /// gives every job a fresh budget.
    pub train_attempts: std::sync::Mutex<std::collections::HashMap<String, u32>>,
    pub metrics: CoordinatorMetrics,
    /// One permit per label request in progress ([`CoordinatorConfig::label_max_concurrent`]).
    pub label_permits: Arc<tokio::sync::Semaphore>,
}

/// Why a connection to another service was not made.
#[derive(Debug)]
pub(crate) enum Dial {
    /// The address or the TLS files are wrong: retrying will not help.
    Config(String),
    /// The service did not answer.
    Down(String),
}

impl State {
    /// A channel to `addr` (the redistributor or the learner) as configured: TLS when
    /// `tls_ca` is set, the internal token on every call, 2 s to connect.
    pub async fn dial(&self, addr: &str) -> Result<rci_service::AuthChannel, Dial> {
        let sec = self.cfg.security();
        let endpoint = sec
            .endpoint(addr)
            .map_err(|e| Dial::Config(e.to_string()))?
            .connect_timeout(Duration::from_secs(2));
        let channel = endpoint
            .connect()
            .await
            .map_err(|e| Dial::Down(e.to_string()))?;
        sec.authorize(channel, rci_service::Audience::Internal)
            .map_err(|e| Dial::Config(e.to_string()))
    }

    pub fn ttl_ms(&self) -> i64 {
        (self.cfg.lease_ttl_s * 1000.0) as i64
    }

    pub fn output_path(&self, job_id: &str) -> PathBuf {
        self.cfg
            .data_dir
            .join("jobs")
            .join(job_id)
            .join("dataset.parquet")
    }
}

/// Serve both services on `listener` and run the job driver until `shutdown`; then
/// in-flight requests and dataset assembly get `grace_s` to finish (an unfinished job stays
/// running in the store and resumes on the next start).
pub async fn serve(
    listener: TcpListener,
    cfg: CoordinatorConfig,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    // TLS files and tokens are checked before anything else happens
    let mut server = cfg.security().server()?;
    std::fs::create_dir_all(&cfg.data_dir)
        .map_err(|e| ServeError::DataDir(cfg.data_dir.clone(), e))?;
    // A label request's spool dies with the call that made it: one left by a crash is garbage.
    let stale = cfg.data_dir.join(label::SPOOL_DIR);
    if stale.exists() {
        std::fs::remove_dir_all(&stale).map_err(|e| ServeError::DataDir(stale.clone(), e))?;
    }
    let store = Store::open(&cfg.data_dir.join("jobs.sqlite"))?.with_max_attempts(cfg.max_attempts);
    let resumed = store.jobs_in_state(rci_jobs::JobState::Running)?;
    for j in &resumed {
        tracing::info!(job_id = %j.job_id, shards_done = j.shards_done, shards_total = j.shards_total, "resuming job");
    }
    let grace = Duration::from_secs_f64(cfg.grace_s.max(0.0));
    let metrics = rci_service::Metrics::new("coordinator");
    let coordinator_metrics = CoordinatorMetrics::register(&metrics)?;
    let metrics_listen = cfg.metrics_listen.clone();
    let label_permits = Arc::new(tokio::sync::Semaphore::new(
        cfg.label_max_concurrent.max(1) as usize
    ));
    let state = Arc::new(State {
        label_permits,
        store,
        cfg,
        wake: Notify::new(),
        train_attempts: Default::default(),
        metrics: coordinator_metrics,
    });
    CoordinatorMetrics::watch_store(&metrics, Arc::downgrade(&state))?;
    let _metrics_endpoint =
        rci_service::metrics::maybe_serve(metrics_listen.as_deref(), &metrics).await?;
    let (stop_tx, stop_rx) = watch::channel(false);
    let driver = tokio::spawn(driver::run(state.clone(), stop_rx));

    let (reporter, health, reflection) = rci_service::health_and_reflection();
    reporter.set_serving::<CoordinatorServer<grpc::Api>>().await;
    reporter
        .set_serving::<ActorRegistryServer<grpc::Api>>()
        .await;
    let api = grpc::Api {
        state: state.clone(),
    };
    let router = server
        .add_service(health)
        .add_service(reflection)
        .add_service(
            CoordinatorServer::new(api.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
        .add_service(
            ActorRegistryServer::new(api)
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        );
    tracing::info!(
        addr = ?listener.local_addr().ok(),
        data_dir = %state.cfg.data_dir.display(),
        redistributor = %state.cfg.redistributor,
        "coordinator serving"
    );
    let signal = async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    };
    let served = rci_service::serve_with_grace(listener, grace, signal, router).await;
    match tokio::time::timeout(grace + Duration::from_secs(1), driver).await {
        Ok(_) => {}
        Err(_) => tracing::warn!(outcome = "grace_expired", "driver did not stop in time"),
    }
    served?;
    Ok(())
}
