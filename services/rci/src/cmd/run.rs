//! `rci run`: the main job on the embedded default. For now: mixed labeled datasets of both
//! tasks, with statistics, under one output directory.

use std::path::PathBuf;

use clap::Args;
use rci_core::StopLabeler;
use rci_envs::{EnvConfig, EnvKind};
use rci_rollout::{Builtin, PolicyMix};

use super::dataset::generate_to;

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Task(s) to run; both by default.
    #[arg(long)]
    pub env: Option<EnvKind>,
    /// Episodes per dataset.
    #[arg(long, default_value_t = 1000)]
    pub episodes: u64,
    /// Label noise K (paper ablation: 15).
    #[arg(long, default_value_t = 0)]
    pub label_noise: u32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory.
    #[arg(long, default_value = "out/run")]
    pub out: PathBuf,
}

pub fn run(a: RunArgs) -> anyhow::Result<()> {
    let envs: Vec<EnvKind> = a
        .env
        .map(|e| vec![e])
        .unwrap_or_else(|| EnvKind::ALL.to_vec());
    let start = std::time::Instant::now();
    for env in envs {
        let out = a.out.join(format!("{env}-mixed.parquet"));
        generate_to(
            EnvConfig::default_for(env),
            PolicyMix::mixed(),
            a.episodes,
            StopLabeler::new(a.label_noise),
            a.seed,
            &out,
            &Builtin,
        )?;
    }
    println!(
        "done in {:.1} s; datasets under {}",
        start.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}
