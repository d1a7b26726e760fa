//! `rci health --addr URL`: the standard grpc.health.v1 check against any RCI service; exits
//! 0 when it answers SERVING (what the compose health checks run).

use std::time::Duration;

use anyhow::Context;
use clap::Args;
use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus, health_client};

#[derive(Debug, Args)]
pub struct HealthArgs {
    /// The service's address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub addr: String,
    /// The service name to ask about ("" = the server as a whole).
    #[arg(long, default_value = "")]
    pub service: String,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 3.0)]
    pub timeout_s: f64,
}

pub fn run(a: HealthArgs) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?
        .block_on(async {
            let t = Duration::from_secs_f64(a.timeout_s);
            let channel = tonic::transport::Endpoint::from_shared(a.addr.clone())
                .with_context(|| format!("bad address `{}`", a.addr))?
                .connect_timeout(t)
                .timeout(t)
                .connect()
                .await
                .with_context(|| format!("connecting to {}", a.addr))?;
            let resp = health_client::HealthClient::new(channel)
                .check(HealthCheckRequest {
                    service: a.service.clone(),
                })
                .await
                .with_context(|| format!("health check of {}", a.addr))?
                .into_inner();
            let status = ServingStatus::try_from(resp.status).unwrap_or(ServingStatus::Unknown);
            println!("{}: {}", a.addr, status.as_str_name());
            anyhow::ensure!(
                status == ServingStatus::Serving,
                "{} is not serving",
                a.addr
            );
            Ok(())
        })
}
