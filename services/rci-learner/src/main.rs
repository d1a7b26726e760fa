//! `rci-learner`: parses config, sets up logs, serves. The work is in the library.

use anyhow::Context;
use clap::Parser;
use rci_learner::{LearnerConfig, LearnerFlags};
use rci_service::ServiceArgs;

#[derive(Debug, Parser)]
#[command(
    name = "rci-learner",
    version,
    after_help = rci_service::LAYERS_HELP,
    about = "RCI learner (BCQ-Lagrangian, evaluation)"
)]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
    #[command(flatten)]
    flags: LearnerFlags,
}

const DEFAULT_LISTEN: &str = "127.0.0.1:50054";

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let _telemetry = rci_service::init_tracing(&a.service.log)?;
    let cfg: LearnerConfig = a.service.load(&a.flags)?;
    let listen = a.service.listen_or(DEFAULT_LISTEN);
    let listener = tokio::net::TcpListener::bind(listen)
        .await
        .with_context(|| format!("binding {listen}"))?;
    rci_learner::serve(listener, cfg, rci_service::shutdown_signal()).await?;
    Ok(())
}
