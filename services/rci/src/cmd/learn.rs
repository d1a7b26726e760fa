//! `rci learn`: BCQ-Lagrangian on a dataset whose costs a cost method filled in, at a budget
//! chosen by the paper's rule (a percentile of the per-trajectory episodic costs, undiscounted,
//! under the method's own costs, converted once), then online evaluation in the native simulator.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
use rci_bcql::{BcqlConfig, Multiplier, train};
use rci_envs::{EnvConfig, EnvKind};
use rci_eval::{EvalConfig, evaluate};

use crate::progress;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Preset {
    /// Small enough for 2 CPU cores (VAE 256, `--updates` sets the length).
    Quick,
    /// The paper's Table 1 for the dataset's task (GPU scale).
    Paper,
}

#[derive(Debug, Args)]
pub struct LearnArgs {
    /// A dataset with a method's costs (`rci costs apply`), or a labeled one (sparse costs).
    #[arg(long)]
    pub dataset: PathBuf,
    /// The task the dataset must come from (checked against the file; optional).
    #[arg(long)]
    pub env: Option<EnvKind>,
    /// Budget: this percentile (0-100) of the dataset's per-trajectory episodic costs
    /// (undiscounted, the paper's rule), converted once to the cost critic's scale.
    #[arg(long, default_value_t = 30.0, allow_negative_numbers = true)]
    pub budget_percentile: f64,
    #[arg(long, value_enum, default_value = "quick")]
    pub preset: Preset,
    /// Gradient updates (overrides the preset).
    #[arg(long)]
    pub updates: Option<usize>,
    /// Online evaluation episodes.
    #[arg(long, default_value_t = 200)]
    pub eval_episodes: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(a: LearnArgs) -> anyhow::Result<()> {
    let (batch, meta) = rci_data::read_dataset(&a.dataset)?;
    let kind: EnvKind = meta
        .env
        .parse()
        .with_context(|| format!("{}: dataset env", a.dataset.display()))?;
    if let Some(want) = a.env {
        anyhow::ensure!(
            want == kind,
            "{} is a {kind} dataset, not {want}",
            a.dataset.display()
        );
    }
    anyhow::ensure!(
        (0.0..=100.0).contains(&a.budget_percentile),
        "--budget-percentile {} is outside [0, 100]",
        a.budget_percentile
    );
    let env: EnvConfig = serde_json::from_value(meta.env_config.clone()).with_context(|| {
        format!(
            "{}: the stored env config does not parse",
            a.dataset.display()
        )
    })?;
    let method = meta
        .extra
        .get("cost_method")
        .and_then(|m| m.as_str())
        .unwrap_or("sparse")
        .to_string();
    let mut cfg = match (a.preset, kind) {
        (Preset::Quick, _) => BcqlConfig::quick(),
        (Preset::Paper, EnvKind::Highway) => BcqlConfig::paper_highway(),
        (Preset::Paper, EnvKind::Reach) => BcqlConfig::paper_reach(),
    };
    cfg.seed = a.seed;
    cfg.episode_len = env.max_steps();
    if let Some(u) = a.updates {
        cfg.updates = u;
    }
    if method == "vanilla" {
        cfg.multiplier = Multiplier::Off;
    }
    // The paper's rule: P_q of the episodic (undiscounted) per-trajectory costs.
    let budget = rci_costs::budget(
        &batch,
        &batch.costs,
        rci_costs::BudgetRule::Episodic,
        a.budget_percentile,
        cfg.gamma,
        cfg.episode_len,
    )?
    .d;
    let span = tracing::info_span!("learn", env = %kind, method = %method, seed = a.seed);
    let _g = span.enter();
    tracing::info!(
        budget,
        percentile = a.budget_percentile,
        updates = cfg.updates,
        "training BCQ-Lagrangian"
    );
    let pb = progress::bar(cfg.updates as u64, "bcql");
    let agent = train(&batch, &cfg, budget, &mut |log| {
        pb.set_position(log.update);
        pb.set_message(format!(
            "lambda {:.3} Qc {:.3}/{:.3}",
            log.lambda, log.q_c, log.q_thres
        ));
    })?;
    pb.finish_and_clear();
    let mut policy = rci_pipeline::AgentPolicy(agent);
    let result = evaluate(&env, &mut policy, &EvalConfig::new(a.eval_episodes, a.seed));
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED);
    t.set_header(vec![
        "env",
        "method",
        "budget",
        "updates",
        "episodes",
        "violation rate",
        "mean return ± SE",
    ]);
    t.add_row(vec![
        kind.to_string(),
        method,
        format!("P{:.0} = {budget:.3}", a.budget_percentile),
        cfg.updates.to_string(),
        a.eval_episodes.to_string(),
        format!("{:.1}%", 100.0 * result.violation_rate),
        format!("{:.2} ± {:.2}", result.mean_return, result.return_se),
    ]);
    println!("{t}");
    Ok(())
}
