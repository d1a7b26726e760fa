//! `rci costs redistribute`: the RCI core on a labeled dataset. Fits the return-decomposition
//! model on (trajectory, stop label), replaces the sparse costs with the redistributed dense
//! ones, writes the dense dataset, and shows where the blame went.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
use rci_core::TrajectoryBatch;
use rci_costs::{CostConfig, CostMethod, dense_costs};
use rci_decomp::{CellKind, DecompConfig, ResidualMode, fit};

use crate::progress;

#[derive(Debug, Subcommand)]
pub enum CostsCmd {
    /// Fit the return decomposition on a labeled dataset and write its dense-cost copy, the
    /// model and a sparse-vs-dense plot, and show where the blame went.
    Redistribute(RedistributeArgs),
    /// Replace the costs of a labeled dataset by any cost method (vanilla, sparse, uniform,
    /// oracle, hazard, rci) and print the paper's budget candidates for it.
    Apply(ApplyArgs),
}

#[derive(Debug, Args)]
pub struct ApplyArgs {
    /// A labeled dataset (`rci dataset generate`).
    #[arg(long)]
    pub dataset: PathBuf,
    /// vanilla | sparse | uniform | oracle | hazard | rci.
    #[arg(long)]
    pub method: CostMethod,
    /// Where the dataset with the method's costs goes.
    #[arg(long)]
    pub out: PathBuf,
    /// Discount of the cost returns the budget percentiles are taken over (BCQ-Lag's gamma).
    #[arg(long, default_value_t = 0.99)]
    pub gamma: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Cell {
    Lstm,
    Rudder,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Residual {
    FoldEnd,
    Uniform,
}

#[derive(Debug, Args)]
pub struct RedistributeArgs {
    /// A labeled dataset (`rci dataset generate`).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Where the dense-cost dataset goes; plots are written beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// Training epochs over the dataset.
    #[arg(long, default_value_t = DecompConfig::default().epochs)]
    pub epochs: usize,
    #[arg(long, value_enum, default_value = "lstm")]
    pub cell: Cell,
    #[arg(long, value_enum, default_value = "fold-end")]
    pub residual: Residual,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(cmd: CostsCmd) -> anyhow::Result<()> {
    match cmd {
        CostsCmd::Redistribute(a) => redistribute(&a),
        CostsCmd::Apply(a) => apply(&a),
    }
}

fn apply(a: &ApplyArgs) -> anyhow::Result<()> {
    let (mut batch, mut meta) = rci_data::read_dataset(&a.dataset)?;
    let cfg = CostConfig {
        seed: a.seed,
        ..CostConfig::default()
    };
    let span = tracing::info_span!("costs", env = %meta.env, method = %a.method, seed = a.seed);
    let _g = span.enter();
    let pb = progress::bar(1, a.method.name());
    let report = dense_costs(a.method, &batch, &cfg, &mut |stage, done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
        pb.set_message(stage.to_string());
    })?;
    pb.finish_and_clear();
    let sm = &report.summary;
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED);
    t.set_header(vec!["what", "value"]);
    t.add_row(vec![
        "mean cost per step".to_string(),
        format!("{:.4}", sm.mean_cost),
    ]);
    t.add_row(vec![
        "nonzero / negative steps".to_string(),
        format!(
            "{:.1}% / {:.1}%",
            100.0 * sm.nonzero_share,
            100.0 * sm.negative_share
        ),
    ]);
    t.add_row(vec![
        "largest |sum c - C(tau)|".to_string(),
        format!("{:.2e}", sm.max_label_error),
    ]);
    let episode_len = episode_len(&meta, &batch, &a.dataset)?;
    for q in [10.0, 20.0, 30.0, 40.0, 50.0] {
        let b = rci_costs::budget(
            &batch,
            &report.costs,
            rci_costs::BudgetRule::Episodic,
            q,
            a.gamma,
            episode_len,
        )?;
        t.add_row(vec![
            format!("budget P{q:.0} of episodic costs: d / q_thres / data Q_c"),
            format!("{:.4} / {:.4} / {:.4}", b.d, b.q_thres, b.data_mean_qc),
        ]);
    }
    println!("{t}");
    batch.costs = report.costs;
    meta.extra
        .insert("cost_method".into(), serde_json::json!(a.method.name()));
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    rci_data::write_dataset(&a.out, &batch, &meta)?;
    println!("{} costs: {}", a.method, a.out.display());
    Ok(())
}

fn redistribute(a: &RedistributeArgs) -> anyhow::Result<()> {
    let (mut batch, mut meta) = rci_data::read_dataset(&a.dataset)?;
    let cfg = DecompConfig {
        epochs: a.epochs,
        seed: a.seed,
        cell: match a.cell {
            Cell::Lstm => CellKind::Lstm,
            Cell::Rudder => CellKind::Rudder,
        },
        residual: match a.residual {
            Residual::FoldEnd => ResidualMode::FoldEnd,
            Residual::Uniform => ResidualMode::Uniform,
        },
        ..DecompConfig::default()
    };
    let span = tracing::info_span!("redistribute", env = %meta.env, method = "rci", seed = a.seed);
    let _g = span.enter();
    let pb = progress::bar(cfg.epochs as u64, "fit");
    let model = fit(&batch, &cfg, &mut |p| {
        pb.set_position(p.epoch as u64);
        pb.set_message(format!(
            "loss {:.4} bal.acc {:.3}",
            p.loss, p.balanced_accuracy
        ));
    })?;
    pb.finish_and_clear();
    let sparse = batch.clone();
    let r = model.redistribute(&batch)?;
    r.apply(&mut batch)?;

    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED);
    t.set_header(vec!["what", "value"]);
    t.add_row(vec![
        "largest |sum c~ - C(tau)|".to_string(),
        format!("{:.2e}", r.max_return_error),
    ]);
    t.add_row(vec![
        "last-step MSE of C^_T".to_string(),
        format!("{:.4}", r.last_step_mse),
    ]);
    t.add_row(vec![
        "mean |residual| folded".to_string(),
        format!("{:.4}", r.mean_abs_residual),
    ]);
    t.add_row(vec![
        "negative costs".to_string(),
        format!("{:.1}%", 100.0 * r.negative_share),
    ]);
    t.add_row(vec![
        "inference padding efficiency".to_string(),
        format!("{:.2}", r.padding_efficiency),
    ]);
    let step0: Vec<f64> = batch
        .iter_episodes()
        .filter(|e| e.meta.stop_index.is_some())
        .map(|e| f64::from(e.costs()[0]))
        .collect();
    t.add_row(vec![
        "mean c~ at step 0 (stopped episodes)".to_string(),
        format!(
            "{:.4}",
            step0.iter().sum::<f64>() / step0.len().max(1) as f64
        ),
    ]);
    let profile = blame_profile(&batch, 10);
    for (k, c) in profile.iter().enumerate() {
        t.add_row(vec![
            format!("mean c~ at t* - {k} (stopped, t > 0)"),
            format!("{c:.4}"),
        ]);
    }
    t.add_row(vec![
        "mean c~ per step, safe episodes".to_string(),
        format!("{:.4}", safe_mean(&batch)),
    ]);
    println!("{t}");

    meta.extra
        .insert("cost_method".into(), serde_json::json!("rci"));
    meta.extra
        .insert("decomp_config".into(), serde_json::to_value(&cfg)?);
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    rci_data::write_dataset(&a.out, &batch, &meta)?;
    let png = a.out.with_extension("costs.png");
    trajectory_chart(&sparse, &batch)
        .write_png(&png)
        .with_context(|| format!("writing {}", png.display()))?;
    println!(
        "dense-cost dataset: {}\nsparse vs redistributed costs of one stopped trajectory: {}",
        a.out.display(),
        png.display()
    );
    save_model(&model, &a.out)?;
    Ok(())
}

fn save_model(model: &rci_decomp::ReturnDecomposer, out: &Path) -> anyhow::Result<()> {
    let dir = out.with_extension("decomp");
    model.save(&dir)?;
    println!("decomposition model: {}", dir.display());
    Ok(())
}

/// Mean redistributed cost k steps before the stop, over stopped episodes long enough that
/// the step is not step 0 (c~_0 = C^_0 is the model's prior for the whole trajectory, shown
/// apart).
fn blame_profile(b: &TrajectoryBatch, k_max: usize) -> Vec<f64> {
    (0..k_max)
        .map(|k| {
            let v: Vec<f64> = b
                .iter_episodes()
                .filter(|e| e.meta.stop_index.is_some() && e.len() > k + 1)
                .map(|e| f64::from(e.costs()[e.len() - 1 - k]))
                .collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        })
        .collect()
}

fn safe_mean(b: &TrajectoryBatch) -> f64 {
    let v: Vec<f64> = b
        .iter_episodes()
        .filter(|e| e.meta.stop_index.is_none())
        .flat_map(|e| e.costs().iter().map(|&c| f64::from(c)).collect::<Vec<_>>())
        .collect();
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The paper's Figure 3: one stopped trajectory (the longest), sparse label vs dense costs.
fn trajectory_chart(
    sparse: &TrajectoryBatch,
    dense: &TrajectoryBatch,
) -> rci_report::canvas::Canvas {
    let Some(i) = (0..dense.num_episodes())
        .filter(|&i| dense.episodes[i].stop_index.is_some())
        .max_by_key(|&i| dense.episode(i).len())
    else {
        return crate::bars("no stopped trajectory", "step", "cost", &[], &[]);
    };
    let (s, d) = (sparse.episode(i), dense.episode(i));
    let x: Vec<String> = (0..d.len()).map(|t| t.to_string()).collect();
    let series = vec![
        (
            "sparse stop label".to_string(),
            s.costs().iter().map(|&c| f64::from(c)).collect(),
        ),
        (
            "RCI redistributed".to_string(),
            d.costs().iter().map(|&c| f64::from(c).max(0.0)).collect(),
        ),
    ];
    crate::bars(
        &format!(
            "episode {}: costs per step (negative redistributed costs drawn as 0)",
            d.meta.episode_id
        ),
        "step",
        "cost",
        &x,
        &series,
    )
}

/// The episode length the budget rule scales by: the simulator's time limit (a remote env's
/// own, as its server declared it), or for trajectories from outside (`env` = `user`:
/// imported or labeled over gRPC) the longest raw episode, the best stand-in for a time
/// limit nobody recorded.
fn episode_len(
    meta: &rci_data::DatasetMeta,
    batch: &rci_core::TrajectoryBatch,
    path: &std::path::Path,
) -> anyhow::Result<usize> {
    if meta.env == "user" {
        return Ok(rci_pipeline::recorded_horizon(batch));
    }
    let env: rci_env_rpc::JobEnv = serde_json::from_value(meta.env_config.clone())
        .with_context(|| format!("{}: the stored env config does not parse", path.display()))?;
    Ok(env.max_steps())
}
