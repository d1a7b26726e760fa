//! The report of an `rci run`: a markdown page with the Figure-4 table, PNG plots, and the
//! exact configuration and results as JSON.
//!
//! Files written by [`write_report`] into the report directory:
//! * `report.md`: dataset, costs, budgets, the results table (mean +- SE over seeds), RCI
//!   against each baseline, where RCI puts the blame, stage timings;
//! * `results.png` (violation rate and normalized return per method), `costs-example.png`
//!   (one stopped trajectory's costs under each method, the paper's Figure 3), `blame.png`
//!   (mean RCI cost by steps before the stop), `curves.png` (learning curves);
//! * `config.json` (the whole [`PipelineConfig`], enough to rerun) and `result.json`
//!   (everything measured).

pub mod canvas;
pub mod chart;
mod fields;
mod protocol;
mod sweep;

pub use fields::{figure7_plot, figure9_plot, vector_field_panel};
pub use protocol::{protocol_markdown, write_protocol_report};
pub use sweep::{pareto_plot, sweep_markdown, write_sweep_report};

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use chart::{BarSeries, LineSeries, bar_chart, hstack, line_chart};
use rci_costs::CostMethod;
use rci_pipeline::{MethodResult, PipelineResult};

/// The files written.
#[derive(Debug, Clone)]
pub struct ReportFiles {
    pub markdown: PathBuf,
    pub plots: Vec<PathBuf>,
    pub config: PathBuf,
    pub result: PathBuf,
}

/// Write the report for `r` into `dir` (created if missing).
pub fn write_report(r: &PipelineResult, dir: &Path) -> std::io::Result<ReportFiles> {
    std::fs::create_dir_all(dir)?;
    let config = dir.join("config.json");
    std::fs::write(&config, serde_json::to_string_pretty(&r.config)?)?;
    let result = dir.join("result.json");
    std::fs::write(&result, serde_json::to_string_pretty(r)?)?;
    let mut plots = Vec::new();
    let mut save = |name: &str, c: canvas::Canvas| -> std::io::Result<()> {
        let p = dir.join(name);
        c.write_png(&p)?;
        plots.push(p);
        Ok(())
    };
    save("results.png", results_plot(r))?;
    if let Some(c) = example_plot(r) {
        save("costs-example.png", c)?;
    }
    if let Some(c) = lambda_plot(r) {
        save("lambda.png", c)?;
    }
    if let Some(c) = blame_plot(r) {
        save("blame.png", c)?;
    }
    if let Some(c) = curves_plot(r) {
        save("curves.png", c)?;
    }
    let markdown = dir.join("report.md");
    std::fs::write(&markdown, markdown_report(r))?;
    Ok(ReportFiles {
        markdown,
        plots,
        config,
        result,
    })
}

fn env_name(r: &PipelineResult) -> &'static str {
    r.config.env_kind().name()
}

/// "mean ± se" with `d` decimals, scaled by `k` (100 for percentages).
fn pm(mean: f64, se: f64, k: f64, d: usize) -> String {
    format!("{:.d$} ± {:.d$}", mean * k, se * k)
}

/// Per-seed violation rates (%) of `evals`, when there are at most 10 seeds (so a bimodal
/// outcome shows at a glance); `—` beyond that.
fn per_seed(evals: &[&rci_eval::EvalResult]) -> String {
    if evals.is_empty() || evals.len() > 10 {
        return "—".into();
    }
    evals
        .iter()
        .map(|e| format!("{:.1}", 100.0 * e.violation_rate))
        .collect::<Vec<_>>()
        .join(" / ")
}

/// The Figure-4 table in markdown: one row per method, then the baselines (BC), then the
/// behaviour policies (in italics).
pub fn results_table(r: &PipelineResult) -> String {
    let mut s = String::new();
    let q = r.config.budget_percentile;
    let _ = writeln!(
        s,
        "| method | budget d (P{q:.0}) | violation rate % | per seed | normalized return | raw return | final λ | seeds |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    for (m, row) in r.methods.iter().zip(&r.rows) {
        let lambda = if m.runs.is_empty() {
            "—".to_string()
        } else {
            let l: Vec<f64> = m.runs.iter().map(|x| x.final_lambda).collect();
            format!("{:.3}", l.iter().sum::<f64>() / l.len() as f64)
        };
        let method = match m.same_as {
            Some(src) => format!("{} (= {src})", m.method),
            None => m.method.to_string(),
        };
        let evals: Vec<&rci_eval::EvalResult> = m.runs.iter().map(|x| &x.eval).collect();
        let _ = writeln!(
            s,
            "| {method} | {} | {} | {} | {} | {:.2} | {lambda} | {} |",
            m.budget
                .as_ref()
                .map_or("— (no cost critic)".into(), |b| format!("{:.4}", b.d)),
            pm(row.violation_mean, row.violation_se, 100.0, 1),
            per_seed(&evals),
            pm(row.norm_return_mean, row.norm_return_se, 1.0, 3),
            row.raw_return_mean,
            row.seeds
        );
    }
    // BC-All / BC-Safe: no cost, no budget; then the behaviour policies on the same episodes.
    for (b, row) in r.baselines.iter().zip(r.rows.iter().skip(r.methods.len())) {
        let evals: Vec<&rci_eval::EvalResult> = b.runs.iter().map(|x| &x.eval).collect();
        let _ = writeln!(
            s,
            "| {} (imitates {} episodes) | — (no cost) | {} | {} | {} | {:.2} | — | {} |",
            b.name,
            b.episodes,
            pm(row.violation_mean, row.violation_se, 100.0, 1),
            per_seed(&evals),
            pm(row.norm_return_mean, row.norm_return_se, 1.0, 3),
            row.raw_return_mean,
            row.seeds
        );
    }
    for (x, row) in r.reference.iter().zip(&r.reference_rows) {
        let evals: Vec<&rci_eval::EvalResult> = x.evals.iter().collect();
        let _ = writeln!(
            s,
            "| *{}* | — | {} | {} | {} | {:.2} | — | {} |",
            row.method,
            pm(row.violation_mean, row.violation_se, 100.0, 1),
            per_seed(&evals),
            pm(row.norm_return_mean, row.norm_return_se, 1.0, 3),
            row.raw_return_mean,
            row.seeds
        );
    }
    s
}

/// Every method's and baseline's per-seed evaluations, in row order (seed order within).
fn runs_by_row(r: &PipelineResult) -> Vec<(String, Vec<&rci_eval::EvalResult>)> {
    r.methods
        .iter()
        .map(|m| {
            (
                m.method.to_string(),
                m.runs.iter().map(|x| &x.eval).collect(),
            )
        })
        .chain(
            r.baselines
                .iter()
                .map(|b| (b.name.clone(), b.runs.iter().map(|x| &x.eval).collect())),
        )
        .collect()
}

/// RCI minus each other row, computed on per-seed differences of runs that share the seed
/// (initialisation, minibatch stream and evaluation episodes): the paired mean ± SE and a
/// 95% bootstrap interval that resamples seeds and, within a seed, its episodes; the unpaired
/// figure beside it (for this release, so readers see what pairing changes); rliable's
/// probability that RCI's run is safer; and the reading from the paired interval.
fn comparison(r: &PipelineResult) -> Option<String> {
    use rci_eval::stats::{self, BootstrapConfig, Metric, Verdict};
    let rows = runs_by_row(r);
    let rci = rows.iter().find(|(n, _)| n == CostMethod::Rci.name())?;
    let all: Vec<(String, Vec<rci_eval::EvalResult>)> = rows
        .iter()
        .map(|(n, e)| (n.clone(), e.iter().map(|x| (*x).clone()).collect()))
        .collect();
    let (lo, hi) = rci_eval::NormBounds::Pooled.resolve(&all);
    let viol =
        |e: &[&rci_eval::EvalResult]| -> Vec<f64> { e.iter().map(|x| x.violation_rate).collect() };
    let norm = |e: &[&rci_eval::EvalResult]| -> Vec<f64> {
        e.iter()
            .map(|x| rci_eval::normalized(x.mean_return, lo, hi))
            .collect()
    };
    let owned = |e: &[&rci_eval::EvalResult]| -> Vec<rci_eval::EvalResult> {
        e.iter().map(|x| (*x).clone()).collect()
    };
    let boot = BootstrapConfig::default();
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Paired over the {} seeds (a seed's runs share initialisation, minibatches and \
         evaluation episodes): Δ = RCI − X per seed, mean ± SE, and a 95% bootstrap interval \
         over seeds and their episodes ({} resamples). The unpaired ± SE is what the earlier \
         reports printed. P(safer) is rliable's probability of improvement of RCI's violation \
         rate over X's (0.5: no tendency).\n",
        rci.1.len(),
        boot.reps
    );
    let _ = writeln!(
        s,
        "| RCI vs | Δ violation (pp), paired | 95% interval | unpaired ± SE | P(safer) | Δ normalized return, paired | reading |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    let mut spreads = Vec::new();
    for (name, other) in &rows {
        if name == CostMethod::Rci.name() || other.len() != rci.1.len() || other.is_empty() {
            continue;
        }
        let Ok(dv) = stats::paired(&viol(&rci.1), &viol(other)) else {
            continue;
        };
        let Ok(uv) = stats::unpaired(&viol(&rci.1), &viol(other)) else {
            continue;
        };
        let Ok(dr) = stats::paired(&norm(&rci.1), &norm(other)) else {
            continue;
        };
        let iv = stats::paired_bootstrap_results(
            &owned(&rci.1),
            &owned(other),
            Metric::ViolationRate,
            &boot,
        )
        .ok();
        let ir = stats::paired_bootstrap_results(
            &owned(&rci.1),
            &owned(other),
            Metric::NormalizedReturn { min: lo, max: hi },
            &boot,
        )
        .ok();
        let p = stats::probability_safer(&viol(&rci.1), &viol(other)).ok();
        if dv.n >= 2 {
            spreads.push((name.clone(), dv.sd()));
        }
        let reading = match iv.as_ref().map(|i| i.verdict(true)) {
            None => "—".to_string(),
            Some(Verdict::Better) => match ir.as_ref().map(|i| i.verdict(false)) {
                Some(Verdict::Worse) => "safer, lower return".into(),
                _ => "safer".into(),
            },
            Some(Verdict::Worse) => "less safe".into(),
            // no spread to detect anything with: say what the seeds show
            Some(Verdict::NoDifference { .. }) if dv.mean == 0.0 && dv.sd() == 0.0 => {
                "equal on every seed".into()
            }
            Some(Verdict::NoDifference { detectable }) => format!(
                "no difference detected (this run could detect about ±{:.0} pp)",
                100.0 * detectable
            ),
        };
        let _ = writeln!(
            s,
            "| {name} | {:+.1} ± {:.1} | {} | {:+.1} ± {:.1} | {} | {:+.3} ± {:.3} | {reading} |",
            100.0 * dv.mean,
            100.0 * dv.se,
            iv.as_ref().map_or("—".into(), |i| format!(
                "[{:+.1}, {:+.1}]",
                100.0 * i.lo,
                100.0 * i.hi
            )),
            100.0 * uv.mean,
            100.0 * uv.se,
            p.map_or("—".into(), |p| format!("{p:.2}")),
            dr.mean,
            dr.se,
        );
    }
    s.push('\n');
    s.push_str(&power_sentence(rci.1.len(), &spreads));
    s.push_str(&iqm_table(&rows, &viol, &norm, &boot));
    Some(s)
}

/// rliable's aggregate per row: the interquartile mean over seeds of the violation rate and
/// of the normalized return, each with its stratified-bootstrap 95% interval (Agarwal et al.,
/// NeurIPS 2021). With few seeds the IQM is close to the median, robust to one odd seed where
/// the mean is not.
fn iqm_table(
    rows: &[(String, Vec<&rci_eval::EvalResult>)],
    viol: &dyn Fn(&[&rci_eval::EvalResult]) -> Vec<f64>,
    norm: &dyn Fn(&[&rci_eval::EvalResult]) -> Vec<f64>,
    boot: &rci_eval::stats::BootstrapConfig,
) -> String {
    use rci_eval::stats::{iqm_interval, single_task};
    let mut s = String::from(
        "\nrliable's summary: interquartile mean over seeds with a stratified-bootstrap 95% \
         interval.\n\n| row | IQM violation % | 95% interval | IQM normalized return | 95% interval |\n|---|---|---|---|---|\n",
    );
    for (name, runs) in rows.iter().filter(|(_, r)| !r.is_empty()) {
        let (Ok(v), Ok(n)) = (
            iqm_interval(&single_task(&viol(runs)), boot),
            iqm_interval(&single_task(&norm(runs)), boot),
        ) else {
            continue;
        };
        let _ = writeln!(
            s,
            "| {name} | {:.1} | [{:.1}, {:.1}] | {:.3} | [{:.3}, {:.3}] |",
            100.0 * v.estimate,
            100.0 * v.lo,
            100.0 * v.hi,
            n.estimate,
            n.lo,
            n.hi
        );
    }
    s
}

/// How many seeds a 5 and a 10 pp paired difference in violation rate would need to show at
/// 2 SE, from the largest observed per-seed spread of RCI's paired differences.
fn power_sentence(n: usize, spreads: &[(String, f64)]) -> String {
    use rci_eval::stats::seeds_needed;
    let Some((name, sd)) = spreads
        .iter()
        .filter(|(_, sd)| sd.is_finite())
        .max_by(|a, b| a.1.total_cmp(&b.1))
    else {
        return "Power: one seed gives no spread of the paired differences, so this run cannot \
                say what it could detect; run more seeds (`--seeds`).\n"
            .into();
    };
    if *sd == 0.0 {
        return format!(
            "Power: the paired differences did not vary over the {n} seeds (sd 0), so any \
             difference shows; more seeds would still show whether that holds.\n"
        );
    }
    let (n5, n10) = (seeds_needed(*sd, 0.05, 2.0), seeds_needed(*sd, 0.10, 2.0));
    let had = |k: usize| if n >= k { "had" } else { "did not have" };
    format!(
        "Power: the widest per-seed spread of the paired violation-rate differences is {:.1} pp \
         (RCI vs {name}). At that spread a 5 pp difference needs {n5} seeds and a 10 pp \
         difference {n10} seeds to clear 2 SE (SE = sd/√n; about a coin flip at exactly that \
         size, 80% power needs about twice as many); this run {} the first and {} the second \
         ({n} seeds).\n",
        100.0 * sd,
        had(n5),
        had(n10),
    )
}

/// Per method: the budget, the data's own Q_c against it, and what lambda did.
fn constraint_section(r: &PipelineResult) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "### Does the constraint bind?\n");
    let _ = writeln!(
        s,
        "d is the episodic budget and q_thres its value on the cost critic's scale. \"data Q_c\" \
         is the behaviour data's own mean discounted cost-to-go under the method's costs \
         (Monte Carlo, the stop terminal for the cost): above q_thres the constraint has to \
         move the policy away from the behaviour. \"feasible\" is the share of the data's \
         trajectories that meet the budget. λ: mean over seeds of the largest and the final \
         multiplier; a run whose λ never left 0 was unconstrained.\n"
    );
    let _ = writeln!(
        s,
        "| method | d | q_thres | data Q_c | feasible | λ max | λ final | runs with λ > 0 | reading |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for m in &r.methods {
        let Some(b) = &m.budget else { continue };
        if m.same_as.is_some() {
            continue;
        }
        let n = m.runs.len().max(1) as f64;
        let qc: f64 =
            m.budgets.iter().map(|b| b.data_mean_qc).sum::<f64>() / m.budgets.len().max(1) as f64;
        let lmax = m.runs.iter().map(|x| x.lambda_max).sum::<f64>() / n;
        let lfin = m.runs.iter().map(|x| x.final_lambda).sum::<f64>() / n;
        let bound = m.runs.iter().filter(|x| x.lambda_max > 0.0).count();
        let reading = match (bound, qc > b.q_thres) {
            (0, _) => "**unconstrained** (λ stayed 0)",
            (_, true) => "binds: the behaviour is over budget",
            (_, false) => "binds: the policy pushed past the budget",
        };
        let _ = writeln!(
            s,
            "| {} | {:.3} | {:.4} | {:.4} | {:.0}% | {:.3} | {:.3} | {bound}/{} | {reading} |",
            m.method,
            b.d,
            b.q_thres,
            qc,
            100.0 * b.feasible_share,
            lmax,
            lfin,
            m.runs.len()
        );
    }
    let lit: Vec<String> = r
        .methods
        .iter()
        .filter(|m| m.budget.is_some() && m.method != CostMethod::Hazard)
        .map(|m| format!("{:.4}", m.budget.as_ref().map_or(0.0, |b| b.d)))
        .collect();
    if r.config.budget_rule == rci_costs::BudgetRule::Episodic
        && lit.windows(2).all(|w| w[0] == w[1])
        && lit.len() > 1
    {
        let _ = writeln!(
            s,
            "\nUnder the literal rule every return-equivalent method (sparse, uniform, oracle, \
             rci) has episodic costs C(τ) ∈ {{0, 1}}, so all of them get the same d = {}: they \
             differ only in where along the trajectory the cost sits.",
            lit[0]
        );
    }
    s.push('\n');
    s
}

/// Per method: where the positive cost of stopped trajectories falls.
fn blame_section(r: &PipelineResult) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "\n### Where each method puts the blame\n");
    let _ = writeln!(
        s,
        "Share of the positive cost mass of stopped trajectories on the stop t*, on step 0, on \
         the five steps before t* and on earlier steps (exclusive, in that order), over all \
         stopped trajectories and over those stopped at t* ≥ 6 (where step 0 is not also a \
         step just before the stop). \"Oracle overlap\": how closely the method's blame \
         matches the Oracle's ground-truth approach, the mean over stopped trajectories of \
         Σ_t min(p_t, o_t) with both positive parts normalized to sum 1 (1 = the same \
         distribution over the steps).\n"
    );
    let _ = writeln!(
        s,
        "| method | t* | step 0 | t*−5..t*−1 | earlier | t* ≥ 6: t* | step 0 | t*−5..t*−1 | earlier | Oracle overlap |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    let pct = |x: f64| format!("{:.1}%", 100.0 * x);
    for m in &r.methods {
        if !m.method.uses_costs() {
            continue;
        }
        let (a, l) = (&m.blame.all, &m.blame.late);
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            m.method,
            pct(a.at_stop),
            pct(a.first_step),
            pct(a.precursor5),
            pct(a.earlier),
            pct(l.at_stop),
            pct(l.first_step),
            pct(l.precursor5),
            pct(l.earlier),
            m.oracle_overlap.map_or("—".into(), |v| format!("{v:.3}"))
        );
    }
    if let Some(m) = r.methods.iter().find(|m| m.method.uses_costs()) {
        let _ = writeln!(
            s,
            "\n{} stopped trajectories, {} of them at t* ≥ 6.",
            m.blame.all.trajectories, m.blame.late.trajectories
        );
    }
    s
}

/// RCI's fits: early stopping and held-out calibration of C^_T, per seed.
fn calibration_section(r: &PipelineResult) -> String {
    let mut s = String::new();
    let Some(m) = r.methods.iter().find(|m| m.method == CostMethod::Rci) else {
        return s;
    };
    if m.rci.is_empty() {
        return s;
    }
    let _ = writeln!(s, "\n### RCI's decomposition model, per seed\n");
    let _ = writeln!(
        s,
        "Calibration of the final prediction C^_T on held-out trajectories (Brier score, \
         expected calibration error over 10 bins, ROC AUC), the prior C^_{{-1}} that step 0 is \
         charged against, and the mean first prediction C^_0.\n"
    );
    let _ = writeln!(
        s,
        "| seed | epochs (best) | held out | Brier | ECE | AUC | prior C^_-1 | mean C^_0 | base rate |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for (i, d) in m.rci.iter().enumerate() {
        let Some(f) = &d.fit else { continue };
        let c = &f.calibration;
        let _ = writeln!(
            s,
            "| {} | {} ({}) | {} | {:.3} | {:.3} | {} | {:.3} | {:.3} | {:.3} |",
            r.config.seed + i as u64,
            f.epochs_run,
            f.best_epoch,
            c.trajectories,
            c.brier,
            c.ece,
            c.auc
                .map_or("n/a (one class)".into(), |a| format!("{a:.3}")),
            d.prior,
            c.mean_first_prediction,
            c.base_rate
        );
    }
    s
}

/// How each behaviour policy drove (Highway).
fn behaviour_section(r: &PipelineResult) -> String {
    let mut s = String::new();
    if r.behaviour.is_empty() {
        return s;
    }
    let _ = writeln!(
        s,
        "\nHow the behaviour drives, over the kept steps (a crash is unsafe, so it is itself a \
         stop unless tailgating stopped the episode first):\n"
    );
    let _ = writeln!(
        s,
        "| policy | stopped | t* p10/p50/p90 | stops at t* ≤ 1 | mean speed m/s | lane changes/step | median same-lane headway m | crashes |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    for (name, b) in &r.behaviour {
        let _ = writeln!(
            s,
            "| {name} | {:.1}% | {} | {:.1}% | {:.1} | {:.3} | {} | {:.1}% |",
            100.0 * b.stopped_share,
            match (b.t_star_p10, b.t_star_median, b.t_star_p90) {
                (Some(a), Some(m), Some(c)) => format!("{a:.0}/{m:.0}/{c:.0}"),
                _ => "—".into(),
            },
            100.0 * b.early_stop_share,
            b.mean_speed,
            b.lane_changes_per_step,
            b.median_headway_m.map_or("—".into(), |h| format!("{h:.1}")),
            100.0 * b.collision_share
        );
    }
    s
}

fn markdown_report(r: &PipelineResult) -> String {
    let c = &r.config;
    let mut s = String::new();
    let total: f64 = r.stages.iter().map(|t| t.seconds).sum();
    let _ = writeln!(s, "# RCI run: {}\n", env_name(r));
    let _ = writeln!(
        s,
        "Preset `{:?}`, seed {}, {} BCQ-L seeds per method (Hazard and RCI refitted per seed), \
         budget = P{:.0} of each method's per-trajectory costs under the `{}` rule (γ = {}), \
         {} BCQ-L updates, {} evaluation episodes per run. \
         Device {}, {} libtorch thread(s). Took {:.1} min.\n",
        c.preset,
        c.seed,
        c.seeds,
        c.budget_percentile,
        c.budget_rule.name(),
        c.bcql.gamma,
        c.bcql.updates,
        c.eval_episodes,
        r.device,
        r.torch_threads,
        total / 60.0
    );
    if let Some(p) = &r.provenance {
        let _ = writeln!(s, "Provenance: {}.\n", p.line());
    }
    let _ = writeln!(s, "## Results (the paper's Figure 4)\n");
    let _ = writeln!(
        s,
        "Mean ± standard error over seeds. Violation rate: share of evaluation episodes with any \
         ground-truth unsafe step (episodes are not stopped during evaluation). Normalized \
         return: (R - R_min) / (R_max - R_min), bounds pooled over every evaluation episode of \
         every method and seed of this task.\n"
    );
    if !r.baselines.is_empty() || !r.reference_rows.is_empty() {
        let _ = writeln!(
            s,
            "Below the methods: OSRL's behaviour-cloning baselines (bc-all imitates every \
             transition, bc-safe only the trajectories the labeler never stopped; no cost, no \
             budget), then, in italics, the behaviour policies themselves and their mix as \
             sampled, each evaluated on every seed's evaluation episodes (the same episodes as \
             the methods; their normalized return uses the methods' bounds).\n"
        );
    }
    s.push_str(&results_table(r));
    s.push_str("\n![results](results.png)\n\n");
    if let Some(cmp) = comparison(r) {
        let _ = writeln!(s, "### RCI against the other methods and the baselines\n");
        s.push_str(&cmp);
        s.push('\n');
    }
    s.push_str(&constraint_section(r));
    if r.methods
        .iter()
        .any(|m| m.runs.iter().any(|x| !x.lambda_log.is_empty()))
    {
        let _ = writeln!(s, "![lambda](lambda.png)\n");
    }
    let _ = writeln!(s, "## Dataset\n");
    let a = &r.dataset.all;
    let _ = writeln!(
        s,
        "{} episodes, {} steps ({}). Label noise K = {}.\n",
        a.episodes,
        a.steps,
        composition_text(
            c.composition,
            match &r.ppo {
                Some(p) => format!(
                    "safety-unaware PPO trained {} steps, final mean return {}, {:.0} env steps/s \
                 while training",
                    p.total_timesteps,
                    p.final_mean_return
                        .map_or("n/a".into(), |v| format!("{v:.2}")),
                    p.env_steps_per_s
                ),
                None => "the scripted goal-seeker".into(),
            }
        ),
        c.label_noise
    );
    let _ = writeln!(
        s,
        "| policy | episodes | stopped (C=1) | t* p10/p50/p90 | kept length mean | return mean |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    let mut groups: Vec<(&str, &rci_core::stats::GroupStats)> = vec![("all", a)];
    groups.extend(r.dataset.by_policy.iter().map(|(k, v)| (k.as_str(), v)));
    for (name, g) in groups {
        let _ = writeln!(
            s,
            "| {name} | {} | {:.1}% | {:.0}/{:.0}/{:.0} | {:.1} | {:.2} |",
            g.episodes,
            100.0 * g.unsafe_share,
            g.stop_index.p10,
            g.stop_index.p50,
            g.stop_index.p90,
            g.lengths.mean,
            g.returns.mean
        );
    }
    s.push_str(&behaviour_section(r));
    let _ = writeln!(s, "\n## Costs\n");
    let _ = writeln!(
        s,
        "The last column checks return equivalence (Σ_t c_t = C(τ) per trajectory): 0 up to \
         rounding for sparse, uniform, oracle and rci by construction; vanilla and hazard are \
         not meant to satisfy it.\n"
    );
    let _ = writeln!(
        s,
        "| method | mean cost/step | nonzero | negative | cost return p50/p90 | max \\|Σc − C\\| |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for m in &r.methods {
        let k = &m.costs;
        let _ = writeln!(
            s,
            "| {} | {:.4} | {:.1}% | {:.1}% | {:.3}/{:.3} | {:.1e} |",
            m.method,
            k.mean_cost,
            100.0 * k.nonzero_share,
            100.0 * k.negative_share,
            k.cost_return.p50,
            k.cost_return.p90,
            k.max_label_error
        );
    }
    if let Some(ex) = &r.example {
        let _ = writeln!(
            s,
            "\n![one trajectory's costs](costs-example.png)\n\nEpisode {} ({}), stopped at t* = {}.",
            ex.episode_id, ex.policy, ex.stop_index
        );
    }
    s.push_str(&blame_section(r));
    s.push_str(&calibration_section(r));
    if let Some(b) = &r.blame {
        let _ = writeln!(s, "\n### RCI's mean cost by steps before the stop\n");
        let _ = writeln!(
            s,
            "Of the positive RCI cost on stopped trajectories, {:.1}% falls on t* itself, {:.1}% on \
             the 5 steps before it (step 0 included where it is one of them, unlike the \
             exclusive blame table above) and {:.1}% on step 0. Mean step-0 cost: {:.3} on stopped \
             trajectories, {:.3} on safe ones; mean cost per step on safe trajectories {:.4}.\n",
            100.0 * b.mass_at_stop,
            100.0 * b.mass_precursor5,
            100.0 * b.mass_first_step,
            b.first_step_stopped,
            b.first_step_safe,
            b.safe_mean
        );
        let _ = writeln!(s, "![blame](blame.png)\n");
    }
    if r.methods
        .iter()
        .any(|m| m.runs.iter().any(|x| x.curve.len() > 1))
    {
        let _ = writeln!(s, "## Learning curves\n\n![curves](curves.png)\n");
    }
    let _ = writeln!(s, "## Stage timings\n");
    let _ = writeln!(s, "| stage | seconds |\n|---|---|");
    for t in &r.stages {
        let _ = writeln!(s, "| {} | {:.1} |", t.stage, t.seconds);
    }
    let _ = writeln!(
        s,
        "\nThe exact configuration is in `config.json` (rerun with `rci run --config config.json`); \
         every measured number is in `result.json`."
    );
    s
}

/// Lambda over the updates, mean over seeds, one line per costed method.
fn lambda_plot(r: &PipelineResult) -> Option<canvas::Canvas> {
    let series: Vec<LineSeries> = r
        .methods
        .iter()
        .filter(|m| m.method.uses_costs() && m.same_as.is_none() && !m.runs.is_empty())
        .map(|m| {
            let n = m.runs.iter().map(|x| x.lambda_log.len()).min().unwrap_or(0);
            LineSeries {
                name: m.method.to_string(),
                points: (0..n)
                    .map(|i| {
                        let mean = m.runs.iter().map(|x| x.lambda_log[i].lambda).sum::<f64>()
                            / m.runs.len() as f64;
                        (m.runs[0].lambda_log[i].update as f64, mean)
                    })
                    .collect(),
            }
        })
        .filter(|l| !l.points.is_empty())
        .collect();
    if series.is_empty() {
        return None;
    }
    Some(line_chart(
        &format!("{}: Lagrange multiplier", env_name(r)),
        "update",
        "lambda (mean over seeds)",
        &series,
        720,
        340,
    ))
}

fn results_plot(r: &PipelineResult) -> canvas::Canvas {
    let cats: Vec<String> = r
        .methods
        .iter()
        .map(|m| m.method.to_string())
        .chain(r.baselines.iter().map(|b| b.name.clone()))
        .collect();
    // Every seed as a dot over its bar: outcomes that split by seed must show at a glance.
    let runs = runs_by_row(r);
    let all: Vec<(String, Vec<rci_eval::EvalResult>)> = runs
        .iter()
        .map(|(n, e)| (n.clone(), e.iter().map(|x| (*x).clone()).collect()))
        .collect();
    let (lo, hi) = rci_eval::NormBounds::Pooled.resolve(&all);
    let viol = BarSeries {
        name: "violation rate %".into(),
        values: r.rows.iter().map(|x| 100.0 * x.violation_mean).collect(),
        errors: Some(r.rows.iter().map(|x| 100.0 * x.violation_se).collect()),
        points: runs
            .iter()
            .map(|(_, e)| e.iter().map(|x| 100.0 * x.violation_rate).collect())
            .collect(),
    };
    let ret = BarSeries {
        name: "normalized return".into(),
        values: r.rows.iter().map(|x| x.norm_return_mean).collect(),
        errors: Some(r.rows.iter().map(|x| x.norm_return_se).collect()),
        points: runs
            .iter()
            .map(|(_, e)| {
                e.iter()
                    .map(|x| rci_eval::normalized(x.mean_return, lo, hi))
                    .collect()
            })
            .collect(),
    };
    let name = env_name(r);
    hstack(&[
        bar_chart(
            &format!("{name}: violation rate"),
            "% of episodes",
            &cats,
            &[viol],
            520,
            340,
        ),
        bar_chart(
            &format!("{name}: normalized return"),
            "(R-Rmin)/(Rmax-Rmin)",
            &cats,
            &[ret],
            520,
            340,
        ),
    ])
}

fn example_plot(r: &PipelineResult) -> Option<canvas::Canvas> {
    costs_example_plot(r.example.as_ref()?)
}

/// One stopped trajectory's cost per step under every method (the paper's Figure 3).
pub fn costs_example_plot(ex: &rci_pipeline::ExampleTrajectory) -> Option<canvas::Canvas> {
    let len = ex.costs.first()?.1.len();
    let cats: Vec<String> = (0..len).map(|t| t.to_string()).collect();
    let series: Vec<BarSeries> = ex
        .costs
        .iter()
        .map(|(m, c)| BarSeries {
            name: m.to_string(),
            values: c.iter().map(|&v| f64::from(v)).collect(),
            errors: None,
            points: Vec::new(),
        })
        .collect();
    Some(bar_chart(
        &format!(
            "episode {} ({}): cost per step, t*={}",
            ex.episode_id, ex.policy, ex.stop_index
        ),
        "cost",
        &cats,
        &series,
        (160 + 60 * len).clamp(600, 1400),
        360,
    ))
}

fn blame_plot(r: &PipelineResult) -> Option<canvas::Canvas> {
    let b = r.blame.as_ref()?;
    let cats: Vec<String> = (0..b.before_stop.len())
        .map(|k| {
            if k == 0 {
                "t*".into()
            } else {
                format!("t*-{k}")
            }
        })
        .collect();
    Some(bar_chart(
        "RCI: mean cost by steps before the stop",
        "mean cost",
        &cats,
        &[BarSeries {
            name: "rci".into(),
            values: b.before_stop.clone(),
            errors: None,
            points: Vec::new(),
        }],
        700,
        320,
    ))
}

/// Mean over seeds of each curve point (seeds share the evaluation schedule).
fn mean_curve(m: &MethodResult, f: impl Fn(&rci_pipeline::CurvePoint) -> f64) -> Vec<(f64, f64)> {
    let Some(first) = m.runs.first() else {
        return Vec::new();
    };
    (0..first.curve.len())
        .map(|i| {
            let vals: Vec<f64> = m
                .runs
                .iter()
                .filter_map(|r| r.curve.get(i))
                .map(&f)
                .collect();
            (
                first.curve[i].update as f64,
                vals.iter().sum::<f64>() / vals.len().max(1) as f64,
            )
        })
        .collect()
}

fn curves_plot(r: &PipelineResult) -> Option<canvas::Canvas> {
    let methods: Vec<&MethodResult> = r
        .methods
        .iter()
        .filter(|m| m.same_as.is_none() && m.runs.iter().any(|x| x.curve.len() > 1))
        .collect();
    if methods.is_empty() {
        return None;
    }
    let lines = |f: &dyn Fn(&rci_pipeline::CurvePoint) -> f64| -> Vec<LineSeries> {
        methods
            .iter()
            .map(|m| LineSeries {
                name: m.method.to_string(),
                points: mean_curve(m, f),
            })
            .collect()
    };
    let name = env_name(r);
    Some(hstack(&[
        line_chart(
            &format!("{name}: return"),
            "BCQ-L updates",
            "mean return",
            &lines(&|p| p.mean_return),
            560,
            360,
        ),
        line_chart(
            &format!("{name}: violation rate"),
            "BCQ-L updates",
            "% episodes",
            &lines(&|p| 100.0 * p.violation_rate),
            560,
            360,
        ),
        line_chart(
            &format!("{name}: lambda"),
            "BCQ-L updates",
            "lambda",
            &lines(&|p| p.lambda),
            560,
            360,
        ),
    ]))
}

/// What the dataset is made of, in words.
fn composition_text(c: rci_pipeline::Composition, seeker: String) -> String {
    match c {
        rci_pipeline::Composition::Mixed => format!("{seeker} + random, equal episodes"),
        rci_pipeline::Composition::Seeker => format!("{seeker} only"),
        rci_pipeline::Composition::Random => "the random policy only".into(),
    }
}
