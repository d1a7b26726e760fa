//! `rci-probe [ADDR] [SERVICE]`: one grpc.health.v1 `Check` against a service (default
//! `http://127.0.0.1:50051`, the whole server); exit 0 when it answers SERVING, 1 otherwise,
//! with the reason on stderr. What the compose health checks run: unlike `rci health` it
//! links neither libtorch nor the algorithms, so a probe every few seconds costs little.
//!
//! With `RCI_TLS_CA` set (as in a service's container that serves TLS), it connects with TLS
//! and verifies the server against that CA bundle. Health needs no token.
//!
//! `rci-probe --hold` does nothing until SIGTERM or SIGINT: the compose cluster's namespace
//! owner (Kubernetes' pause container), which holds the IPC and PID namespaces the services
//! share, so that no service's crash takes the namespaces, and the others, with it.

use std::process::ExitCode;
use std::time::Duration;

use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus, health_client};

/// Connect and answer within this, or the probe fails (compose's own timeout is 3 s).
const TIMEOUT: Duration = Duration::from_secs(2);

/// The endpoint for `addr`: with TLS, verified against the PEM CA bundle at `RCI_TLS_CA`
/// (the variable the services read their `tls_ca` from), when that is set.
fn endpoint(addr: &str) -> Result<tonic::transport::Endpoint, String> {
    use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};
    let Ok(ca) = std::env::var("RCI_TLS_CA") else {
        return Endpoint::from_shared(addr.to_string())
            .map_err(|e| format!("bad address `{addr}`: {e}"));
    };
    let pem = std::fs::read(&ca).map_err(|e| format!("RCI_TLS_CA {ca}: {e}"))?;
    let https = addr.replacen("http://", "https://", 1);
    Endpoint::from_shared(https)
        .map_err(|e| format!("bad address `{addr}`: {e}"))?
        .tls_config(ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem)))
        .map_err(|e| format!("RCI_TLS_CA {ca}: {e}"))
}

async fn check(addr: &str, service: &str) -> Result<(), String> {
    let channel = endpoint(addr)?
        .connect_timeout(TIMEOUT)
        .timeout(TIMEOUT)
        .connect()
        .await
        .map_err(|e| format!("connecting to {addr}: {e}"))?;
    let resp = health_client::HealthClient::new(channel)
        .check(HealthCheckRequest {
            service: service.to_string(),
        })
        .await
        .map_err(|e| format!("health check of {addr}: {}", e.message()))?
        .into_inner();
    match ServingStatus::try_from(resp.status).unwrap_or(ServingStatus::Unknown) {
        ServingStatus::Serving => Ok(()),
        other => Err(format!("{addr} is {}", other.as_str_name())),
    }
}

/// Wait for SIGTERM or SIGINT.
async fn hold() -> Result<(), String> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate()).map_err(|e| e.to_string())?;
    tokio::select! {
        _ = term.recv() => {}
        r = tokio::signal::ctrl_c() => r.map_err(|e| e.to_string())?,
    }
    Ok(())
}

fn main() -> ExitCode {
    let mut args = std::env::args().skip(1);
    let addr = args
        .next()
        .unwrap_or_else(|| "http://127.0.0.1:50051".into());
    let hold_only = addr == "--hold";
    let service = args.next().unwrap_or_default();
    let rt = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("rci-probe: {e}");
            return ExitCode::FAILURE;
        }
    };
    let work = async {
        if hold_only {
            hold().await
        } else {
            check(&addr, &service).await
        }
    };
    match rt.block_on(work) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rci-probe: {e}");
            ExitCode::FAILURE
        }
    }
}
