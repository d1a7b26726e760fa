//! `rci`: the user's command line. Parses, sets up logging, dispatches; the work lives in
//! the library crates.

mod cmd;
mod progress;
mod table;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "rci",
    version,
    about = "RCI: safe offline RL from stop feedback"
)]
struct Cli {
    /// Log filter (tracing's EnvFilter syntax), e.g. `info` or `rci_rollout=debug`. Default
    /// `info`; `warn` for `rci bench`, whose in-process services would drown the table.
    #[arg(long, global = true, env = "RCI_LOG")]
    log: Option<String>,
    /// Log as JSON lines (what dashboards ingest) instead of human-readable text.
    #[arg(long, global = true)]
    log_json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The main job on the embedded default: behaviour PPO, a labeled mixed dataset, every cost
    /// method, BCQ-L over seeds, online evaluation and a report, for one task.
    Run(cmd::run::RunArgs),
    /// Generate or inspect labeled datasets.
    #[command(subcommand)]
    Dataset(cmd::dataset::DatasetCmd),
    /// Cost inference on a labeled dataset (the RCI return decomposition).
    #[command(subcommand)]
    Costs(cmd::costs::CostsCmd),
    /// Behaviour policies: train PPO (safety-unaware).
    #[command(subcommand)]
    Policy(cmd::policy::PolicyCmd),
    /// Train BCQ-Lagrangian on a dataset's costs at a percentile budget, then evaluate it online.
    Learn(cmd::learn::LearnArgs),
    /// The paper's budget protocol on an earlier run's cost datasets: every method at every
    /// budget percentile over seeds, one budget selected per method by a stated rule, the
    /// selection re-evaluated on fresh episodes; resumable.
    Sweep(cmd::sweep::SweepArgs),
    /// The paper's whole evaluation protocol: budget sweep and selection per task, dataset
    /// compositions and label noise on Highway, one report with every table and figure;
    /// resumable.
    Protocol(cmd::protocol::ProtocolArgs),
    /// Simulator tools: scenes and replays for parity checks.
    #[command(subcommand)]
    Env(cmd::env::EnvCmd),
    /// Labeling jobs on a running cluster (a gRPC client of rci-coordinator).
    Job(cmd::job::JobArgs),
    /// Print throughput figures (simulators, datasets, this machine's matmul ceiling).
    Bench(cmd::bench::BenchArgs),
    /// What this binary and machine are: commit, build profile, CPU model and ISA level,
    /// libtorch version, threads, device, bf16 units (the record every report carries).
    Doctor,
    /// grpc.health.v1 check of a running service (exit 0 when SERVING).
    Health(cmd::health::HealthArgs),
    /// (internal, for `rci bench`) peak memory of a BCQ-L learner on N transitions.
    #[command(hide = true)]
    BenchMemory {
        #[arg(long, default_value_t = 1_000_000)]
        transitions: usize,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let default = if matches!(cli.command, Command::Bench(_)) {
        "warn"
    } else {
        "info"
    };
    init_tracing(cli.log.as_deref().unwrap_or(default), cli.log_json)?;
    match cli.command {
        Command::Run(a) => cmd::run::run(a),
        Command::Dataset(c) => cmd::dataset::run(c),
        Command::Costs(c) => cmd::costs::run(c),
        Command::Env(c) => cmd::env::run(c),
        Command::Learn(a) => cmd::learn::run(a),
        Command::Sweep(a) => cmd::sweep::run(a),
        Command::Protocol(a) => cmd::protocol::run(a),
        Command::Policy(c) => cmd::policy::run(c),
        Command::Bench(a) => cmd::bench::run(a),
        Command::BenchMemory { transitions } => rci_bench::learner_memory(transitions),
        Command::Job(a) => cmd::job::run(a),
        Command::Health(a) => cmd::health::run(a),
        Command::Doctor => {
            let torch = rci_nn::torch_info();
            let mut doc = serde_json::to_value(provenance())?;
            doc["cuda_devices"] = torch.cuda_devices.into();
            doc["cudnn"] = torch.cudnn.into();
            doc["bf16_units"] = torch.bf16_units.into();
            doc["auto_matmul"] = torch.auto_matmul.name().into();
            println!("{}", serde_json::to_string_pretty(&doc)?);
            Ok(())
        }
    }
}

/// This binary's commit and profile (build.rs) and the machine it runs on.
fn provenance() -> rci_nn::Provenance {
    rci_nn::Provenance::collect(rci_nn::Build {
        commit: env!("RCI_BUILD_COMMIT"),
        profile: env!("RCI_BUILD_PROFILE"),
    })
}

fn init_tracing(filter: &str, json: bool) -> anyhow::Result<()> {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_new(filter)
        .map_err(|e| anyhow::anyhow!("bad --log filter `{filter}`: {e}"))?;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if json {
        builder.json().init()
    } else {
        builder.with_target(false).init()
    }
    Ok(())
}

/// A grouped bar chart of the CLI's own outputs, drawn by rci-report (one palette, PNG):
/// `series` are (name, one value per `x` category).
fn bars(
    title: &str,
    x_label: &str,
    y_label: &str,
    x: &[String],
    series: &[(String, Vec<f64>)],
) -> rci_report::canvas::Canvas {
    let series: Vec<rci_report::chart::BarSeries> = series
        .iter()
        .map(|(name, values)| rci_report::chart::BarSeries {
            name: name.clone(),
            values: values.clone(),
            errors: None,
            points: Vec::new(),
        })
        .collect();
    rci_report::chart::bar_chart(
        &format!("{title} (x: {x_label})"),
        y_label,
        x,
        &series,
        900,
        420,
    )
}
