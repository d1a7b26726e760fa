//! `rci protocol`: the paper's whole evaluation protocol in one command: per task the budget
//! sweep and selection on the mixed dataset, and on Highway the same on the other dataset
//! compositions (Figure 5) and the label-noise datasets at the selected budgets (Figure 6);
//! one report with every table and figure. Resumable: rerun the same command after an
//! interruption and it redoes nothing it finished. See `rci_pipeline::protocol`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use rci_envs::EnvKind;
use rci_pipeline::{PipelineConfig, ProtocolConfig};

use crate::cmd::flags::{ClusterFlags, CompositionArg, DataFlags, PresetArg, TrainFlags};
use crate::progress::Bars;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum EnvsArg {
    Highway,
    Reach,
    /// Highway, then Safe-reach.
    Both,
}

#[derive(Debug, Args)]
pub struct ProtocolArgs {
    /// Which tasks (the ablations run on Highway).
    #[arg(long, value_enum, default_value = "both")]
    pub env: EnvsArg,
    /// Scale of every run (`rci run`'s presets).
    #[arg(long, value_enum, default_value = "default")]
    pub preset: PresetArg,
    /// Budget percentiles of every sweep, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "10,20,30,40,50")]
    pub percentiles: Vec<f64>,
    /// Dataset compositions compared with the mixed one on Highway (Figure 5); `mixed` alone
    /// for none.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "seeker,random"
    )]
    pub compositions: Vec<CompositionArg>,
    /// Label noise K compared with exact labels on Highway (Figure 6), comma-separated; `0`
    /// alone for none.
    #[arg(long, value_delimiter = ',', default_value = "5,10,15")]
    pub noise: Vec<u32>,
    /// Evaluation episodes per seed of every selected budget, on fresh seeds.
    #[arg(long, default_value_t = 1000)]
    pub fresh_eval_episodes: u64,
    /// Selection tolerance in normalized return.
    #[arg(long, default_value_t = 0.1)]
    pub delta: f64,
    #[command(flatten)]
    pub data: DataFlags,
    #[command(flatten)]
    pub train: TrainFlags,
    #[command(flatten)]
    pub cluster: ClusterFlags,
    /// BCQ-L runs trained together as one stacked model (1: each alone).
    #[arg(long, default_value_t = rci_pipeline::DEFAULT_STACK_RUNS)]
    pub stack_runs: usize,
    /// Output directory.
    #[arg(long, default_value = "out/protocol")]
    pub out: PathBuf,
}

pub fn run(a: ProtocolArgs) -> anyhow::Result<()> {
    let envs = match a.env {
        EnvsArg::Highway => vec![EnvKind::Highway],
        EnvsArg::Reach => vec![EnvKind::Reach],
        EnvsArg::Both => vec![EnvKind::Highway, EnvKind::Reach],
    };
    let core: Vec<PipelineConfig> = envs
        .into_iter()
        .map(|env| {
            let mut c = PipelineConfig::for_preset(a.preset.into(), env);
            a.data.apply(&mut c);
            a.train.apply(&mut c);
            c
        })
        .collect();
    let mut cfg = ProtocolConfig::paper(core);
    cfg.percentiles = a.percentiles;
    cfg.compositions = a.compositions.iter().map(|&c| c.into()).collect();
    cfg.noise = a.noise;
    cfg.fresh_eval_episodes = a.fresh_eval_episodes;
    cfg.delta = a.delta;
    cfg.stack_runs = a.stack_runs;
    let out = a.out;
    let pool = a.cluster.pool()?;
    let trainer = pool.as_ref().map(|p| p as &dyn rci_pipeline::StackTrainer);
    let mut result =
        rci_pipeline::protocol_on(&cfg, &out, &Bars::default(), trainer, &mut |cell| {
            let mut sweep = cell.sweep.clone();
            sweep.provenance = Some(crate::provenance());
            rci_report::write_sweep_report(&sweep, &cell.dir)?;
            tracing::info!(cell = %cell.name(), "cell done");
            Ok(())
        })?;
    result.provenance = Some(crate::provenance());
    let md = rci_report::write_protocol_report(&result, &out)
        .with_context(|| format!("writing the protocol report into {}", out.display()))?;
    println!("{}", std::fs::read_to_string(&md)?);
    println!(
        "done in {:.1} min; report: {}",
        result.seconds / 60.0,
        md.display()
    );
    Ok(())
}
