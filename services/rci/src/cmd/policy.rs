//! `rci policy train`: a safety-unaware PPO behaviour policy (reward only, paper Table 2).

use std::path::PathBuf;

use clap::{Args, Subcommand, ValueEnum};
use rci_envs::EnvKind;
use rci_ppo::{PpoConfig, train};

use crate::progress;

#[derive(Debug, Subcommand)]
pub enum PolicyCmd {
    /// Train PPO on the task's reward and save the policy (safetensors + config JSON).
    Train(TrainArgs),
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Preset {
    /// A few minutes on 2 CPU cores (the paper's networks, fewer steps).
    Quick,
    /// The paper's Table 2.
    Paper,
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    #[arg(long)]
    pub env: EnvKind,
    #[arg(long, value_enum, default_value = "quick")]
    pub preset: Preset,
    /// Total environment steps (overrides the preset).
    #[arg(long)]
    pub steps: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Env config fields to override, as a JSON object (e.g. '{"vehicles_density": 1.5}');
    /// datasets rolled out with this policy should use the same.
    #[arg(long)]
    pub env_config: Option<String>,
    /// Initial log-std of the Gaussian policy (overrides the preset).
    #[arg(long, allow_negative_numbers = true)]
    pub log_std_init: Option<f64>,
    /// Output directory of the checkpoint.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(cmd: PolicyCmd) -> anyhow::Result<()> {
    let PolicyCmd::Train(a) = cmd;
    let mut cfg = match a.preset {
        Preset::Quick => PpoConfig::quick(a.env),
        Preset::Paper => PpoConfig::paper(a.env),
    }
    .with_seed(a.seed);
    if let Some(steps) = a.steps {
        cfg.total_timesteps = steps;
    }
    if let Some(v) = a.log_std_init {
        cfg.log_std_init = v;
    }
    cfg.validate()?;
    let span = tracing::info_span!("ppo", env = %a.env, seed = a.seed);
    let _g = span.enter();
    let pb = progress::bar(cfg.total_timesteps as u64, "ppo");
    let env = super::dataset::env_config(a.env, a.env_config.as_deref())?;
    let policy = train(&env, &cfg, &mut |log| {
        pb.set_position(log.global_step as u64);
        if let Some(r) = log.mean_episode_return {
            pb.set_message(format!(
                "return {r:.2} ({:.0} env steps/s)",
                log.env_steps_per_s
            ));
        }
    })?;
    pb.finish_and_clear();
    policy.save(&a.out)?;
    println!("PPO policy for {} saved in {}", a.env, a.out.display());
    Ok(())
}
