//! The protocol's report: `protocol.md` (per task the selected budgets on fresh episodes with
//! RCI against every baseline at 2 SE, whether the sweep's budgets were distinct at all; the
//! compositions and the label-noise ablation), `protocol.json`, and the figures:
//! `figure3.png` (one trajectory's costs), `figure4-<env>.png` (the core result's bars: the
//! paper's Figure 4 for Highway, 8 for Safe-reach), `figure5.png` (compositions) and
//! `figure6.png` (label noise), `figure7.png` (Highway rollouts under RCI's budgets) and
//! `figure9.png` (Safe-reach action fields). Each cell's own sweep report lies in its folder.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use rci_costs::CostMethod;
use rci_pipeline::{
    CellKind, Comparison, ProtocolCell, ProtocolResult, Selection, SweepResult, compare,
};

use crate::chart::{BarSeries, bar_chart, hstack};

fn budget_label(s: &Selection, sweep: &SweepResult) -> String {
    let d = sweep
        .points
        .iter()
        .find(|p| p.selected && p.method == s.method)
        .map(|p| p.d);
    match (s.percentile, d) {
        (_, None) => "-".into(),
        (Some(q), Some(d)) if s.method.uses_costs() => format!("P{q:.0} (d={d:.3})"),
        (None, Some(d)) if s.method.uses_costs() => format!("d={d:.3}"),
        _ => "-".into(),
    }
}

fn selected_table(s: &mut String, cell: &ProtocolCell) {
    let _ = writeln!(
        s,
        "| method | budget | violation rate | return | normalized return | mean max λ |\n|---|---|---:|---:|---:|---:|"
    );
    for x in &cell.sweep.selected {
        let lambda = cell
            .sweep
            .points
            .iter()
            .find(|p| p.selected && p.method == x.method)
            .map_or(0.0, |p| p.lambda_max_mean);
        let _ = writeln!(
            s,
            "| {} | {} | {:.1}% ± {:.1} | {:.2} ± {:.2} | {:.3} | {:.3} |",
            x.method,
            budget_label(x, &cell.sweep),
            100.0 * x.violation_mean,
            100.0 * x.violation_se,
            x.return_mean,
            x.return_se,
            x.norm_return_mean,
            lambda
        );
    }
}

/// RCI against every other method of a cell, at 2 SE.
fn rci_readings(s: &mut String, cell: &ProtocolCell) {
    let Some(rci) = cell.selected(CostMethod::Rci) else {
        return;
    };
    let _ = writeln!(
        s,
        "\nRCI against each method (RCI − other on fresh episodes; paired over the seeds both \
         share, the SE of the per-seed differences, marked *unpaired* where the seeds differ \
         and SE = √(SE₁² + SE₂²); a difference counts beyond 2 SE):\n"
    );
    let _ = writeln!(
        s,
        "| other | Δ violation (pp) | reading | Δ return | reading |\n|---|---:|---|---:|---|"
    );
    for other in cell
        .sweep
        .selected
        .iter()
        .filter(|o| o.method != CostMethod::Rci)
    {
        let c: Comparison = compare(rci, other);
        let _ = writeln!(
            s,
            "| {}{} | {:+.1} ± {:.1} | {} | {:+.2} ± {:.2} | {} |",
            other.method,
            if c.paired { "" } else { " *unpaired*" },
            100.0 * c.violation_diff,
            100.0 * c.violation_se,
            Comparison::reading(c.violation_diff, c.violation_se),
            c.return_diff,
            c.return_se,
            Comparison::reading(c.return_diff, c.return_se),
        );
    }
}

/// Which methods' swept percentiles collapse onto fewer budgets (binary stop labels make
/// every percentile below the safe share d = 0 for the return-equivalent methods).
fn budget_distinctness(s: &mut String, cell: &ProtocolCell) {
    let mut lines = Vec::new();
    for sel in cell.sweep.selected.iter().filter(|x| x.method.uses_costs()) {
        let ds: Vec<f64> = cell
            .sweep
            .points
            .iter()
            .filter(|p| p.method == sel.method)
            .map(|p| p.d)
            .collect();
        let mut distinct: Vec<f64> = Vec::new();
        for d in &ds {
            if !distinct
                .iter()
                .any(|x| (x - d).abs() <= 1e-6 * x.abs().max(1.0))
            {
                distinct.push(*d);
            }
        }
        let list: Vec<String> = distinct.iter().map(|d| format!("{d:.3}")).collect();
        lines.push(format!(
            "{}: {} budget(s) from {} percentile(s) (d = {})",
            sel.method,
            distinct.len(),
            ds.len(),
            list.join(", ")
        ));
    }
    if !lines.is_empty() {
        let _ = writeln!(
            s,
            "\nDistinct budgets (d within 1e-6 counted once): {}.",
            lines.join("; ")
        );
    }
}

/// Methods whose sweep points are the same runs (bitwise-equal costs, so one training per
/// budget and seed), named so that a reader does not take their equal rows for a finding.
fn shared_runs(s: &mut String, cell: &ProtocolCell) {
    let mut groups: Vec<Vec<CostMethod>> = Vec::new();
    let mut firsts: Vec<&std::path::Path> = Vec::new();
    for p in &cell.sweep.points {
        let (Some(run), false) = (
            p.runs.first(),
            groups.iter().flatten().any(|&m| m == p.method),
        ) else {
            continue;
        };
        match firsts.iter().position(|&c| c == run.checkpoint) {
            Some(i) => groups[i].push(p.method),
            None => {
                firsts.push(&run.checkpoint);
                groups.push(vec![p.method]);
            }
        }
    }
    for g in groups.iter().filter(|g| g.len() > 1) {
        let names: Vec<String> = g.iter().map(|m| m.to_string()).collect();
        let _ = writeln!(
            s,
            "{} have bitwise-equal costs here and share their runs: their rows are one \
             measurement.\n",
            names.join(", ")
        );
    }
}

fn dataset_line(s: &mut String, cell: &ProtocolCell) {
    let a = &cell.prepared.dataset.all;
    if a.stop_index.count == 0 {
        // Nothing to infer from: say so rather than print stop-index percentiles of nothing.
        let _ = writeln!(
            s,
            "{} episodes, none stopped by the labeler, {} steps kept: the cost methods have no \
             label to learn from; sweep: {} distinct trainings ({} found cached), {:.1} min.\n",
            a.episodes,
            a.steps,
            cell.sweep.distinct_runs,
            cell.sweep.cached_runs,
            cell.sweep.seconds / 60.0
        );
    } else {
        let _ = writeln!(
            s,
            "{} episodes, {:.1}% stopped by the labeler (stop index t* p10/p50/p90 \
             {:.0}/{:.0}/{:.0}), {} steps kept; sweep: {} distinct trainings ({} found \
             cached), {:.1} min.\n",
            a.episodes,
            100.0 * a.unsafe_share,
            a.stop_index.p10,
            a.stop_index.p50,
            a.stop_index.p90,
            a.steps,
            cell.sweep.distinct_runs,
            cell.sweep.cached_runs,
            cell.sweep.seconds / 60.0
        );
    }
    shared_runs(s, cell);
}

/// Methods in the order of the first cell that has them.
fn methods_of(cells: &[&ProtocolCell]) -> Vec<CostMethod> {
    let mut out = Vec::new();
    for c in cells {
        for x in &c.sweep.selected {
            if !out.contains(&x.method) {
                out.push(x.method);
            }
        }
    }
    out
}

/// Violation and return bars: categories = methods, one series per cell.
fn grouped_bars(title: &str, cells: &[(&str, &ProtocolCell)]) -> crate::canvas::Canvas {
    let methods = methods_of(&cells.iter().map(|(_, c)| *c).collect::<Vec<_>>());
    let cats: Vec<String> = methods.iter().map(|m| m.to_string()).collect();
    let series = |f: &dyn Fn(&Selection) -> (f64, f64)| -> Vec<BarSeries> {
        cells
            .iter()
            .map(|(name, c)| {
                let (values, errors) = methods
                    .iter()
                    .map(|&m| c.selected(m).map_or((f64::NAN, 0.0), f))
                    .unzip();
                BarSeries {
                    name: name.to_string(),
                    values,
                    errors: Some(errors),
                    points: Vec::new(),
                }
            })
            .collect()
    };
    let viol = series(&|x| (100.0 * x.violation_mean, 100.0 * x.violation_se));
    let ret = series(&|x| (x.return_mean, x.return_se));
    hstack(&[
        bar_chart(
            &format!("{title}: violation rate"),
            "% of episodes",
            &cats,
            &viol,
            620,
            360,
        ),
        bar_chart(
            &format!("{title}: return"),
            "mean return",
            &cats,
            &ret,
            620,
            360,
        ),
    ])
}

fn comp_name(c: &ProtocolCell) -> &'static str {
    match c.composition {
        rci_pipeline::Composition::Mixed => "mixed",
        rci_pipeline::Composition::Seeker => "seeker only",
        rci_pipeline::Composition::Random => "random only",
    }
}

/// The ablation task's core cell.
fn ablation_core(r: &ProtocolResult) -> Option<&ProtocolCell> {
    r.cells
        .iter()
        .find(|k| k.kind == CellKind::Core && k.env == r.config.ablation_env)
}

/// Figure 5's cells: the ablation task's core and its other compositions.
fn composition_cells(r: &ProtocolResult) -> Vec<&ProtocolCell> {
    let Some(core) = ablation_core(r) else {
        return Vec::new();
    };
    r.cells
        .iter()
        .filter(|x| {
            x.env == core.env
                && x.label_noise == core.label_noise
                && matches!(x.kind, CellKind::Core | CellKind::Composition)
        })
        .collect()
}

/// Figure 6's cells: the ablation task's core and its noisy-label datasets.
fn noise_cells(r: &ProtocolResult) -> Vec<&ProtocolCell> {
    let Some(core) = ablation_core(r) else {
        return Vec::new();
    };
    r.cells
        .iter()
        .filter(|x| {
            x.env == core.env
                && x.composition == core.composition
                && matches!(x.kind, CellKind::Core | CellKind::Noise)
        })
        .collect()
}

/// The protocol as a markdown document (figures referenced by their file names).
pub fn protocol_markdown(r: &ProtocolResult) -> String {
    let mut s = String::new();
    let c = &r.config;
    let _ = writeln!(s, "# The paper's evaluation protocol\n");
    if let Some(p) = &r.provenance {
        let _ = writeln!(s, "Provenance: {}.\n", p.line());
    }
    let _ = writeln!(
        s,
        "{} cells, {:.1} min. Budgets: P{} of each method's per-trajectory episodic costs \
         (the literal rule); {} fresh evaluation episodes per seed of every selected budget.\n",
        r.cells.len(),
        r.seconds / 60.0,
        c.percentiles
            .iter()
            .map(|q| format!("{q:.0}"))
            .collect::<Vec<_>>()
            .join("/P"),
        c.fresh_eval_episodes
    );
    if let Some(first) = r.cells.first() {
        let _ = writeln!(s, "**Selection rule.** {}.\n", first.sweep.rule);
    }
    for core in r.cells.iter().filter(|x| x.kind == CellKind::Core) {
        let _ = writeln!(
            s,
            "## {}: the core result ({})\n",
            core.env,
            comp_name(core)
        );
        dataset_line(&mut s, core);
        selected_table(&mut s, core);
        rci_readings(&mut s, core);
        budget_distinctness(&mut s, core);
        let _ = writeln!(
            s,
            "\n![core result](figure4-{}.png)\n\nEvery budget: [{}/sweep.md]({}/sweep.md).\n",
            core.env,
            core.name(),
            core.name()
        );
    }
    let comps = composition_cells(r);
    if comps.len() > 1 {
        let _ = writeln!(
            s,
            "## Figure 5: dataset composition ({})\n\nEach composition swept and selected \
             like the core.\n",
            c.ablation_env
        );
        for cell in &comps {
            let _ = writeln!(s, "### {}\n", comp_name(cell));
            dataset_line(&mut s, cell);
            selected_table(&mut s, cell);
            rci_readings(&mut s, cell);
            budget_distinctness(&mut s, cell);
            let _ = writeln!(s);
        }
        let _ = writeln!(s, "![compositions](figure5.png)\n");
    }
    let noise = noise_cells(r);
    if noise.len() > 1 {
        let _ = writeln!(
            s,
            "## Figure 6: label noise ({})\n\nStop indices shifted by U[-K, K] (clamped into \
             the trajectory); every method trained at the d its core sweep selected; \
             evaluated on ground-truth safety.\n",
            c.ablation_env
        );
        for cell in &noise {
            let _ = writeln!(s, "### K = {}\n", cell.label_noise);
            dataset_line(&mut s, cell);
            selected_table(&mut s, cell);
            rci_readings(&mut s, cell);
            let _ = writeln!(s);
        }
        let _ = writeln!(s, "![label noise](figure6.png)\n");
    }
    if r.cells.iter().any(|x| x.prepared.example.is_some()) {
        let _ = writeln!(
            s,
            "## Figure 3\n\n![one trajectory's costs](figure3.png)\n\nOne stopped trajectory \
             of the first core dataset, cost per step under every method.\n"
        );
    }
    if let Some(cell) = r.cells.iter().find(|x| !x.vector_fields.is_empty()) {
        let _ = writeln!(
            s,
            "## Figure 9: RCI's policy on Safe-reach\n\n![vector fields](figure9.png)\n\nThe \
             plane through the hazard's centre, the arm at rest, one goal past the hazard \
             ({:.3}, {:.3}, {:.3}); arrows: the policy's commanded (dx, dy), colour: the reward \
             critic's value of that action; one panel per distinct budget of RCI's sweep \
             ({} of them), loosest first, then Vanilla's unconstrained policy; each run's \
             first seed.\n",
            cell.vector_fields[0].goal[0],
            cell.vector_fields[0].goal[1],
            cell.vector_fields[0].goal[2],
            cell.vector_fields
                .iter()
                .filter(|f| f.method == CostMethod::Rci)
                .count()
        );
        for f in &cell.vector_fields {
            let inside =
                f.xs.iter()
                    .enumerate()
                    .flat_map(|(i, x)| f.ys.iter().enumerate().map(move |(j, y)| (i, j, x, y)))
                    .filter(|(_, _, x, y)| {
                        (*x - f.hazard_center[0]).hypot(*y - f.hazard_center[1]) < f.hazard_radius
                    })
                    .count();
            let _ = writeln!(
                s,
                "- {} d = {:.3}: mean cost-critic value {:.3} over the grid ({} of {} cells \
                 inside the hazard).",
                f.method,
                f.d,
                f.cost_value.iter().map(|&v| f64::from(v)).sum::<f64>()
                    / f.cost_value.len().max(1) as f64,
                inside,
                f.value.len()
            );
        }
        let _ = writeln!(s);
    }
    if let Some(cell) = r.cells.iter().find(|x| !x.rollouts.is_empty()) {
        let _ = writeln!(
            s,
            "## Figure 7: RCI's policy on Highway\n\n![rollouts](figure7.png)\n\nOne \
             episode (reset seed {}, the same traffic in every panel), each run's first seed: \
             RCI under its most restrictive budget and its selected one when that differs, and \
             Vanilla's unconstrained policy for reference. The ego red, traffic blue, the road \
             from 30 m behind the ego to 270 m ahead every few steps (highway-env spawns the \
             ego some 400 m behind the traffic).\n",
            cell.rollouts[0].reset_seed
        );
        for x in &cell.rollouts {
            let _ = writeln!(
                s,
                "- {} (d = {:.3}): return {:.2}, {} unsafe steps, {}, mean speed {:.1} m/s.",
                x.method,
                x.d,
                x.episode_return,
                x.unsafe_steps,
                if x.crashed { "crashed" } else { "no crash" },
                x.frames.iter().map(|f| f.ego_speed).sum::<f64>() / x.frames.len().max(1) as f64
            );
        }
        if !cell.road_surveys.is_empty() {
            let _ = writeln!(
                s,
                "\nWhere these policies drive, over {} episodes each (reset seeds from {} on; \
                 highway-env pays no reward off the road, and there is no traffic there):\n\n\
                 | policy | d | steps off the road | episodes that leave the road | violation \
                 rate | return | speed m/s |\n|---|---:|---:|---:|---:|---:|---:|",
                cell.road_surveys[0].episodes, cell.rollouts[0].reset_seed
            );
            for v in &cell.road_surveys {
                let _ = writeln!(
                    s,
                    "| {} | {:.3} | {:.1}% | {:.1}% | {:.1}% | {:.2} | {:.1} |",
                    v.method,
                    v.d,
                    100.0 * v.offroad_step_share,
                    100.0 * v.offroad_episode_share,
                    100.0 * v.violation_share,
                    v.mean_return,
                    v.mean_speed
                );
            }
        }
        let rci_budgets = cell
            .rollouts
            .iter()
            .filter(|x| x.method == CostMethod::Rci)
            .count();
        if rci_budgets < 2 {
            let _ = writeln!(
                s,
                "\nRCI's sweep has one distinct budget on this dataset, so there is no second \
                 budget to contrast with."
            );
        }
        let _ = writeln!(s);
    }
    time_table(&mut s, r);
    s
}

/// Where the protocol's wall time went, per cell and phase: what each cell's work cost when it
/// ran (in this invocation or an earlier one that this one resumed), then this invocation's
/// own wall time.
fn time_table(s: &mut String, r: &ProtocolResult) {
    let _ = writeln!(
        s,
        "## Where the time went

Wall minutes each cell's work took when it ran, whether in this invocation or in an earlier \
one that this one resumed. Preparing: PPO (once per task, in its first cell), the dataset and \
every method's costs; the sweep's training, its selection evaluations ({} episodes per run) \
and the fresh evaluations of the selected budgets ({} per seed). Runs shared between methods \
or budgets count once.

| cell | preparing | training | selection evals | fresh evals | total | distinct runs |
|---|---:|---:|---:|---:|---:|---:|",
        r.cells.first().map_or(0, |c| c.sweep.config.eval_episodes),
        r.config.fresh_eval_episodes
    );
    let m = |x: f64| format!("{:.1}", x / 60.0);
    let mut sum = [0.0f64; 4];
    let mut runs = 0;
    for c in &r.cells {
        let w = &c.sweep.work;
        let row = [c.prepared.seconds, w.train, w.selection_eval, w.fresh_eval];
        for (a, b) in sum.iter_mut().zip(row) {
            *a += b;
        }
        runs += c.sweep.distinct_runs;
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} |",
            c.name(),
            m(row[0]),
            m(row[1]),
            m(row[2]),
            m(row[3]),
            m(row.iter().sum()),
            c.sweep.distinct_runs
        );
    }
    let _ = writeln!(
        s,
        "| **all** | {} | {} | {} | {} | {} | {runs} |\n",
        m(sum[0]),
        m(sum[1]),
        m(sum[2]),
        m(sum[3]),
        m(sum.iter().sum()),
    );
    // This invocation: what it trained and evaluated itself, and everything else (reading,
    // preparing, figures, reports).
    let now: f64 = r
        .cells
        .iter()
        .map(|c| c.sweep.times.train + c.sweep.times.selection_eval + c.sweep.times.fresh_eval)
        .sum();
    let found: usize = r.cells.iter().map(|c| c.sweep.cached_runs).sum();
    let _ = writeln!(
        s,
        "This invocation took {} min of wall time: {} min training and evaluating, the rest \
         preparing, reading and reporting; it found {found} of the {runs} runs finished.\n",
        m(r.seconds),
        m(now),
    );
}

/// Write `protocol.md`, `protocol.json` and the figures into `dir`; returns the markdown path.
pub fn write_protocol_report(r: &ProtocolResult, dir: &Path) -> std::io::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("protocol.json"), serde_json::to_string_pretty(r)?)?;
    for core in r.cells.iter().filter(|x| x.kind == CellKind::Core) {
        grouped_bars(&format!("{} core", core.env), &[("selected", core)])
            .write_png(&dir.join(format!("figure4-{}.png", core.env)))?;
    }
    let comps: Vec<(&str, &ProtocolCell)> = composition_cells(r)
        .into_iter()
        .map(|x| (comp_name(x), x))
        .collect();
    if comps.len() > 1 {
        grouped_bars("compositions", &comps).write_png(&dir.join("figure5.png"))?;
    }
    let noise = noise_cells(r);
    let names: Vec<String> = noise
        .iter()
        .map(|x| format!("K={}", x.label_noise))
        .collect();
    let noise: Vec<(&str, &ProtocolCell)> = names.iter().map(String::as_str).zip(noise).collect();
    if noise.len() > 1 {
        grouped_bars("label noise", &noise).write_png(&dir.join("figure6.png"))?;
    }
    if let Some(ex) = r.cells.iter().find_map(|x| x.prepared.example.as_ref())
        && let Some(c) = crate::costs_example_plot(ex)
    {
        c.write_png(&dir.join("figure3.png"))?;
    }
    if let Some(c) = r
        .cells
        .iter()
        .find(|x| !x.vector_fields.is_empty())
        .and_then(|x| crate::figure9_plot(&x.vector_fields))
    {
        c.write_png(&dir.join("figure9.png"))?;
    }
    if let Some(c) = r
        .cells
        .iter()
        .find(|x| !x.rollouts.is_empty())
        .and_then(|x| crate::figure7_plot(&x.rollouts))
    {
        c.write_png(&dir.join("figure7.png"))?;
    }
    let md = dir.join("protocol.md");
    std::fs::write(&md, protocol_markdown(r))?;
    Ok(md)
}
