//! `rci sweep`: the paper's budget protocol on the cost datasets of an earlier `rci run`:
//! every method at every budget percentile over seeds, one budget selected per method by a
//! stated rule, the selection re-evaluated on fresh episodes; resumable (finished runs are
//! cached by the hash of their configuration). See `rci_pipeline::sweep`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use rci_pipeline::{PipelineConfig, StoredDataset, SweepConfig};

use crate::cmd::flags::{ClusterFlags, TrainFlags};
use crate::progress::Bars;

#[derive(Debug, Args)]
pub struct SweepArgs {
    /// The output folder of an `rci run` (its `config.json` and `work/costs-<method>.parquet`).
    #[arg(long, default_value = "out/run/highway")]
    pub run: PathBuf,
    /// Budget percentiles, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "10,20,30,40,50")]
    pub percentiles: Vec<f64>,
    #[command(flatten)]
    pub train: TrainFlags,
    #[command(flatten)]
    pub cluster: ClusterFlags,
    /// Evaluation episodes per seed of each selected budget, on fresh seeds.
    #[arg(long, default_value_t = 1000)]
    pub fresh_eval_episodes: u64,
    /// Selection tolerance in normalized return.
    #[arg(long, default_value_t = 0.1)]
    pub delta: f64,
    /// BCQ-L runs trained together as one stacked model (1: each alone).
    #[arg(long, default_value_t = rci_pipeline::DEFAULT_STACK_RUNS)]
    pub stack_runs: usize,
    /// Where the report and the run cache go [default: <run>/sweep].
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(a: SweepArgs) -> anyhow::Result<()> {
    let config_path = a.run.join("config.json");
    let mut pc: PipelineConfig = serde_json::from_slice(
        &std::fs::read(&config_path)
            .with_context(|| format!("{}: run `rci run` first", config_path.display()))?,
    )
    .with_context(|| format!("{}: not a run's config", config_path.display()))?;
    let mut datasets = Vec::new();
    for m in &pc.methods {
        let p = a.run.join("work").join(format!("costs-{m}.parquet"));
        let ds = StoredDataset::read(&p)?;
        anyhow::ensure!(
            ds.method == *m,
            "{} holds {} costs, not {m}",
            p.display(),
            ds.method
        );
        datasets.push(ds);
    }
    a.train.apply(&mut pc);
    let mut cfg = SweepConfig::for_run(&pc, a.percentiles, a.fresh_eval_episodes, a.delta);
    cfg.stack_runs = a.stack_runs;
    let out = a.out.unwrap_or_else(|| a.run.join("sweep"));
    let pool = a.cluster.pool()?;
    let trainer = pool.as_ref().map(|p| p as &dyn rci_pipeline::StackTrainer);
    let mut result = rci_pipeline::sweep_on(
        &cfg,
        &datasets,
        &out.join("runs"),
        &Bars::default(),
        trainer,
    )?;
    result.provenance = Some(crate::provenance());
    let md = rci_report::write_sweep_report(&result, &out)
        .with_context(|| format!("writing the sweep report into {}", out.display()))?;
    println!("{}", std::fs::read_to_string(&md)?);
    println!(
        "done in {:.1} min; report: {}",
        result.seconds / 60.0,
        md.display()
    );
    Ok(())
}
