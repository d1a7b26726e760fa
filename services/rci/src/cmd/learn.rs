//! `rci learn`: BCQ-Lagrangian on a dataset whose costs a cost method filled in, at a budget
//! chosen by the paper's rule (a percentile of the per-trajectory episodic costs, undiscounted,
//! under the method's own costs, converted once), then online evaluation in the native simulator.

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
use rci_envs::EnvKind;
use rci_eval::{EvalConfig, evaluate};
use rci_pipeline::{
    DatasetRun, EvalRecord, LearnerPreset, RunRecord, StoredDataset, train_on_dataset,
};

use crate::progress;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Preset {
    /// Small enough for 2 CPU cores (VAE 256, `--updates` sets the length).
    Quick,
    /// The paper's Table 1 for the dataset's task (GPU scale).
    Paper,
    /// `rci run`'s embedded default learner (64x64 critics and actor, VAE 128, 3,000 updates).
    Default,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum CostMaskArg {
    StopOrDone,
    Never,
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
    /// The cost critic's bootstrap mask (default: the preset's, never, as OSRL's BCQL, which
    /// bootstraps the cost everywhere); stop-or-done makes a labeler stop terminal for the cost.
    #[arg(long, value_enum)]
    pub cost_mask: Option<CostMaskArg>,
    /// Save the trained run here (checkpoint + `run.json`, the learner service's layout), for
    /// `rci policy serve` and `rci policy export`. Refuses a folder that already holds a run.
    #[arg(long)]
    pub save: Option<PathBuf>,
}

pub fn run(a: LearnArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        (0.0..=100.0).contains(&a.budget_percentile),
        "--budget-percentile {} is outside [0, 100]",
        a.budget_percentile
    );
    if let Some(dir) = &a.save {
        // checked before hours of training, not after
        anyhow::ensure!(
            !dir.join(rci_pipeline::RUN_FILE).exists(),
            "--save {}: already holds a run (run.json); choose another folder",
            dir.display()
        );
    }
    let ds = StoredDataset::read(&a.dataset)?;
    if let Some(want) = a.env {
        ds.expect_env(want)?;
    }
    let run = DatasetRun {
        preset: match a.preset {
            Preset::Quick => LearnerPreset::Quick,
            Preset::Paper => LearnerPreset::Paper,
            Preset::Default => LearnerPreset::Default,
        },
        budget_percentile: a.budget_percentile,
        updates: a.updates,
        seed: a.seed,
        cost_mask: a.cost_mask.map(|m| match m {
            CostMaskArg::StopOrDone => rci_bcql::CostMask::StopOrDone,
            CostMaskArg::Never => rci_bcql::CostMask::Never,
        }),
    };
    let total = a
        .updates
        .unwrap_or_else(|| run.preset.config(ds.kind).updates);
    let pb = progress::bar(total as u64, "bcql");
    let trained = train_on_dataset(&ds, &run, rci_nn::default_device(), &mut |log| {
        pb.set_position(log.update);
        pb.set_message(format!(
            "lambda {:.3} Qc {:.3}/{:.3}",
            log.lambda, log.q_c, log.q_thres
        ));
    })?;
    pb.finish_and_clear();
    let result = evaluate(
        &ds.env,
        &mut trained.learner.agent(),
        &EvalConfig::new(a.eval_episodes, a.seed),
    );
    let (kind, method, budget, cfg) = (ds.kind, ds.method.to_string(), trained.budget, trained.cfg);
    if let Some(dir) = &a.save {
        trained.learner.save(dir)?;
        // the learner service's record, written last as the learner does
        RunRecord {
            dataset: a.dataset.display().to_string(),
            env: ds.env.clone(),
            method: method.clone(),
            budget_percentile: a.budget_percentile,
            budget,
            preset: run.preset.name().into(),
            updates: cfg.updates as u64,
            seed: a.seed,
            lambda: Some(trained.learner.lambda()),
            eval: Some(EvalRecord {
                episodes: a.eval_episodes,
                violation_rate: result.violation_rate,
                mean_return: result.mean_return,
                return_se: result.return_se,
            }),
            baseline: None,
        }
        .write(dir)?;
        eprintln!(
            "run saved in {} (rci policy serve --checkpoint {0})",
            dir.display()
        );
    }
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
