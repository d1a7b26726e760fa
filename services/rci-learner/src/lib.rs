//! The learner service (it also serves every finished run's policy, `rci.v1.Policy`, through
//! [`rci_policy_server`]): BCQ-Lagrangian on a costed dataset at a percentile budget, by the one
//! way to train on a dataset ([`rci_pipeline::train_on_dataset`]), a checkpoint per run
//! ([`rci_bcql::Bcql::save`]), and online evaluation ([`rci_eval::evaluate`]). The
//! algorithms are the library crates'; this crate validates, runs them on a few long-lived
//! threads off the async ones ([`rci_service::TorchWorkers`]) and keeps the runs' folders.

mod run;

use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use rci_proto::MAX_MESSAGE_BYTES;
use rci_proto::v1::learner_server::{Learner, LearnerServer};
use rci_proto::v1::{self};
use tokio::net::TcpListener;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};
use tracing::Instrument;

pub use run::{LearnError, MAX_EVAL_EPISODES, MAX_UPDATES};

rci_service::service_config! {
    /// Settings of the learner.
    pub struct LearnerConfig, flags LearnerFlags {
        /// Runs (`runs/<run_id>/`: checkpoint + `run.json`).
        data_dir: PathBuf = PathBuf::from("out/learner"),
        /// Datasets may be read only from under this folder.
        dataset_root: PathBuf = PathBuf::from("."),
        /// Seconds in-flight requests may run on after a shutdown signal.
        grace_s: f64 = 30.0,
        /// Save a running training's checkpoint every this many updates: a crash loses at
        /// most these, and a shutdown signal is acted on within them.
        checkpoint_every: u64 = 250,
        /// Address of the Prometheus `/metrics` endpoint (e.g. 0.0.0.0:9464); unset = off.
        metrics_listen: Option<String> = None,
        /// The `rci.v1.Policy` service answers for every finished run; concurrent `Act` calls
        /// are merged into one forward pass of at most this many rows (1 = no merging) ...
        policy_batch_max_rows: usize = 1024,
        /// ... waiting this many milliseconds after the first call for more (0: only the calls
        /// already queued, which is what arrived during the previous pass).
        policy_batch_max_wait_ms: f64 = 0.0,
        /// Trainings and evaluations that run at once, each on a thread that lives as long as
        /// the service (libtorch's per-thread state is built once per thread, so memory stays
        /// flat); more wait their turn. Each uses libtorch's intra-op threads.
        torch_threads: usize = 4,
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("{0}: {1}")]
    Dir(PathBuf, std::io::Error),
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("security: {0}")]
    Security(#[from] rci_service::SecurityError),
    #[error("metrics: {0}")]
    Metrics(#[from] rci_service::metrics::MetricError),
    #[error("policy service: {0}")]
    Policy(#[from] rci_policy_server::ServeError),
    #[error("starting the libtorch threads: {0}")]
    TorchThreads(std::io::Error),
}

/// `InvalidArgument` -> `invalid_argument`: gRPC code names as Prometheus label values.
fn snake(camel: &str) -> String {
    let mut out = String::new();
    for (i, c) in camel.chars().enumerate() {
        if c.is_ascii_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_lowercase());
    }
    out
}

/// Trainings and evaluations by outcome, and how many run now.
#[derive(Debug, Clone)]
struct LearnerMetrics {
    trainings: prometheus::IntCounterVec,
    evaluations: prometheus::IntCounterVec,
    active: prometheus::IntGaugeVec,
}

impl LearnerMetrics {
    fn register(m: &rci_service::Metrics) -> Result<Self, rci_service::metrics::MetricError> {
        Ok(Self {
            trainings: m.counters(
                "learner_trainings_total",
                "Train requests answered, by gRPC outcome (ok; unavailable = stopped and checkpointed; aborted = a duplicate running)",
                &["outcome"],
            )?,
            evaluations: m.counters(
                "learner_evaluations_total",
                "Evaluate requests answered, by gRPC outcome",
                &["outcome"],
            )?,
            active: m.gauges("learner_active", "Requests running now, by kind", &["kind"])?,
        })
        .inspect(|lm| {
            // the series a dashboard expects exist from the start, at 0
            for kind in ["train", "evaluate"] {
                lm.active.with_label_values(&[kind]);
            }
            lm.trainings.with_label_values(&["ok"]);
            lm.evaluations.with_label_values(&["ok"]);
        })
    }

    /// Count `result` under its outcome, and `kind` as active while `f` runs.
    async fn observe<T>(
        &self,
        kind: &str,
        f: impl std::future::Future<Output = Result<T, Status>>,
    ) -> Result<T, Status> {
        let active = self.active.with_label_values(&[kind]);
        active.inc();
        let out = f.await;
        active.dec();
        let outcome = match &out {
            Ok(_) => "ok".to_string(),
            Err(s) => snake(&format!("{:?}", s.code())),
        };
        let family = if kind == "train" {
            &self.trainings
        } else {
            &self.evaluations
        };
        family.with_label_values(&[&outcome]).inc();
        out
    }
}

#[derive(Debug)]
struct Service {
    cfg: Arc<LearnerConfig>,
    /// Set by the shutdown signal: running trainings checkpoint and answer UNAVAILABLE.
    stopping: Arc<AtomicBool>,
    metrics: LearnerMetrics,
    /// Where trainings and evaluations run ([`LearnerConfig::torch_threads`]).
    torch: rci_service::TorchWorkers,
}

impl From<LearnError> for Status {
    fn from(e: LearnError) -> Self {
        match e {
            LearnError::Invalid(_) => Status::invalid_argument(e.to_string()),
            LearnError::NotFound(_) => Status::not_found(e.to_string()),
            LearnError::Internal(_) => Status::internal(e.to_string()),
            LearnError::Stopped(_) => Status::unavailable(e.to_string()),
            LearnError::Busy(_) => Status::aborted(e.to_string()),
        }
    }
}

/// File work (no libtorch) off the async threads.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, LearnError> + Send + 'static,
) -> Result<T, Status> {
    let span = tracing::Span::current();
    tokio::task::spawn_blocking(move || span.in_scope(f))
        .await
        .map_err(|e| Status::internal(e.to_string()))?
        .map_err(Status::from)
}

/// A number for a temp file's name, unlike the last (time and a counter; not for secrets).
fn rand_u64() -> u64 {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    t ^ N.fetch_add(1, Ordering::Relaxed).rotate_left(32)
}

impl Service {
    /// libtorch work (trainings, evaluations) on the service's long-lived threads.
    async fn torch<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> Result<T, LearnError> + Send + 'static,
    ) -> Result<T, Status> {
        self.torch.run(f).await?.map_err(Status::from)
    }
}

type CkptStream = Pin<Box<dyn Stream<Item = Result<v1::CheckpointChunk, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for Service {
    async fn train(
        &self,
        request: Request<v1::TrainRequest>,
    ) -> Result<Response<v1::TrainResponse>, Status> {
        let r = request.into_inner();
        let (cfg, stopping) = (self.cfg.clone(), self.stopping.clone());
        // counted whatever the outcome, refusals of bad requests included
        let work = async move {
            let spec = r
                .spec
                .ok_or_else(|| Status::from(rci_proto::FieldError::new("spec", "is required")))?;
            let span = tracing::info_span!(
                "train",
                dataset = %r.dataset_path,
                seed = spec.seed,
                budget_percentile = spec.budget_percentile
            );
            let stop = move || stopping.load(Ordering::SeqCst);
            self.torch(move || run::train(&cfg, &r.dataset_path, &spec, &stop))
                .instrument(span)
                .await
        };
        let out = self.metrics.observe("train", work).await?;
        Ok(Response::new(out))
    }

    async fn train_many(
        &self,
        request: Request<v1::TrainManyRequest>,
    ) -> Result<Response<v1::TrainManyResponse>, Status> {
        let r = request.into_inner();
        let (cfg, stopping) = (self.cfg.clone(), self.stopping.clone());
        let span =
            tracing::info_span!("train_many", dataset = %r.dataset_path, runs = r.specs.len());
        let stop = move || stopping.load(Ordering::SeqCst);
        let work = self
            .torch(move || run::train_many(&cfg, &r.dataset_path, &r.specs, &stop))
            .instrument(span);
        let runs = self.metrics.observe("train", work).await?;
        Ok(Response::new(v1::TrainManyResponse { runs }))
    }

    async fn evaluate(
        &self,
        request: Request<v1::EvaluateRequest>,
    ) -> Result<Response<v1::EvalResult>, Status> {
        let r = request.into_inner();
        let span = tracing::info_span!("evaluate", run_id = %r.run_id, seed = r.seed);
        let cfg = self.cfg.clone();
        let work = self
            .torch(move || run::evaluate_run(&cfg, &r.run_id, r.episodes, r.seed))
            .instrument(span);
        let out = self.metrics.observe("evaluate", work).await?;
        Ok(Response::new(out))
    }

    type GetCheckpointStream = CkptStream;

    async fn get_checkpoint(
        &self,
        request: Request<v1::GetCheckpointRequest>,
    ) -> Result<Response<Self::GetCheckpointStream>, Status> {
        let id = request.into_inner().run_id;
        let cfg = self.cfg.clone();
        let chunks = blocking(move || run::checkpoint_chunks(&cfg, &id)).await?;
        Ok(Response::new(
            Box::pin(tokio_stream::iter(chunks.into_iter().map(Ok))) as CkptStream,
        ))
    }

    async fn put_dataset(
        &self,
        request: Request<tonic::Streaming<v1::DatasetChunk>>,
    ) -> Result<Response<v1::PutDatasetResponse>, Status> {
        use tokio::io::AsyncWriteExt;
        let mut chunks = request.into_inner();
        let cfg = self.cfg.clone();
        let dir = blocking({
            let cfg = cfg.clone();
            move || run::uploads_dir(&cfg)
        })
        .await?;
        // a name of its own per upload, so concurrent uploads of one file do not collide
        let tmp = dir.join(format!(
            ".incoming-{}-{:016x}",
            std::process::id(),
            rand_u64()
        ));
        let mut file = tokio::fs::File::create(&tmp)
            .await
            .map_err(|e| Status::internal(format!("{}: {e}", tmp.display())))?;
        let mut hash = xxhash_rust::xxh3::Xxh3::new();
        let mut bytes = 0u64;
        let received = async {
            while let Some(chunk) = chunks.message().await? {
                bytes += chunk.data.len() as u64;
                if bytes > run::MAX_DATASET_BYTES {
                    return Err(Status::from(rci_proto::FieldError::new(
                        "data",
                        format!("more than {} bytes", run::MAX_DATASET_BYTES),
                    )));
                }
                hash.update(&chunk.data);
                file.write_all(&chunk.data)
                    .await
                    .map_err(|e| Status::internal(e.to_string()))?;
            }
            file.flush()
                .await
                .map_err(|e| Status::internal(e.to_string()))
        }
        .await;
        drop(file);
        if let Err(e) = received {
            let _ = tokio::fs::remove_file(&tmp).await;
            return Err(e);
        }
        let digest = hash.digest();
        let path = blocking(move || run::keep_dataset(&cfg, &tmp, digest)).await?;
        tracing::info!(path = %path.display(), bytes, "dataset received");
        Ok(Response::new(v1::PutDatasetResponse {
            dataset_path: path.display().to_string(),
            bytes,
        }))
    }
}

/// Serve on `listener` until `shutdown`. A training in flight then checkpoints within
/// `checkpoint_every` updates and answers UNAVAILABLE (the same request resumes it); other
/// requests get `grace_s` to finish.
pub async fn serve(
    listener: TcpListener,
    cfg: LearnerConfig,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    // TLS files and tokens are checked before anything else happens
    let mut server = cfg.security().server()?;
    std::fs::create_dir_all(cfg.data_dir.join("runs"))
        .map_err(|e| ServeError::Dir(cfg.data_dir.clone(), e))?;
    let grace = Duration::from_secs_f64(cfg.grace_s.max(0.0));
    let (reporter, health, reflection) = rci_service::health_and_reflection();
    reporter.set_serving::<LearnerServer<Service>>().await;
    tracing::info!(
        addr = ?listener.local_addr().ok(),
        data_dir = %cfg.data_dir.display(),
        device = ?rci_nn::default_device(),
        "learner serving"
    );
    let stopping = Arc::new(AtomicBool::new(false));
    let flag = stopping.clone();
    let shutdown = async move {
        shutdown.await;
        tracing::info!("shutdown signal: running trainings checkpoint and stop");
        flag.store(true, Ordering::SeqCst);
    };
    let metrics = rci_service::Metrics::new("learner");
    let learner_metrics = LearnerMetrics::register(&metrics)?;
    let _metrics_endpoint =
        rci_service::metrics::maybe_serve(cfg.metrics_listen.as_deref(), &metrics).await?;
    // Finished runs only: run.json is written last, after the final checkpoint.
    let policy = rci_policy_server::service(
        rci_policy_server::PolicyStore::runs(
            cfg.data_dir.join("runs"),
            Some(rci_pipeline::RUN_FILE),
        ),
        rci_policy_server::BatchOptions {
            max_rows: cfg.policy_batch_max_rows.max(1),
            max_wait: Duration::from_secs_f64(cfg.policy_batch_max_wait_ms.max(0.0) / 1e3),
        },
        &metrics,
    )?;
    reporter
        .set_serving::<rci_proto::v1::policy_server::PolicyServer<rci_policy_server::PolicyService>>()
        .await;
    let torch = rci_service::TorchWorkers::start("rci-torch", cfg.torch_threads)
        .map_err(ServeError::TorchThreads)?;
    let svc = LearnerServer::new(Service {
        cfg: Arc::new(cfg),
        stopping,
        metrics: learner_metrics,
        torch,
    })
    .max_decoding_message_size(MAX_MESSAGE_BYTES)
    .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let router = server
        .add_service(health)
        .add_service(reflection)
        .add_service(svc)
        .add_service(policy);
    rci_service::serve_with_grace(listener, grace, shutdown, router).await?;
    Ok(())
}
