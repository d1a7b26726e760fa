//! `rci-probe [ADDR] [SERVICE]`: one grpc.health.v1 `Check` against a service (default
//! `http://127.0.0.1:50051`, the whole server); exit 0 when it answers SERVING, 1 otherwise,
//! with the reason on stderr. What the compose health checks run: unlike `rci health` it
//! links neither libtorch nor the algorithms, so a probe every few seconds costs little.

use std::process::ExitCode;
use std::time::Duration;

use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus, health_client};

/// Connect and answer within this, or the probe fails (compose's own timeout is 3 s).
const TIMEOUT: Duration = Duration::from_secs(2);

async fn check(addr: &str, service: &str) -> Result<(), String> {
    let channel = tonic::transport::Endpoint::from_shared(addr.to_string())
        .map_err(|e| format!("bad address `{addr}`: {e}"))?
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

fn main() -> ExitCode {
    let mut args = std::env::args().skip(1);
    let addr = args
        .next()
        .unwrap_or_else(|| "http://127.0.0.1:50051".into());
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
    match rt.block_on(check(&addr, &service)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rci-probe: {e}");
            ExitCode::FAILURE
        }
    }
}
