//! `rci-redistributor`: parses config, sets up logs, serves. The work is in the library.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use rci_redistributor::RedistributorConfig;
use rci_service::BulkPath;

#[derive(Debug, Parser)]
#[command(
    name = "rci-redistributor",
    version,
    about = "RCI redistribution service (dense costs)"
)]
struct Args {
    /// Address to listen on.
    #[arg(long, env = "RCI_LISTEN", default_value = "127.0.0.1:50053")]
    listen: String,
    /// TOML file with any field of `RedistributorConfig` (flags and environment win over
    /// it).
    #[arg(long, env = "RCI_CONFIG")]
    config: Option<PathBuf>,
    /// Where uploaded shards are kept.
    #[arg(long, env = "RCI_SPOOL_DIR")]
    spool_dir: Option<PathBuf>,
    /// Seconds in-flight requests may run on after SIGTERM/SIGINT.
    #[arg(long, env = "RCI_GRACE_S")]
    grace_s: Option<f64>,
    /// `shm`: also receive shards from actors on this host through iceoryx2.
    #[arg(long, env = "RCI_BULK_PATH", value_enum)]
    bulk_path: Option<BulkPath>,
    /// First segment of the iceoryx2 service names (same on actors and redistributor).
    #[arg(long, env = "RCI_SHM_PREFIX")]
    shm_prefix: Option<String>,
    /// Inference batches across requests flush at this many trajectories (1 = off) ...
    #[arg(long, env = "RCI_BATCH_MAX_TRAJECTORIES")]
    batch_max_trajectories: Option<usize>,
    /// ... or this many milliseconds after their first request.
    #[arg(long, env = "RCI_BATCH_MAX_WAIT_MS")]
    batch_max_wait_ms: Option<f64>,
    /// Log filter (EnvFilter syntax); logs are JSON lines on stdout.
    #[arg(long, env = "RCI_LOG", default_value = "info")]
    log: String,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let _telemetry = rci_service::init_tracing(&a.log)?;
    let mut cfg: RedistributorConfig = rci_service::load_toml(a.config.as_deref())?;
    if let Some(d) = a.spool_dir {
        cfg.spool_dir = d;
    }
    if let Some(g) = a.grace_s {
        cfg.grace_s = g;
    }
    if let Some(v) = a.bulk_path {
        cfg.bulk_path = v;
    }
    if let Some(v) = a.shm_prefix {
        cfg.shm_prefix = v;
    }
    if let Some(v) = a.batch_max_trajectories {
        cfg.batch_max_trajectories = v;
    }
    if let Some(v) = a.batch_max_wait_ms {
        cfg.batch_max_wait_ms = v;
    }
    let listener = tokio::net::TcpListener::bind(&a.listen)
        .await
        .with_context(|| format!("binding {}", a.listen))?;
    rci_redistributor::serve(listener, cfg, rci_service::shutdown_signal()).await?;
    Ok(())
}
