//! `rci-learner`: parses config, sets up logs, serves. The work is in the library.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use rci_learner::LearnerConfig;

#[derive(Debug, Parser)]
#[command(
    name = "rci-learner",
    version,
    about = "RCI learner (BCQ-Lagrangian, evaluation)"
)]
struct Args {
    /// Address to listen on.
    #[arg(long, env = "RCI_LISTEN", default_value = "127.0.0.1:50054")]
    listen: String,
    /// TOML file with `data_dir`, `dataset_root`, `grace_s` (flags and environment win).
    #[arg(long, env = "RCI_CONFIG")]
    config: Option<PathBuf>,
    /// Runs and checkpoints.
    #[arg(long, env = "RCI_DATA_DIR")]
    data_dir: Option<PathBuf>,
    /// Datasets may be read only from under this folder.
    #[arg(long, env = "RCI_DATASET_ROOT")]
    dataset_root: Option<PathBuf>,
    /// Seconds in-flight training may run on after SIGTERM/SIGINT.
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
    let mut cfg: LearnerConfig = rci_service::load_toml(a.config.as_deref())?;
    if let Some(v) = a.data_dir {
        cfg.data_dir = v;
    }
    if let Some(v) = a.dataset_root {
        cfg.dataset_root = v;
    }
    if let Some(v) = a.grace_s {
        cfg.grace_s = v;
    }
    let listener = tokio::net::TcpListener::bind(&a.listen)
        .await
        .with_context(|| format!("binding {}", a.listen))?;
    rci_learner::serve(listener, cfg, rci_service::shutdown_signal()).await?;
    Ok(())
}
