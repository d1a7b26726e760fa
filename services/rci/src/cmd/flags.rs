//! The flags `rci run`, `rci protocol` and `rci sweep` share, and the one place they become
//! a [`PipelineConfig`]: each flag left out keeps the preset's (or the stored run's) value.

use clap::{Args, ValueEnum};
use rci_pipeline::{Behaviour, Composition, PipelineConfig, Preset};

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum PresetArg {
    /// About 10-20 minutes on 2 CPU cores.
    Default,
    /// The paper's Table 1/2 scale (GPU hours).
    Paper,
}

impl From<PresetArg> for Preset {
    fn from(p: PresetArg) -> Self {
        match p {
            PresetArg::Default => Preset::Default,
            PresetArg::Paper => Preset::Paper,
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum BehaviourArg {
    Ppo,
    Scripted,
}

/// Which behaviours make the dataset (the paper's Figure 5).
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum CompositionArg {
    /// Goal-seeker and random, equal episodes (the default).
    Mixed,
    /// The goal-seeker only (`--behaviour`: PPO or scripted).
    Seeker,
    /// The random policy only.
    Random,
}

impl From<CompositionArg> for Composition {
    fn from(c: CompositionArg) -> Self {
        match c {
            CompositionArg::Mixed => Composition::Mixed,
            CompositionArg::Seeker => Composition::Seeker,
            CompositionArg::Random => Composition::Random,
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum MatmulArg {
    Auto,
    F32,
    Bf16,
}

impl From<MatmulArg> for rci_nn::MatmulPrecision {
    fn from(a: MatmulArg) -> Self {
        match a {
            MatmulArg::Auto => Self::Auto,
            MatmulArg::F32 => Self::F32,
            MatmulArg::Bf16 => Self::Bf16,
        }
    }
}

/// What shapes the BCQ-L runs: every command that trains them takes these.
#[derive(Debug, Clone, Args)]
pub struct TrainFlags {
    /// BCQ-L seeds per method (and budget) [default: the preset's or the run's].
    #[arg(long)]
    pub seeds: Option<usize>,
    /// BCQ-L gradient updates per run [default: the preset's or the run's].
    #[arg(long)]
    pub updates: Option<usize>,
    /// Evaluation episodes per BCQ-L run [default: the preset's or the run's].
    #[arg(long)]
    pub eval_episodes: Option<u64>,
    /// BCQ-L matmul operands [default: the preset's]: `auto` (bf16 where the CPU has bf16
    /// matrix units), `f32` or `bf16`; master weights and Adam stay f32.
    #[arg(long, value_enum)]
    pub matmul: Option<MatmulArg>,
}

impl TrainFlags {
    pub fn apply(&self, c: &mut PipelineConfig) {
        if let Some(v) = self.seeds {
            c.seeds = v;
        }
        if let Some(v) = self.updates {
            c.bcql.updates = v;
        }
        if let Some(v) = self.eval_episodes {
            c.eval_episodes = v;
        }
        if let Some(v) = self.matmul {
            c.bcql.matmul = v.into();
        }
    }
}

/// What shapes the data a pipeline makes (not `rci sweep`, which reads stored datasets).
#[derive(Debug, Clone, Args)]
pub struct DataFlags {
    /// Episodes per dataset [default: the preset's].
    #[arg(long)]
    pub episodes: Option<u64>,
    /// PPO env steps [default: the preset's].
    #[arg(long)]
    pub ppo_steps: Option<usize>,
    /// The goal-seeking behaviour: ppo (trained first, the paper) or scripted (the env's own
    /// driver: no PPO to train).
    #[arg(long, value_enum)]
    pub behaviour: Option<BehaviourArg>,
}

impl DataFlags {
    pub fn apply(&self, c: &mut PipelineConfig) {
        if let Some(v) = self.episodes {
            c.episodes = v;
        }
        if let Some(v) = self.ppo_steps {
            c.ppo.total_timesteps = v;
        }
        if let Some(b) = self.behaviour {
            c.behaviour = match b {
                BehaviourArg::Ppo => Behaviour::Ppo,
                BehaviourArg::Scripted => Behaviour::Scripted,
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use rci_envs::EnvKind;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        train: TrainFlags,
        #[command(flatten)]
        data: DataFlags,
    }

    fn config(args: &[&str]) -> PipelineConfig {
        let cli = Cli::parse_from(std::iter::once("t").chain(args.iter().copied()));
        let mut c = PipelineConfig::for_preset(Preset::Default, EnvKind::Highway);
        cli.train.apply(&mut c);
        cli.data.apply(&mut c);
        c
    }

    #[test]
    fn flags_left_out_keep_the_preset_and_given_ones_replace_it() {
        let preset = PipelineConfig::for_preset(Preset::Default, EnvKind::Highway);
        assert_eq!(config(&[]), preset);
        let c = config(&[
            "--seeds",
            "7",
            "--updates",
            "11",
            "--eval-episodes",
            "13",
            "--matmul",
            "bf16",
            "--episodes",
            "17",
            "--ppo-steps",
            "19",
            "--behaviour",
            "scripted",
        ]);
        assert_eq!(
            (c.seeds, c.bcql.updates, c.eval_episodes, c.episodes),
            (7, 11, 13, 17)
        );
        assert_eq!(c.ppo.total_timesteps, 19);
        assert_eq!(c.bcql.matmul, rci_nn::MatmulPrecision::Bf16);
        assert_eq!(c.behaviour, Behaviour::Scripted);
        // everything else is the preset's
        let mut back = c.clone();
        back.seeds = preset.seeds;
        back.bcql = preset.bcql.clone();
        back.eval_episodes = preset.eval_episodes;
        back.episodes = preset.episodes;
        back.ppo = preset.ppo.clone();
        back.behaviour = preset.behaviour;
        assert_eq!(back, preset);
    }
}

/// Where `rci sweep` and `rci protocol` train: here, or on learner services.
#[derive(Debug, Args)]
pub struct ClusterFlags {
    /// Train the stacks on these learner services (`host:port` or URIs, comma-separated), as
    /// many stacks at once as learners; datasets, evaluations and the run cache stay here, so
    /// the results and the cache are the ones training here gives.
    #[arg(long, value_delimiter = ',')]
    pub cluster: Vec<String>,
    /// The learners' internal token (`authorization: Bearer <token>`).
    #[arg(long, env = "RCI_INTERNAL_TOKEN", hide_env_values = true)]
    pub cluster_token: Option<String>,
    /// PEM CA bundle to verify TLS learners against (connects with TLS).
    #[arg(long)]
    pub cluster_tls_ca: Option<std::path::PathBuf>,
}

impl ClusterFlags {
    /// The learner pool `--cluster` names, if it names one.
    pub fn pool(&self) -> anyhow::Result<Option<rci_learner_pool::LearnerPool>> {
        if self.cluster.is_empty() {
            return Ok(None);
        }
        let security = rci_service::Security {
            tls_ca: self.cluster_tls_ca.clone(),
            internal_token: self.cluster_token.clone(),
            ..Default::default()
        };
        let pool = rci_learner_pool::LearnerPool::new(&self.cluster, &security)?;
        tracing::info!(learners = ?pool.addrs(), "training on learner services");
        Ok(Some(pool))
    }
}
