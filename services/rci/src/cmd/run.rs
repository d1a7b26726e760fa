//! `rci run`: the paper's method end to end on the embedded default (one process), then a
//! report directory. See `rci-pipeline` for the stages and `rci-report` for the files.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use rci_costs::CostMethod;
use rci_envs::EnvKind;
use rci_pipeline::PipelineConfig;

use crate::cmd::flags::{CompositionArg, DataFlags, PresetArg, TrainFlags};
use crate::progress::Bars;

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Task: highway (the paper's Highway) or reach (Safe-reach).
    #[arg(long, default_value = "highway")]
    pub env: EnvKind,
    #[arg(long, value_enum, default_value = "default")]
    pub preset: PresetArg,
    /// A saved `config.json` of an earlier run (replaces the preset; the flags below still
    /// override it).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Which behaviours make the dataset: mixed (default), seeker or random.
    #[arg(long, value_enum)]
    pub composition: Option<CompositionArg>,
    /// Seed of the whole run.
    #[arg(long)]
    pub seed: Option<u64>,
    #[command(flatten)]
    pub data: DataFlags,
    #[command(flatten)]
    pub train: TrainFlags,
    /// Budget: this percentile (0-100) of each method's per-trajectory costs.
    #[arg(long, allow_negative_numbers = true)]
    pub budget_percentile: Option<f64>,
    /// How the percentile becomes the constraint: `episodic` (the paper's rule: the
    /// undiscounted per-trajectory cost, converted once; default) or `cost-to-go` (the
    /// percentile of each method's own per-step discounted cost-to-go).
    #[arg(long, value_enum)]
    pub budget_rule: Option<BudgetRuleArg>,
    /// Cost methods, comma-separated (vanilla,sparse,uniform,oracle,hazard,rci).
    #[arg(long, value_delimiter = ',')]
    pub methods: Option<Vec<CostMethod>>,
    /// Label noise K.
    #[arg(long)]
    pub label_noise: Option<u32>,
    /// BCQ-L runs trained at once (CPU).
    #[arg(long)]
    pub parallel_runs: Option<usize>,
    /// Learning curves: evaluate every this many updates (0: no curve).
    #[arg(long)]
    pub curve_every: Option<usize>,
    /// RCI's negative per-step costs: keep them (the default, as the spec says) or
    /// clip-rescale (an ablation: negatives to 0, the positives scaled to sum to the label,
    /// so safe trajectories cost 0 everywhere).
    #[arg(long, value_enum)]
    pub rci_negative_costs: Option<NegativeCostsArg>,
    /// Where RCI's cost may sit on a stopped trajectory (an ablation of its credit
    /// assignment): `as-fitted` (the default), `last:N` (only the N steps ending at the stop
    /// keep their positive costs, rescaled to the label) or `before:N` (only the steps before
    /// those N).
    #[arg(long, value_parser = parse_placement)]
    pub rci_placement: Option<rci_decomp::Placement>,
    /// Output directory (default: out/run/<env>).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum NegativeCostsArg {
    Keep,
    ClipRescale,
}

fn parse_placement(s: &str) -> Result<rci_decomp::Placement, String> {
    use rci_decomp::Placement;
    let steps = |n: &str| match n.parse::<usize>() {
        Ok(n) if n > 0 => Ok(n),
        _ => Err(format!("`{n}` is not a positive number of steps")),
    };
    match s.split_once(':') {
        None if s == "as-fitted" => Ok(Placement::AsFitted),
        Some(("last", n)) => steps(n).map(Placement::LastSteps),
        Some(("before", n)) => steps(n).map(Placement::BeforeLastSteps),
        _ => Err(format!("`{s}`: expected as-fitted, last:N or before:N")),
    }
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum BudgetRuleArg {
    Episodic,
    CostToGo,
}

pub fn run(a: RunArgs) -> anyhow::Result<()> {
    let mut cfg = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("reading the run config {}", p.display()))?;
            serde_json::from_str::<PipelineConfig>(&text)
                .with_context(|| format!("{}: not a run config", p.display()))?
        }
        None => PipelineConfig::for_preset(a.preset.into(), a.env),
    };
    a.data.apply(&mut cfg);
    a.train.apply(&mut cfg);
    if let Some(c) = a.composition {
        cfg.composition = c.into();
    }
    if let Some(v) = a.seed {
        cfg.seed = v;
    }
    if let Some(v) = a.budget_percentile {
        cfg.budget_percentile = v;
    }
    if let Some(v) = a.methods {
        cfg.methods = v;
    }
    if let Some(v) = a.budget_rule {
        cfg.budget_rule = match v {
            BudgetRuleArg::Episodic => rci_costs::BudgetRule::Episodic,
            BudgetRuleArg::CostToGo => rci_costs::BudgetRule::CostToGo,
        };
    }
    if let Some(v) = a.label_noise {
        cfg.label_noise = v;
    }
    if let Some(v) = a.parallel_runs {
        cfg.parallel_runs = v;
    }
    if let Some(v) = a.curve_every {
        cfg.curve_every = v;
    }
    if let Some(v) = a.rci_negative_costs {
        cfg.costs.decomp.negative = match v {
            NegativeCostsArg::Keep => rci_decomp::NegativeCosts::Keep,
            NegativeCostsArg::ClipRescale => rci_decomp::NegativeCosts::ClipRescale,
        };
    }
    if let Some(v) = a.rci_placement {
        cfg.costs.decomp.placement = v;
    }
    cfg.validate()?;
    let out = a
        .out
        .unwrap_or_else(|| PathBuf::from("out/run").join(cfg.env_kind().name()));
    let start = std::time::Instant::now();
    let mut result = rci_pipeline::run(&cfg, &out.join("work"), &Bars::default())?;
    result.provenance = Some(crate::provenance());
    let files = rci_report::write_report(&result, &out)
        .with_context(|| format!("writing the report into {}", out.display()))?;
    println!("\n{}", rci_report::results_table(&result));
    println!(
        "done in {:.1} min; report: {}; plots: {}",
        start.elapsed().as_secs_f64() / 60.0,
        files.markdown.display(),
        files
            .plots
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::parse_placement;
    use rci_decomp::Placement;

    #[test]
    fn placement_arguments_parse_or_name_what_is_wrong() {
        assert_eq!(parse_placement("as-fitted"), Ok(Placement::AsFitted));
        assert_eq!(parse_placement("last:5"), Ok(Placement::LastSteps(5)));
        assert_eq!(
            parse_placement("before:3"),
            Ok(Placement::BeforeLastSteps(3))
        );
        for bad in ["last:0", "last:x", "before:", "first:2", "last", ""] {
            let err = parse_placement(bad).unwrap_err();
            assert!(err.contains('`'), "{bad}: {err}");
        }
    }
}
