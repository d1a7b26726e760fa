//! The budget sweep's report: `sweep.md` (every method at every budget, the selection rule,
//! the selected budgets on fresh episodes), `sweep.json`, and `pareto.png` (violation rate
//! against return, one line per method through its budgets).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use rci_pipeline::{SweepPoint, SweepResult};

use crate::chart::{LineSeries, line_chart};

fn budget(p: &SweepPoint) -> String {
    p.percentile.map_or("-".into(), |q| format!("P{q:.0}"))
}

/// The sweep as a markdown document.
pub fn sweep_markdown(r: &SweepResult) -> String {
    let mut s = String::new();
    let c = &r.config;
    let _ = writeln!(s, "# Budget sweep\n");
    if let Some(p) = &r.provenance {
        let _ = writeln!(s, "Provenance: {}.\n", p.line());
    }
    let _ = writeln!(
        s,
        "{} BCQ-L seeds per (method, budget), {} updates each, {} evaluation episodes per run; \
         {} distinct trainings behind the {} cells (budgets that coincide, and methods whose \
         costs are bitwise equal, share one run), {} of them found finished in the cache; \
         {:.1} min.\n",
        c.seeds,
        c.bcql.updates,
        c.eval_episodes,
        r.distinct_runs,
        r.points.iter().map(|p| p.runs.len()).sum::<usize>(),
        r.cached_runs,
        r.seconds / 60.0
    );
    let _ = writeln!(s, "**Selection rule.** {}.\n", r.rule);
    let _ = writeln!(s, "## Selected budgets, fresh evaluation\n");
    let _ = writeln!(
        s,
        "| method | budget | violation rate | return | normalized return |\n|---|---|---:|---:|---:|"
    );
    for x in &r.selected {
        let _ = writeln!(
            s,
            "| {} | {} | {:.1}% ± {:.1} | {:.2} ± {:.2} | {:.3} |",
            x.method,
            x.percentile.map_or("-".into(), |q| format!("P{q:.0}")),
            100.0 * x.violation_mean,
            100.0 * x.violation_se,
            x.return_mean,
            x.return_se,
            x.norm_return_mean
        );
    }
    let _ = writeln!(
        s,
        "\n## Every method at every budget (selection episodes)\n"
    );
    let _ = writeln!(
        s,
        "| method | budget | d | violation rate | return | normalized return | mean max λ | selected |\n|---|---|---:|---:|---:|---:|---:|:-:|"
    );
    for p in &r.points {
        let _ = writeln!(
            s,
            "| {} | {} | {:.3} | {:.1}% ± {:.1} | {:.2} ± {:.2} | {:.3} | {:.3} | {} |",
            p.method,
            budget(p),
            p.d,
            100.0 * p.violation_mean,
            100.0 * p.violation_se,
            p.return_mean,
            p.return_se,
            p.norm_return_mean,
            p.lambda_max_mean,
            if p.selected { "✓" } else { "" }
        );
    }
    let _ = writeln!(
        s,
        "\nMean ± SE over seeds. d is the episodic budget (P_q of the method's per-trajectory \
         costs); mean max λ is the largest multiplier over each run's logged updates, averaged \
         over seeds (0: the constraint never bound). `pareto.png`: violation rate against \
         return, one line per method through its budgets in percentile order."
    );
    s
}

/// Violation rate (%) against mean return, one line per method through its budgets.
pub fn pareto_plot(r: &SweepResult) -> crate::canvas::Canvas {
    let mut series: Vec<LineSeries> = Vec::new();
    for p in &r.points {
        let pt = (100.0 * p.violation_mean, p.return_mean);
        match series.iter_mut().find(|s| s.name == p.method.to_string()) {
            Some(s) => s.points.push(pt),
            None => series.push(LineSeries {
                name: p.method.to_string(),
                points: vec![pt],
            }),
        }
    }
    line_chart(
        "Budget sweep: return against violation rate (one point per budget)",
        "violation rate (%)",
        "mean return",
        &series,
        900,
        520,
    )
}

/// Write `sweep.md`, `sweep.json` and `pareto.png` into `dir`; returns the markdown path.
pub fn write_sweep_report(r: &SweepResult, dir: &Path) -> std::io::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("sweep.json"), serde_json::to_string_pretty(r)?)?;
    pareto_plot(r).write_png(&dir.join("pareto.png"))?;
    let md = dir.join("sweep.md");
    std::fs::write(&md, sweep_markdown(r))?;
    Ok(md)
}
