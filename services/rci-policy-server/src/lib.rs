//! Trained BCQ-L policies over gRPC (`rci.v1.Policy`): `Act(observations) -> actions` and
//! `Describe`. The learner mounts [`service`] on its own server for every finished run under
//! its data dir; `rci policy serve` runs [`serve`] on folders from disk.
//!
//! Policies are found by [`PolicyStore`] (a folder of run folders, each a `rci_bcql`
//! checkpoint) and loaded once, on first use, into the one inference thread of [`batcher`],
//! which merges concurrent calls into one forward pass. No algorithm lives here: the actions
//! are `rci_bcql::BcqlAgent::act_with`'s.

pub mod batcher;
mod grpc;

use std::path::{Path, PathBuf};
use std::time::Duration;

pub use batcher::{ActError, Flush, PolicyBatcher};
pub use grpc::PolicyService;
use rci_proto::MAX_MESSAGE_BYTES;
use rci_proto::v1::policy_server::PolicyServer;

/// Most rows one `Act` call may carry (and so the widest forward pass one call causes).
pub const MAX_ROWS: u32 = 4096;

/// Where the policies live. A policy is the folder `root/<run_id>` holding a `rci_bcql`
/// checkpoint (`model.safetensors`, `state.json`); its optional `run.json` (the learner's
/// record) gives the environment config `Describe` reports.
#[derive(Debug, Clone)]
pub struct PolicyStore {
    pub root: PathBuf,
    /// A file a folder must hold before it is served: the learner writes `run.json` last, so
    /// a run still training (or mid-save) is never loaded.
    pub marker: Option<String>,
    /// The run an empty `run_id` means (a server started on one checkpoint).
    pub default_run: Option<String>,
}

impl PolicyStore {
    /// Every run folder under `root`, once finished (`marker`).
    pub fn runs(root: impl Into<PathBuf>, marker: Option<&str>) -> Self {
        Self {
            root: root.into(),
            marker: marker.map(str::to_string),
            default_run: None,
        }
    }

    /// The one checkpoint folder `dir`, also answering an empty `run_id`.
    pub fn single(dir: &Path) -> Result<Self, ServeError> {
        let bad = |why: &str| ServeError::Store(dir.to_path_buf(), why.to_string());
        if !dir.join(rci_bcql::checkpoint::STATE_FILE).is_file() {
            return Err(bad("holds no BCQ-L checkpoint (state.json)"));
        }
        let name = dir
            .file_name()
            .and_then(|n| n.to_str())
            .filter(|n| rci_service::is_file_safe_id(n, 64))
            .ok_or_else(|| bad("the folder's name must be 1..=64 characters of [A-Za-z0-9_-]"))?;
        let root = dir.parent().ok_or_else(|| bad("has no parent folder"))?;
        Ok(Self {
            root: if root.as_os_str().is_empty() {
                PathBuf::from(".")
            } else {
                root.to_path_buf()
            },
            marker: None,
            default_run: Some(name.to_string()),
        })
    }
}

/// How concurrent `Act` calls are merged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchOptions {
    /// Flush once the merged calls hold this many rows (1 = no merging).
    pub max_rows: usize,
    /// ... or this long after the first call of the batch arrived.
    pub max_wait: Duration,
}

impl Default for BatchOptions {
    /// 1,024 rows, no waiting: a flush takes the first call and whatever queued behind it,
    /// so a lone caller pays no added latency, and calls that arrive while a forward pass
    /// runs form the next one (a wait of 1 ms made a lone batch-1 caller 3.4-3.9x slower and
    /// made no difference beyond noise at 64 callers; `rci bench --policy-only`).
    fn default() -> Self {
        Self {
            max_rows: 1024,
            max_wait: Duration::ZERO,
        }
    }
}

/// The file naming a run's environment: the learner's record (and `rci learn --save`'s).
pub const RUN_FILE: &str = "run.json";

/// The environment config the run folder `dir` records (its `run.json` `env`), as JSON;
/// empty when it records none.
pub fn recorded_env(dir: &Path) -> String {
    std::fs::read_to_string(dir.join(RUN_FILE))
        .ok()
        .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
        .and_then(|v| v.get("env").map(|e| e.to_string()))
        .unwrap_or_default()
}

/// The checkpoint in `dir` as one safetensors policy file at `out` that plain PyTorch loads
/// (layout in `rci_bcql::export`; `examples/python/rci_policy.py` is the module). The
/// metadata adds `run_id` (the folder's name), `updates` and, when recorded, `env`.
pub fn export(dir: &Path, out: &Path) -> Result<(), ServeError> {
    let bad = |e: &dyn std::fmt::Display| ServeError::Store(dir.to_path_buf(), e.to_string());
    // on the CPU whatever the machine has: the file is the same either way
    let learner = rci_bcql::Bcql::load(dir, tch::Device::Cpu).map_err(|e| bad(&e))?;
    let mut extra = vec![
        (
            "run_id",
            dir.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        ),
        ("updates", learner.updates_done.to_string()),
    ];
    let env = recorded_env(dir);
    if !env.is_empty() {
        extra.push(("env", env));
    }
    learner
        .agent()
        .export_safetensors(out, &extra)
        .map_err(|e| ServeError::Store(out.to_path_buf(), e.to_string()))
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("policy store {0}: {1}")]
    Store(PathBuf, String),
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("metrics: {0}")]
    Metrics(#[from] rci_service::metrics::MetricError),
}

/// The `rci.v1.Policy` service on `store`, its flushes observed in `metrics`
/// (`rci_policy_flush_rows`, `rci_policy_flush_requests`, `rci_policy_flush_seconds`).
pub fn service(
    store: PolicyStore,
    batch: BatchOptions,
    metrics: &rci_service::Metrics,
) -> Result<PolicyServer<PolicyService>, ServeError> {
    let rows = metrics.histogram(
        "policy_flush_rows",
        "States per flushed Act forward pass",
        vec![1.0, 4.0, 16.0, 64.0, 256.0, 1024.0, 4096.0],
    )?;
    let requests = metrics.histogram(
        "policy_flush_requests",
        "Act calls merged into one forward pass",
        vec![1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 256.0],
    )?;
    let seconds = metrics.histogram(
        "policy_flush_seconds",
        "Time of one flushed Act forward pass",
        prometheus::exponential_buckets(0.0001, 4.0, 8).expect("valid buckets"),
    )?;
    let batcher = PolicyBatcher::start(store, batch, move |f| {
        rows.observe(f.rows as f64);
        requests.observe(f.requests as f64);
        seconds.observe(f.seconds);
    });
    Ok(PolicyServer::new(PolicyService { batcher })
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// Serve `store` alone on `listener` (with health and reflection) until `shutdown`.
pub async fn serve(
    listener: tokio::net::TcpListener,
    store: PolicyStore,
    batch: BatchOptions,
    metrics_listen: Option<&str>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    if !store.root.is_dir() {
        return Err(ServeError::Store(
            store.root.clone(),
            "is not a folder".into(),
        ));
    }
    let metrics = rci_service::Metrics::new("policy");
    let _endpoint = rci_service::metrics::maybe_serve(metrics_listen, &metrics).await?;
    let root = store.root.clone();
    let svc = service(store, batch, &metrics)?;
    let (reporter, health, reflection) = rci_service::health_and_reflection();
    reporter.set_serving::<PolicyServer<PolicyService>>().await;
    tracing::info!(addr = ?listener.local_addr().ok(), root = %root.display(), "policy server serving");
    let router = rci_service::server()
        .add_service(health)
        .add_service(reflection)
        .add_service(svc);
    rci_service::serve_with_grace(listener, Duration::from_secs(5), shutdown, router).await?;
    Ok(())
}
