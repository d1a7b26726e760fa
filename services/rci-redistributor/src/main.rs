//! `rci-redistributor`: parses config, sets up logs, serves. The work is in the library.

use anyhow::Context;
use clap::Parser;
use rci_redistributor::{RedistributorConfig, RedistributorFlags};
use rci_service::ServiceArgs;

#[derive(Debug, Parser)]
#[command(
    name = "rci-redistributor",
    version,
    after_help = rci_service::LAYERS_HELP,
    about = "RCI redistribution service (dense costs)"
)]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
    #[command(flatten)]
    flags: RedistributorFlags,
}

const DEFAULT_LISTEN: &str = "127.0.0.1:50053";

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let _telemetry = rci_service::init_tracing(&a.service.log)?;
    let cfg: RedistributorConfig = a.service.load(&a.flags)?;
    let listen = a.service.listen_or(DEFAULT_LISTEN);
    let listener = tokio::net::TcpListener::bind(listen)
        .await
        .with_context(|| format!("binding {listen}"))?;
    rci_redistributor::serve(listener, cfg, rci_service::shutdown_signal()).await?;
    Ok(())
}
