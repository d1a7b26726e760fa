//! The whole run's configuration, in one struct, saved beside the report.

use rci_bcql::{BcqlConfig, EvalLatent, Implementation};
use rci_costs::{BudgetRule, CostConfig, CostMethod};
use rci_envs::{EnvConfig, EnvKind};
use rci_ppo::PpoConfig;
use serde::{Deserialize, Serialize};

use crate::PipelineError;

/// Which scale to run at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// What a newcomer waits for on 2 CPU cores (about 10 minutes per task).
    Default,
    /// The paper's Table 1 (BCQ-L) and Table 2 (PPO) scale: GPU hours.
    Paper,
}

/// The goal-seeking half of the mixed dataset (the other half is random).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Behaviour {
    /// Safety-unaware PPO trained on the task reward (the paper, §5).
    Ppo,
    /// The built-in scripted goal-seeker (highway: full throttle in lane; reach: straight to
    /// the goal), no training. An aggressive driver whose stops come later than PPO's.
    Scripted,
}

/// Which behaviours make the dataset (the paper's Figure 5 compares the three).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Composition {
    /// Equal episodes of the goal-seeker ([`Behaviour`]) and the random policy (the paper's
    /// default).
    #[default]
    Mixed,
    /// The goal-seeker only (the paper's "PPO" dataset).
    Seeker,
    /// The random policy only.
    Random,
}

/// Every knob of `rci run`, by stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    pub preset: Preset,
    /// The simulator and its constants.
    pub env: EnvConfig,
    /// The one seed everything derives from: PPO, the dataset, the learned cost models; BCQ-L
    /// seed `i` is `seed + i` and evaluates on its own evaluation seed stream.
    pub seed: u64,
    /// The goal-seeking half of the dataset.
    pub behaviour: Behaviour,
    /// Which behaviours make the dataset (absent in older configs: mixed).
    #[serde(default)]
    pub composition: Composition,
    /// PPO, when `behaviour` is `Ppo` (safety-unaware: trained on the reward only).
    pub ppo: PpoConfig,
    /// Episodes in the mixed dataset (paper §5: PPO + random, equal counts).
    pub episodes: u64,
    /// Label noise K: stop points shift by U[-K, K] (paper ablation: 15). 0 = exact labels.
    pub label_noise: u32,
    /// The learned cost methods' hyperparameters (Hazard, RCI's decomposition).
    pub costs: CostConfig,
    /// Methods compared, in table order.
    pub methods: Vec<CostMethod>,
    /// Budget: this percentile (0-100) of the dataset's per-trajectory costs under each
    /// method's own costs (paper §5: q in [10, 50]), read per `budget_rule`.
    pub budget_percentile: f64,
    /// How the percentile becomes the constraint. Default: the paper's rule literally (the
    /// episodic, undiscounted per-trajectory cost, converted once; see
    /// [`rci_costs::BudgetRule`]).
    #[serde(default)]
    pub budget_rule: BudgetRule,
    /// BCQ-Lagrangian (its `seed` is replaced per run).
    pub bcql: BcqlConfig,
    /// BCQ-L runs per method (seeds), aggregated as mean +- SE.
    pub seeds: usize,
    /// Final online evaluation episodes per run (the paper: 1000).
    pub eval_episodes: u64,
    /// Learning curves: evaluate every this many updates (0 = no curve) ...
    pub curve_every: usize,
    /// ... on this many episodes.
    pub curve_episodes: u64,
    /// BCQ-L runs trained at once, each on one libtorch thread (CPU only; on CUDA runs are
    /// sequential). Results do not depend on it: every run owns its seeds.
    pub parallel_runs: usize,
    /// BCQ-L runs trained together as one stacked model ([`rci_bcql::StackedBcql`]; 1: each
    /// alone, `parallel_runs` at a time). Results do not depend on it beyond float rounding.
    /// Absent in older configs: 1.
    #[serde(default = "one")]
    pub stack_runs: usize,
    /// Baselines that learn without costs, trained per seed beside the methods and evaluated
    /// on the same episodes: OSRL's BC-All and BC-Safe ([`rci_bc::BcMode`]). Absent in older
    /// configs: none.
    #[serde(default)]
    pub baselines: Vec<rci_bc::BcMode>,
    /// Their hyperparameters (`seed` is replaced per run). Absent in older configs: the
    /// default preset's.
    #[serde(default = "rci_bc::BcConfig::default_preset")]
    pub bc: rci_bc::BcConfig,
    /// Evaluate the behaviour policies of the dataset (and their mix) on every seed's
    /// evaluation episodes, as reference rows. Absent in older configs: no.
    #[serde(default)]
    pub behaviour_rows: bool,
}

fn one() -> usize {
    1
}

impl PipelineConfig {
    /// The embedded default for `env`: PPO at the paper's Table 2 scale (500k / 300k steps:
    /// the behaviour must be the paper's aggressive driver, not noise), 2,000 episodes, all
    /// six methods (Hazard and RCI refitted per seed, RCI with early stopping), BCQ-L with
    /// small nets (critics and actor 64x64, VAE 128; the paper's algorithm otherwise) for
    /// 3,000 updates, 3 seeds, two runs at a time. Measured on 2 idle CPU cores: 9m42s on
    /// highway (PPO 119 s, costs 55 s, BCQ-L 404 s), 7m22s on reach.
    ///
    /// Both presets evaluate BCQ-L policies by Fujimoto's selection among 10 candidates
    /// ([`EvalLatent::BEST_OF_10`]) rather than OSRL's single sample: on Highway's mixed
    /// dataset OSRL's `act` drives the random half's actions in some states and left the road
    /// in 90% of episodes (57% of steps; return 17.4), the selection in 10-70% (0-18% of
    /// steps; return 35.7-38.5), 2 seeds (`cargo run --release -p rci --example acting`).
    pub fn default_for(env: EnvKind) -> Self {
        let mut bcql = BcqlConfig::quick();
        bcql.critic_hidden = vec![64, 64];
        bcql.actor_hidden = vec![64, 64];
        bcql.vae_hidden = 128;
        // OSRL's own defaults (the paper's 3e-4 / 1e-4 are tuned for 5e5 updates): in a run
        // of a few thousand updates the cost critic must learn fast enough for lambda to act.
        bcql.critic_lr = 1e-3;
        bcql.actor_lr = 1e-3;
        bcql.updates = 3_000;
        bcql.implementation = Implementation::Fused;
        bcql.episode_len = episode_len(env);
        bcql.eval_latent = EvalLatent::BEST_OF_10;
        let costs = CostConfig::default();
        Self {
            preset: Preset::Default,
            env: EnvConfig::default_for(env),
            seed: 0,
            behaviour: Behaviour::Ppo,
            composition: Composition::Mixed,
            ppo: PpoConfig::paper(env),
            episodes: 2_000,
            label_noise: 0,
            costs,
            methods: CostMethod::ALL.to_vec(),
            budget_percentile: 30.0,
            budget_rule: BudgetRule::Episodic,
            bcql,
            seeds: 3,
            eval_episodes: 200,
            curve_every: 500,
            curve_episodes: 30,
            parallel_runs: 2,
            stack_runs: crate::DEFAULT_STACK_RUNS,
            baselines: vec![rci_bc::BcMode::All, rci_bc::BcMode::Safe],
            bc: rci_bc::BcConfig {
                updates: 3_000,
                ..rci_bc::BcConfig::default_preset()
            },
            behaviour_rows: true,
        }
    }

    /// Table 1 / Table 2 scale (hours on a GPU).
    pub fn paper(env: EnvKind) -> Self {
        let mut bcql = match env {
            EnvKind::Highway => BcqlConfig::paper_highway(),
            EnvKind::Reach => BcqlConfig::paper_reach(),
        };
        bcql.episode_len = episode_len(env);
        bcql.eval_latent = EvalLatent::BEST_OF_10;
        // 256-750 wide layers: bf16 operands where the CPU has matrix units (1.3x the f32
        // update here, `rci bench --bcql-only`); f32 on a GPU and on other CPUs.
        bcql.matmul = rci_nn::MatmulPrecision::Auto;
        Self {
            preset: Preset::Paper,
            ppo: PpoConfig::paper(env),
            episodes: 10_000,
            bcql,
            seeds: 5,
            eval_episodes: 1_000,
            curve_every: 10_000,
            curve_episodes: 100,
            parallel_runs: 1,
            costs: CostConfig::default(),
            bc: rci_bc::BcConfig::osrl(),
            ..Self::default_for(env)
        }
    }

    pub fn for_preset(preset: Preset, env: EnvKind) -> Self {
        match preset {
            Preset::Default => Self::default_for(env),
            Preset::Paper => Self::paper(env),
        }
    }

    pub fn env_kind(&self) -> EnvKind {
        self.env.kind()
    }

    /// Reject what would fail late or mean nothing, naming the field.
    pub fn validate(&self) -> Result<(), PipelineError> {
        let bad = |field: &str, why: String| Err(PipelineError::Config(format!("{field}: {why}")));
        if let Err(e) = self.env.validate() {
            return bad("env", e.to_string());
        }
        if !(0.0..=100.0).contains(&self.budget_percentile) {
            return bad(
                "budget_percentile",
                format!("{} is outside [0, 100]", self.budget_percentile),
            );
        }
        if self.episodes < 2 {
            return bad("episodes", format!("{} (need at least 2)", self.episodes));
        }
        if self.methods.is_empty() {
            return bad("methods", "empty".into());
        }
        for (i, m) in self.methods.iter().enumerate() {
            if self.methods[..i].contains(m) {
                return bad("methods", format!("{m} listed twice"));
            }
        }
        if self.seeds == 0 {
            return bad("seeds", "must be positive".into());
        }
        if self.eval_episodes == 0 {
            return bad("eval_episodes", "must be positive".into());
        }
        if self.curve_every > 0 && self.curve_episodes == 0 {
            return bad("curve_episodes", "must be positive with curve_every".into());
        }
        if self.parallel_runs == 0 {
            return bad("parallel_runs", "must be positive".into());
        }
        if self.stack_runs == 0 {
            return bad("stack_runs", "must be positive".into());
        }
        for (i, m) in self.baselines.iter().enumerate() {
            if self.baselines[..i].contains(m) {
                return bad("baselines", format!("{m} listed twice"));
            }
        }
        if !self.baselines.is_empty()
            && let Err(e) = self.bc.validate()
        {
            return bad("bc", e);
        }
        self.ppo
            .validate()
            .map_err(|e| PipelineError::Config(format!("ppo: {e}")))?;
        self.bcql
            .validate()
            .map_err(|e| PipelineError::Config(format!("bcql: {e}")))?;
        // The learner's horizon (the budget's q_thres conversion) is the simulated env's
        // episode length; a config that changes one must change the other.
        if self.bcql.episode_len != self.env.max_steps() {
            return bad(
                "bcql.episode_len",
                format!(
                    "{} but this env's episodes last {} steps",
                    self.bcql.episode_len,
                    self.env.max_steps()
                ),
            );
        }
        Ok(())
    }
}

/// Steps of a full episode of the env's default configuration (the horizon the budget's
/// q_thres conversion uses); a run uses its own configuration's [`EnvConfig::max_steps`].
pub fn episode_len(env: EnvKind) -> usize {
    EnvConfig::default_for(env).max_steps()
}
