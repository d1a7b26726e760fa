//! `rci-redistributor`: parses config, sets up logs, serves. The work is in the library.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use rci_redistributor::RedistributorConfig;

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
    /// TOML file with `spool_dir`, `grace_s` (flags and environment win over it).
    #[arg(long, env = "RCI_CONFIG")]
    config: Option<PathBuf>,
    /// Where uploaded shards are kept.
    #[arg(long, env = "RCI_SPOOL_DIR")]
    spool_dir: Option<PathBuf>,
    /// Seconds in-flight requests may run on after SIGTERM/SIGINT.
    #[arg(long, env = "RCI_GRACE_S")]
    grace_s: Option<f64>,
    /// Log filter (EnvFilter syntax); logs are JSON lines on stdout.
    #[arg(long, env = "RCI_LOG", default_value = "info")]
    log: String,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    rci_service::init_tracing(&a.log)?;
    let mut cfg: RedistributorConfig = rci_service::load_toml(a.config.as_deref())?;
    if let Some(d) = a.spool_dir {
        cfg.spool_dir = d;
    }
    if let Some(g) = a.grace_s {
        cfg.grace_s = g;
    }
    let listener = tokio::net::TcpListener::bind(&a.listen)
        .await
        .with_context(|| format!("binding {}", a.listen))?;
    rci_redistributor::serve(listener, cfg, rci_service::shutdown_signal()).await?;
    Ok(())
}
