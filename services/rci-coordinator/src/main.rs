//! `rci-coordinator`: parses config, sets up logs, serves. The work is in the library.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use rci_coordinator::CoordinatorConfig;

#[derive(Debug, Parser)]
#[command(
    name = "rci-coordinator",
    version,
    about = "RCI coordinator (labeling jobs)"
)]
struct Args {
    /// Address to listen on.
    #[arg(long, env = "RCI_LISTEN", default_value = "127.0.0.1:50051")]
    listen: String,
    /// TOML file with any field of the config (flags and environment win over it).
    #[arg(long, env = "RCI_CONFIG")]
    config: Option<PathBuf>,
    /// Job store and outputs.
    #[arg(long, env = "RCI_DATA_DIR")]
    data_dir: Option<PathBuf>,
    /// Redistributor address.
    #[arg(long, env = "RCI_REDISTRIBUTOR")]
    redistributor: Option<String>,
    /// Learner address (jobs with a training spec need one).
    #[arg(long, env = "RCI_LEARNER")]
    learner: Option<String>,
    /// Seconds a shard lease lasts without a heartbeat.
    #[arg(long, env = "RCI_LEASE_TTL_S")]
    lease_ttl_s: Option<f64>,
    /// Seconds between actor heartbeats.
    #[arg(long, env = "RCI_HEARTBEAT_S")]
    heartbeat_s: Option<f64>,
    /// Default episodes per shard.
    #[arg(long, env = "RCI_SHARD_EPISODES")]
    shard_episodes: Option<u64>,
    /// Seconds in-flight work may run on after SIGTERM/SIGINT.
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
    let mut cfg: CoordinatorConfig = rci_service::load_toml(a.config.as_deref())?;
    if let Some(v) = a.data_dir {
        cfg.data_dir = v;
    }
    if let Some(v) = a.redistributor {
        cfg.redistributor = v;
    }
    if let Some(v) = a.learner {
        cfg.learner = Some(v);
    }
    if let Some(v) = a.lease_ttl_s {
        cfg.lease_ttl_s = v;
    }
    if let Some(v) = a.heartbeat_s {
        cfg.heartbeat_s = v;
    }
    if let Some(v) = a.shard_episodes {
        cfg.shard_episodes = v;
    }
    if let Some(v) = a.grace_s {
        cfg.grace_s = v;
    }
    let listener = tokio::net::TcpListener::bind(&a.listen)
        .await
        .with_context(|| format!("binding {}", a.listen))?;
    rci_coordinator::serve(listener, cfg, rci_service::shutdown_signal()).await?;
    Ok(())
}
