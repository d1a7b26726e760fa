//! Optional OTLP span export, configured only by the standard `OTEL_*` variables: it is on
//! when `OTEL_EXPORTER_OTLP_ENDPOINT` or `OTEL_EXPORTER_OTLP_TRACES_ENDPOINT` is set (and
//! `OTEL_TRACES_EXPORTER` is not `none`). Spans (one per job, shard, request and stage, with
//! job_id, env, method and seed as attributes) then go to the collector as OTLP/HTTP protobuf
//! from a background batch thread, in addition to the JSON lines on stdout. The exporter reads
//! the endpoint, headers and timeouts from the environment itself; `OTEL_SERVICE_NAME` names
//! the service (default: the binary's name).

use opentelemetry::trace::TracerProvider as _;
use opentelemetry_sdk::Resource;
use opentelemetry_sdk::trace::SdkTracerProvider;

/// Whether the environment asks for OTLP export.
pub fn requested() -> bool {
    let set = |k: &str| std::env::var(k).is_ok_and(|v| !v.trim().is_empty());
    let off = std::env::var("OTEL_TRACES_EXPORTER").is_ok_and(|v| v.trim() == "none");
    !off && (set("OTEL_EXPORTER_OTLP_ENDPOINT") || set("OTEL_EXPORTER_OTLP_TRACES_ENDPOINT"))
}

/// The provider (kept by [`crate::Telemetry`] to flush at exit) and its tracer.
pub(crate) fn provider() -> Result<(SdkTracerProvider, opentelemetry_sdk::trace::Tracer), String> {
    let exporter = opentelemetry_otlp::SpanExporter::builder()
        .with_http()
        .build()
        .map_err(|e| format!("OTLP exporter: {e}"))?;
    let name = std::env::var("OTEL_SERVICE_NAME").unwrap_or_else(|_| {
        std::env::current_exe()
            .ok()
            .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "rci".into())
    });
    let provider = SdkTracerProvider::builder()
        .with_batch_exporter(exporter)
        .with_resource(Resource::builder().with_service_name(name.clone()).build())
        .build();
    let tracer = provider.tracer(name);
    Ok((provider, tracer))
}
