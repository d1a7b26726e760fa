//! `rci learn`: BCQ-Lagrangian on a dataset whose costs a cost method filled in, at a budget
//! chosen by the paper's rule (a percentile of the per-trajectory episodic costs, undiscounted,
//! under the method's own costs, converted once), then online evaluation in the data's own env
//! (the native simulator, or the env server a remote job rolled out on) or on an env server
//! named with `--remote-env` (required for imported or labeled `user` data).

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
use rci_envs::EnvKind;
use rci_eval::{EvalConfig, evaluate_on};
use rci_pipeline::{
    DataEnv, DatasetRun, EvalRecord, LearnerPreset, RunRecord, StoredDataset, train_on_dataset,
};
use rci_proto::v1;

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
    /// Evaluate on this `rci.v1.Environment` server (`host:port`) instead of the data's own
    /// env; required for `user` data (imported with `rci interop import`, or labeled over
    /// gRPC). The env's dimensions must be the data's; it is asked before training starts.
    #[arg(long, requires = "remote_name")]
    pub remote_env: Option<String>,
    /// What the server creates (a Gymnasium id such as `highway-v0`).
    #[arg(long, requires = "remote_env")]
    pub remote_name: Option<String>,
    /// Settings the server passes on (a JSON object).
    #[arg(long, requires = "remote_env", default_value = "")]
    pub remote_config: String,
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
    // where the policy is evaluated, checked before training (rci_env_rpc::eval)
    let named = match (&a.remote_env, &a.remote_name) {
        (Some(address), Some(name)) => Some(rci_env_rpc::eval::named_env(
            &v1::RemoteEnv {
                address: address.clone(),
                name: name.clone(),
                config_json: a.remote_config.clone(),
                spec: None,
            },
            "--remote-env",
        )?),
        _ => None,
    };
    let named_record = named.is_some();
    let data_config = match &ds.env {
        DataEnv::Native(c) => serde_json::to_value(c)?,
        DataEnv::Foreign { foreign } => foreign.config.clone(),
    };
    let eval_env = rci_env_rpc::eval::eval_env(
        ds.env.name(),
        &data_config,
        (ds.batch.obs_dim, ds.batch.act_dim),
        named,
        "--remote-env",
        "--dataset",
    )?;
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
        base: None,
        budget: None,
    };
    let total = a
        .updates
        .unwrap_or_else(|| run.preset.config_for(&ds.env).updates);
    let pb = progress::bar(total as u64, "bcql");
    let trained = train_on_dataset(&ds, &run, rci_nn::default_device(), &mut |log| {
        pb.set_position(log.update);
        pb.set_message(format!(
            "lambda {:.3} Qc {:.3}/{:.3}",
            log.lambda, log.q_c, log.q_thres
        ));
    })?;
    pb.finish_and_clear();
    let result = evaluate_on(
        &eval_env,
        &mut trained.learner.agent(),
        &EvalConfig::new(a.eval_episodes, a.seed),
    )
    .map_err(|e| anyhow::anyhow!("evaluating on env `{}`: {e}", eval_env.name()))?;
    let (method, budget, cfg) = (ds.method.to_string(), trained.budget, trained.cfg);
    let env_name = match &eval_env {
        rci_env_rpc::JobEnv::Remote { remote } if named_record => {
            format!("{} (data: {}) at {}", remote.name, ds.env, remote.address)
        }
        rci_env_rpc::JobEnv::Remote { remote } => format!("{} at {}", remote.name, remote.address),
        rci_env_rpc::JobEnv::Native(c) => c.kind().to_string(),
    };
    if let Some(dir) = &a.save {
        trained.learner.save(dir)?;
        // the learner service's record, written last as the learner does
        RunRecord {
            dataset: a.dataset.display().to_string(),
            env: ds.env.clone(),
            eval_env: named_record
                .then(|| serde_json::to_value(&eval_env))
                .transpose()?,
            method: method.clone(),
            budget_percentile: a.budget_percentile,
            budget,
            preset: run.preset.name().into(),
            updates: cfg.updates as u64,
            seed: a.seed,
            lambda: Some(trained.learner.lambda()),
            lambda_max: Some(trained.lambda_max),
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
        env_name,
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
