//! `rci-actor`: parses config, sets up logs, serves. The work is in the library.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use rci_actor::ActorConfig;
use rci_service::BulkPath;

#[derive(Debug, Parser)]
#[command(name = "rci-actor", version, about = "RCI rollout actor")]
struct Args {
    /// Address to listen on (the Actor service: RunRollouts, health, reflection).
    #[arg(long, env = "RCI_LISTEN", default_value = "127.0.0.1:50052")]
    listen: String,
    /// TOML file with any of the fields below (flags and environment win over it).
    #[arg(long, env = "RCI_CONFIG")]
    config: Option<PathBuf>,
    /// Coordinator address.
    #[arg(long, env = "RCI_COORDINATOR")]
    coordinator: Option<String>,
    /// Redistributor address.
    #[arg(long, env = "RCI_REDISTRIBUTOR")]
    redistributor: Option<String>,
    /// Name in logs.
    #[arg(long, env = "RCI_ACTOR_NAME")]
    name: Option<String>,
    /// How batches reach the redistributor.
    #[arg(long, env = "RCI_BULK_PATH", value_enum)]
    bulk_path: Option<BulkPath>,
    /// First segment of the iceoryx2 service names (same on actors and redistributor).
    #[arg(long, env = "RCI_SHM_PREFIX")]
    shm_prefix: Option<String>,
    /// Rollout threads (0 = every core).
    #[arg(long, env = "RCI_THREADS")]
    threads: Option<usize>,
    /// Seconds a shard in flight may take to finish after SIGTERM/SIGINT.
    #[arg(long, env = "RCI_GRACE_S")]
    grace_s: Option<f64>,
    /// Log filter (EnvFilter syntax); logs are JSON lines on stdout.
    #[arg(long, env = "RCI_LOG", default_value = "info")]
    log: String,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let _telemetry = rci_service::init_tracing(&a.log)?;
    let mut cfg: ActorConfig = rci_service::load_toml(a.config.as_deref())?;
    if let Some(v) = a.coordinator {
        cfg.coordinator = v;
    }
    if let Some(v) = a.redistributor {
        cfg.redistributor = v;
    }
    if let Some(v) = a.name {
        cfg.name = v;
    }
    if let Some(v) = a.bulk_path {
        cfg.bulk_path = v;
    }
    if let Some(v) = a.shm_prefix {
        cfg.shm_prefix = v;
    }
    if let Some(v) = a.threads {
        cfg.threads = v;
    }
    if let Some(v) = a.grace_s {
        cfg.grace_s = v;
    }
    let listener = tokio::net::TcpListener::bind(&a.listen)
        .await
        .with_context(|| format!("binding {}", a.listen))?;
    rci_actor::serve(listener, cfg, rci_service::shutdown_signal()).await?;
    Ok(())
}
