//! What every RCI service binary shares, so each `main.rs` stays a few lines: JSON logs on
//! stdout ([`init_tracing`]), one shutdown future for SIGTERM and SIGINT
//! ([`shutdown_signal`]), one layered configuration loader (defaults, TOML file, `RCI_*`, flags: [`load_layered`]), standard gRPC health
//! and reflection ([`health_and_reflection`]), the job spec's checks that need no learner type ([`spec`]), and the
//! throughput counters every data-moving service logs ([`Meter`]). Every server is built
//! with [`server`] (or [`Security::server`]), so over-size messages answer RESOURCE_EXHAUSTED
//! ([`oversize`]) and configured tokens are checked ([`security`]).

pub mod batch;
pub mod config;
pub mod meter;
pub mod metrics;
pub mod otlp;
pub mod oversize;
pub mod security;
pub mod spec;
pub mod torch_workers;

pub use config::{
    __private, ConfigError, ENV_PREFIX, LAYERS_HELP, ServiceArgs, load_layered, load_toml,
};
pub use meter::Meter;
pub use metrics::Metrics;
pub use oversize::{OversizeLayer, oversize_is_resource_exhausted};
pub use security::{Audience, AuthChannel, Security, SecurityError};
pub use torch_workers::TorchWorkers;

/// The layers every service's server carries: the token check outside, then the
/// over-size remap.
pub type ServerLayers = tower_layer::Stack<
    OversizeLayer,
    tower_layer::Stack<security::AuthLayer, tower_layer::Identity>,
>;

/// The server builder of a service with no TLS and no tokens: tonic's, with
/// [`ServerLayers`]. [`serve_with_grace`] takes only routers built from it or from
/// [`Security::server`], so no service can leave a layer out.
pub fn server() -> tonic::transport::Server<ServerLayers> {
    tonic::transport::Server::builder()
        .layer(security::AuthLayer::default())
        .layer(OversizeLayer)
}

/// How bulk trajectory batches travel between services. Chosen in configuration, never by
/// fallback, and logged at start-up.
///
/// * `Grpc`: client-streamed `TrajectoryChunk`s (works across hosts).
/// * `Shm`: one `rci_wire` encoding in an iceoryx2 shared-memory sample (one host; the
///   containers of the compose cluster share IPC and PID namespaces for it), announced by a
///   small gRPC control message that doubles as the flow-control credit.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum BulkPath {
    #[default]
    Grpc,
    Shm,
}

impl std::fmt::Display for BulkPath {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            BulkPath::Grpc => "grpc",
            BulkPath::Shm => "shm",
        })
    }
}

/// The iceoryx2 stage name of the actor -> redistributor hop. One service-wide channel
/// (job 0 in `rci_shm::ChannelConfig`) carries every job; headers tell the jobs apart.
pub const SHM_SHARDS_STAGE: &str = "shards";

use std::time::{SystemTime, UNIX_EPOCH};

/// JSON log lines on stdout at `filter`, and, when the `OTEL_*` variables ask for it, OTLP
/// span export ([`otlp`]). Keep the returned [`Telemetry`] until the process ends: dropping
/// it flushes the spans not yet exported.
pub fn init_tracing(filter: &str) -> Result<Telemetry, ConfigError> {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let f = tracing_subscriber::EnvFilter::try_new(filter)
        .map_err(|e| ConfigError::LogFilter(filter.to_string(), e.to_string()))?;
    let json = tracing_subscriber::fmt::layer()
        .json()
        .with_current_span(true)
        .with_span_list(false)
        .with_writer(std::io::stdout);
    let (provider, otel) = if otlp::requested() {
        let (provider, tracer) = otlp::provider().map_err(ConfigError::Otlp)?;
        (
            Some(provider),
            Some(tracing_opentelemetry::layer().with_tracer(tracer)),
        )
    } else {
        (None, None)
    };
    tracing_subscriber::registry()
        .with(f)
        .with(json)
        .with(otel)
        .init();
    if provider.is_some() {
        tracing::info!("exporting spans over OTLP (OTEL_* environment)");
    }
    Ok(Telemetry { provider })
}

/// Flushes and stops OTLP export (if any) when dropped.
#[derive(Debug)]
pub struct Telemetry {
    provider: Option<opentelemetry_sdk::trace::SdkTracerProvider>,
}

impl Drop for Telemetry {
    fn drop(&mut self) {
        if let Some(p) = self.provider.take()
            && let Err(e) = p.shutdown()
        {
            eprintln!("OTLP shutdown: {e}");
        }
    }
}

/// Completes on the first SIGTERM or SIGINT (Ctrl-C), logging which.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = signal(SignalKind::terminate()).expect("installing the SIGTERM handler");
        tokio::select! {
            _ = term.recv() => tracing::info!(signal = "SIGTERM", "shutting down"),
            _ = tokio::signal::ctrl_c() => tracing::info!(signal = "SIGINT", "shutting down"),
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
        tracing::info!(signal = "ctrl-c", "shutting down");
    }
}

/// The standard `grpc.health.v1` service (every service reported serving by the caller) and
/// v1 server reflection over `rci.v1`, so grpcurl works against every server.
pub fn health_and_reflection() -> (
    tonic_health::server::HealthReporter,
    tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health>,
    tonic_reflection::server::v1::ServerReflectionServer<
        impl tonic_reflection::server::v1::ServerReflection,
    >,
) {
    let (reporter, health) = tonic_health::server::health_reporter();
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(rci_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .expect("the embedded descriptor sets are valid");
    (reporter, health, reflection)
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// Whether `id` may become a file or directory name: 1..=`max` characters of `[A-Za-z0-9_-]`
/// (no separators, no `..`).
pub fn is_file_safe_id(id: &str, max: usize) -> bool {
    !id.is_empty()
        && id.len() <= max
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// [`is_file_safe_id`] as a validation: INVALID_ARGUMENT naming `field` otherwise.
pub fn file_safe_id(field: &str, id: &str, max: usize) -> Result<(), tonic::Status> {
    if is_file_safe_id(id, max) {
        Ok(())
    } else {
        Err(tonic::Status::from(rci_proto::FieldError::new(
            field,
            format!("must be 1..={max} characters of [A-Za-z0-9_-]"),
        )))
    }
}

pub use rci_proto::endpoint_uri;

/// The connections `listener` accepts, with Nagle's algorithm off. tonic sets `TCP_NODELAY`
/// only on listeners it binds itself; on a stream of accepted sockets it is off, and then a
/// response written as several segments waits for the peer's delayed ACK (40 ms on Linux):
/// a 36 KB `Act` answer took 54 ms instead of 5 (measured, `rci bench --policy-only`).
pub fn incoming(
    listener: tokio::net::TcpListener,
) -> impl tokio_stream::Stream<Item = std::io::Result<tokio::net::TcpStream>> {
    use tokio_stream::StreamExt;
    tokio_stream::wrappers::TcpListenerStream::new(listener).map(|s| {
        if let Ok(s) = &s
            && let Err(e) = s.set_nodelay(true)
        {
            tracing::warn!(error = %e, "setting TCP_NODELAY on an accepted connection");
        }
        s
    })
}

/// Serve `router` on `listener` until `shutdown` completes, then let in-flight requests run
/// on for at most `grace`; logs whether they drained or were cut off.
pub async fn serve_with_grace(
    listener: tokio::net::TcpListener,
    grace: std::time::Duration,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    router: tonic::transport::server::Router<ServerLayers>,
) -> Result<(), tonic::transport::Error> {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let signalled = Arc::new(AtomicBool::new(false));
    let flag = signalled.clone();
    let incoming = incoming(listener);
    let server = router.serve_with_incoming_shutdown(incoming, async move {
        shutdown.await;
        flag.store(true, Ordering::SeqCst);
        let _ = tx.send(());
    });
    tokio::pin!(server);
    let finished = tokio::select! {
        r = &mut server => Some(r),
        _ = rx => None,
    };
    let result = match finished {
        // Ended without a shutdown signal: a transport error.
        Some(r) if !signalled.load(Ordering::SeqCst) => return r,
        Some(r) => r,
        None => match tokio::time::timeout(grace, server).await {
            Ok(r) => r,
            Err(_) => {
                tracing::warn!(
                    outcome = "grace_expired",
                    grace_s = grace.as_secs_f64(),
                    "grace period over; dropping in-flight requests"
                );
                return Ok(());
            }
        },
    };
    tracing::info!(outcome = "drained", "in-flight requests finished; stopped");
    result
}

/// The `type` of the `PreconditionFailure` violation that names a shard the redistributor
/// does not hold; its `subject` is the shard id.
pub const MISSING_SHARD: &str = "MISSING_SHARD";

/// The redistributor's FAILED_PRECONDITION for shards it does not hold. The shard ids travel
/// as google.rpc `PreconditionFailure` details (one `MISSING_SHARD` violation each), which
/// the coordinator reads with [`missing_shards`] to re-issue exactly those; the message
/// (`missing shards: 1,4`) is for people and logs only.
pub fn missing_shards_status(shards: &[u32]) -> tonic::Status {
    use tonic_types::{ErrorDetails, StatusExt};
    let mut details = ErrorDetails::new();
    for s in shards {
        details.add_precondition_failure_violation(
            MISSING_SHARD,
            s.to_string(),
            "not spooled: the actor must put it again",
        );
    }
    let list: Vec<String> = shards.iter().map(u32::to_string).collect();
    tonic::Status::with_error_details(
        tonic::Code::FailedPrecondition,
        format!("missing shards: {}", list.join(",")),
        details,
    )
}

/// The shard ids of a [`missing_shards_status`]; `None` for any other status.
pub fn missing_shards(status: &tonic::Status) -> Option<Vec<u32>> {
    use tonic_types::StatusExt;
    if status.code() != tonic::Code::FailedPrecondition {
        return None;
    }
    let failure = status.get_details_precondition_failure()?;
    let shards: Option<Vec<u32>> = failure
        .violations
        .iter()
        .filter(|v| v.r#type == MISSING_SHARD)
        .map(|v| v.subject.parse().ok())
        .collect();
    shards.filter(|s| !s.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shard ids travel in the status details (the `grpc-status-details-bin` bytes a
    /// client receives); the message text is never parsed.
    #[test]
    fn missing_shards_round_trip_through_status_details() {
        let s = missing_shards_status(&[1, 4]);
        assert_eq!(s.code(), tonic::Code::FailedPrecondition);
        assert_eq!(missing_shards(&s), Some(vec![1, 4]));
        let over_the_wire = tonic::Status::with_details(
            s.code(),
            s.message(),
            bytes::Bytes::copy_from_slice(s.details()),
        );
        assert_eq!(missing_shards(&over_the_wire), Some(vec![1, 4]));
        // the same words without details, or another code, are not a missing-shards status
        let text_only = tonic::Status::failed_precondition("missing shards: 1,4");
        assert_eq!(missing_shards(&text_only), None);
        let other = tonic::Status::internal(s.message());
        assert_eq!(missing_shards(&other), None);
    }
}
