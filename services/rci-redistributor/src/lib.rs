//! The redistribution service. Actors upload each shard's labeled batch
//! (`PutShard`, spooled to disk so a restart loses nothing); the coordinator then asks for a
//! job's dense costs (`Redistribute`), computed over the whole job with
//! [`rci_costs::dense_costs`] and streamed back in episode-id order. Inline batches (a
//! client's own trajectories) take the same path without the spool. No algorithm lives here.
//!
//! Shards arrive over gRPC (chunks after the key) or, with `bulk_path = "shm"`, also through
//! the iceoryx2 channel `<shm_prefix>/0/shards` ([`inbox`]): the actor publishes the encoded
//! batch, then sends a key naming its sequence, and the answer to that key is its credit.

pub mod batcher;
mod config;
mod grpc;
mod inbox;
mod spool;

pub use config::{RedistributorConfig, RedistributorFlags};
use grpc::Service;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use rci_proto::MAX_MESSAGE_BYTES;
use rci_proto::v1::redistributor_server::RedistributorServer;
use rci_service::{BulkPath, Meter};
use tokio::net::TcpListener;

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("creating spool dir {0}: {1}")]
    Spool(PathBuf, std::io::Error),
    #[error("bulk path shm: {0}")]
    Shm(String),
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("security: {0}")]
    Security(#[from] rci_service::SecurityError),
    #[error("metrics: {0}")]
    Metrics(#[from] rci_service::metrics::MetricError),
    #[error("starting the libtorch thread: {0}")]
    TorchThread(std::io::Error),
}

/// Serve on `listener` until `shutdown` completes; then in-flight requests get
/// `cfg.grace` to finish.
pub async fn serve(
    listener: TcpListener,
    cfg: RedistributorConfig,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    // TLS files and tokens are checked before anything else happens
    let mut server = cfg.security().server()?;
    std::fs::create_dir_all(&cfg.spool_dir)
        .map_err(|e| ServeError::Spool(cfg.spool_dir.clone(), e))?;
    // what a crash or a shard landing after its job's release left behind
    let swept =
        spool::sweep(&cfg.spool_dir).map_err(|e| ServeError::Spool(cfg.spool_dir.clone(), e))?;
    tracing::info!(
        orphan_jobs = swept.orphan_jobs,
        partial_files = swept.partial_files,
        expired_tombstones = swept.expired_tombstones,
        bytes = swept.bytes,
        "spool swept"
    );
    let addr: Option<SocketAddr> = listener.local_addr().ok();
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let inbox = match cfg.bulk_path {
        BulkPath::Grpc => None,
        BulkPath::Shm => {
            rci_shm::shm_available().map_err(ServeError::Shm)?;
            let channel = rci_shm::ChannelConfig::shared(rci_service::SHM_SHARDS_STAGE)
                .with_prefix(&cfg.shm_prefix);
            let inbox =
                inbox::spawn(&channel, stop_rx).map_err(|e| ServeError::Shm(e.to_string()))?;
            tracing::info!(service = %channel.data_service(), "shared-memory inbox open");
            Some(inbox)
        }
    };
    let meter = Arc::new(Meter::default());
    let _reporter = meter.spawn_reporter(Duration::from_secs(10));
    let metrics = rci_service::Metrics::new("redistributor");
    metrics.meter(&meter)?;
    let flush_size = metrics.histogram(
        "batcher_flush_trajectories",
        "Trajectories per flushed cross-request inference batch",
        vec![1.0, 4.0, 16.0, 64.0, 256.0, 1024.0, 4096.0, 16384.0],
    )?;
    let flush_requests = metrics.histogram(
        "batcher_flush_requests",
        "Requests merged into one flushed inference batch",
        vec![1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0],
    )?;
    let flush_seconds = metrics.histogram(
        "batcher_flush_seconds",
        "Inference time of one flushed batch",
        prometheus::exponential_buckets(0.001, 4.0, 8).expect("valid buckets"),
    )?;
    rci_service::metrics::watch_dev_shm(&metrics)?;
    let _metrics_endpoint =
        rci_service::metrics::maybe_serve(cfg.metrics_listen.as_deref(), &metrics).await?;
    let (reporter, health, reflection) = rci_service::health_and_reflection();
    let svc = RedistributorServer::new(Service {
        meter,
        spool: cfg.spool_dir.clone(),
        inbox,
        shm_wait: Duration::from_secs_f64(cfg.shm_wait_s.max(0.0)),
        torch: rci_service::TorchWorkers::start("rci-torch", 1).map_err(ServeError::TorchThread)?,
        batcher: batcher::Batcher::start_observed(
            batcher::BatchPolicy {
                max_trajectories: cfg.batch_max_trajectories.max(1),
                max_wait: Duration::from_secs_f64(cfg.batch_max_wait_ms.max(0.0) / 1e3),
            },
            move |f| {
                flush_size.observe(f.trajectories as f64);
                flush_requests.observe(f.requests as f64);
                flush_seconds.observe(f.seconds);
            },
        ),
    })
    .max_decoding_message_size(MAX_MESSAGE_BYTES)
    .max_encoding_message_size(MAX_MESSAGE_BYTES);
    reporter.set_serving::<RedistributorServer<Service>>().await;
    tracing::info!(?addr, spool = %cfg.spool_dir.display(), bulk_path = %cfg.bulk_path, "redistributor serving");
    let router = server
        .add_service(health)
        .add_service(reflection)
        .add_service(svc);
    rci_service::serve_with_grace(
        listener,
        Duration::from_secs_f64(cfg.grace_s),
        shutdown,
        router,
    )
    .await?;
    // The inbox outlives the grace period, so announced batches still in flight land.
    let _ = stop_tx.send(true);
    Ok(())
}
