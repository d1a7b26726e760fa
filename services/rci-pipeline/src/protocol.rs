//! The paper's whole evaluation protocol in one call: for every task, the core experiment
//! (the mixed dataset, exact labels) swept over the budget percentiles with the selection rule
//! of [`crate::sweep`]; on the ablation task (the paper: Highway) the same sweep and selection
//! on the other dataset compositions (Figure 5), and the label-noise datasets trained at the
//! budget d the core experiment selected per method (Figure 6).
//!
//! Every cell is a dataset ([`prepare`]: behaviour policy, labeled episodes, each method's
//! costs) and a sweep over it. Both are resumable: a prepared dataset is kept with the config
//! that made it (`prepared.json`), the PPO behaviour policy is shared by every cell whose env,
//! PPO config and seed agree, and the sweep's runs are cached by the hash of their
//! configuration in one folder for the whole protocol. An interrupted protocol, rerun with the
//! same arguments, redoes nothing it finished.
//!
//! The learned cost methods (Hazard, RCI) are fitted once per dataset (the run's seed), as in
//! `rci sweep`: the seeds' spread is then the learner's and the evaluation's, not the fit's.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use rci_core::DatasetStats;
use rci_costs::{CostMethod, dense_costs};
use rci_envs::EnvKind;
use serde::{Deserialize, Serialize};

use crate::sweep::{key_hash, read_json, write_json};
use crate::{
    Behaviour, Composition, EvalSummary, ExampleTrajectory, FixedBudget, PipelineConfig,
    PipelineError, PpoSummary, Progress, Selection, StageProgress, StoredDataset, SweepConfig,
    SweepResult, example_trajectory, generate_dataset, train_ppo, write_dataset,
};

/// Figure 7's episode: the first reset seed of the fresh evaluation stream (a fixed rule, not
/// a picked episode).
pub const FIGURE7_RESET_SEED: u64 = 1_000_003;

/// What the protocol covers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProtocolConfig {
    /// The core experiment of each task, in order (usually each env's preset: the mixed
    /// composition and exact labels).
    pub core: Vec<PipelineConfig>,
    /// The task the ablations run on (the paper's Figures 5 and 6: Highway). Skipped when no
    /// core config has this env.
    pub ablation_env: EnvKind,
    /// Dataset compositions compared with the core's (Figure 5: the goal-seeker alone, "PPO",
    /// and random alone), each swept and selected like the core.
    pub compositions: Vec<Composition>,
    /// Label noise K compared with the core's exact labels (Figure 6: 5, 10, 15), each trained
    /// at the core's selected d per method.
    pub noise: Vec<u32>,
    /// Budget percentiles of the sweeps (the paper: 10 to 50).
    pub percentiles: Vec<f64>,
    /// Evaluation episodes per seed of every selected budget, on fresh seeds (the paper: 1000).
    pub fresh_eval_episodes: u64,
    /// The selection rule's tolerance in normalized return.
    pub delta: f64,
    /// Runs per stacked BCQ-L model in every sweep ([`crate::SweepConfig::stack_runs`]).
    #[serde(default = "default_stack_runs")]
    pub stack_runs: usize,
}

fn default_stack_runs() -> usize {
    crate::DEFAULT_STACK_RUNS
}

impl ProtocolConfig {
    /// The paper's protocol over `core`: P10-P50, three datasets on the ablation task (mixed,
    /// PPO only, random only), K in {0, 5, 10, 15}, 1,000 fresh episodes per seed, delta 0.1.
    pub fn paper(core: Vec<PipelineConfig>) -> Self {
        Self {
            core,
            ablation_env: EnvKind::Highway,
            compositions: vec![Composition::Seeker, Composition::Random],
            noise: vec![5, 10, 15],
            percentiles: vec![10.0, 20.0, 30.0, 40.0, 50.0],
            fresh_eval_episodes: 1_000,
            delta: 0.1,
            stack_runs: crate::DEFAULT_STACK_RUNS,
        }
    }

    /// Every cell, in the order they run: per task its core, then (on the ablation task) the
    /// compositions, then the noise levels.
    fn cells(&self) -> Vec<(PipelineConfig, CellKind)> {
        let mut out = Vec::new();
        for core in &self.core {
            out.push((core.clone(), CellKind::Core));
            if core.env_kind() != self.ablation_env {
                continue;
            }
            for &c in self.compositions.iter().filter(|&&c| c != core.composition) {
                out.push((
                    PipelineConfig {
                        composition: c,
                        ..core.clone()
                    },
                    CellKind::Composition,
                ));
            }
            for &k in self.noise.iter().filter(|&&k| k != core.label_noise) {
                out.push((
                    PipelineConfig {
                        label_noise: k,
                        ..core.clone()
                    },
                    CellKind::Noise,
                ));
            }
        }
        out
    }

    fn validate(&self) -> Result<(), PipelineError> {
        let bad = |why: String| Err(PipelineError::Config(format!("protocol: {why}")));
        if self.core.is_empty() {
            return bad("no task".into());
        }
        if self.stack_runs == 0 {
            return bad("stack_runs must be at least 1".into());
        }
        for (i, c) in self.core.iter().enumerate() {
            c.validate()?;
            if self.core[..i].iter().any(|o| o.env_kind() == c.env_kind()) {
                return bad(format!("{} listed twice", c.env_kind()));
            }
        }
        Ok(())
    }
}

/// Which experiment a cell belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CellKind {
    /// The task's main result (Figures 4 and 8).
    Core,
    /// Another dataset composition (Figure 5).
    Composition,
    /// Noisy labels at the core's selected budgets (Figure 6).
    Noise,
}

/// One dataset of the protocol and its sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProtocolCell {
    pub kind: CellKind,
    pub env: EnvKind,
    pub composition: Composition,
    pub label_noise: u32,
    /// Where the cell's dataset lies; its sweep report goes here too.
    pub dir: PathBuf,
    pub prepared: Prepared,
    pub sweep: SweepResult,
    /// Figure 9 (Safe-reach core only): RCI's action fields under up to three budgets.
    #[serde(default)]
    pub vector_fields: Vec<crate::VectorField>,
    /// Figure 7 (Highway core only): one episode under RCI's budgets and Vanilla's policy.
    #[serde(default)]
    pub rollouts: Vec<crate::HighwayRollout>,
    /// Where those policies drive over many episodes (on or off the road).
    #[serde(default)]
    pub road_surveys: Vec<crate::RoadSurvey>,
}

impl ProtocolCell {
    /// `highway/mixed-k0`-style name, also its folder under the protocol's output.
    pub fn name(&self) -> String {
        cell_name(self.env, self.composition, self.label_noise)
    }

    /// The fresh-episode result of `method`'s selected budget.
    pub fn selected(&self, method: CostMethod) -> Option<&Selection> {
        self.sweep.selected.iter().find(|s| s.method == method)
    }
}

fn cell_name(env: EnvKind, composition: Composition, noise: u32) -> String {
    let c = match composition {
        Composition::Mixed => "mixed",
        Composition::Seeker => "seeker",
        Composition::Random => "random",
    };
    format!("{env}/{c}-k{noise}")
}

/// Everything the protocol measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProtocolResult {
    pub config: ProtocolConfig,
    pub cells: Vec<ProtocolCell>,
    pub seconds: f64,
    /// Which binary and machine made it (filled by the caller that knows its build; a
    /// resumed protocol records the last invocation's).
    #[serde(default)]
    pub provenance: Option<rci_nn::Provenance>,
}

/// A prepared dataset: stages 1-3 of the pipeline (behaviour policy, labeled episodes, every
/// method's costs), written as `costs-<method>.parquet`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prepared {
    /// The config that made it (a rerun with another config prepares again).
    pub config: PipelineConfig,
    pub ppo: Option<PpoSummary>,
    pub dataset: DatasetStats,
    /// One stopped trajectory's costs under every method (Figure 3).
    pub example: Option<ExampleTrajectory>,
    /// One file per method, in the config's method order.
    pub files: Vec<PathBuf>,
    pub seconds: f64,
}

/// Prepare `cfg`'s datasets in `dir`, or find them prepared. The PPO behaviour policy is
/// trained once per (env, PPO config, seed) under `ppo_cache`.
pub fn prepare(
    cfg: &PipelineConfig,
    dir: &Path,
    ppo_cache: &Path,
    progress: &dyn Progress,
) -> Result<Prepared, PipelineError> {
    let marker = dir.join("prepared.json");
    if let Some(p) = read_json::<Prepared>(&marker)
        && p.config == *cfg
        && p.files.iter().all(|f| f.exists())
    {
        return Ok(p);
    }
    cfg.validate()?;
    let t = std::time::Instant::now();
    std::fs::create_dir_all(dir)?;
    let ppo = match (cfg.behaviour, cfg.composition) {
        (_, Composition::Random) | (Behaviour::Scripted, _) => None,
        (Behaviour::Ppo, _) => {
            let key = key_hash(&(&cfg.env, &cfg.ppo, cfg.seed));
            let checkpoint = ppo_cache.join(format!("{}-{key}", cfg.env_kind()));
            let record = checkpoint.with_extension("json");
            match read_json::<PpoSummary>(&record) {
                Some(p) if p.checkpoint.exists() => Some(p),
                _ => {
                    std::fs::create_dir_all(ppo_cache)?;
                    let p = train_ppo(cfg, &checkpoint, progress)?;
                    write_json(&record, &p)?;
                    Some(p)
                }
            }
        }
    };
    let batch = generate_dataset(cfg, ppo.as_ref().map(|p| p.checkpoint.as_path()), progress)?;
    let mut files = Vec::new();
    let mut reports = Vec::new();
    for &method in &cfg.methods {
        let bar = progress.stage(&format!("costs {method}"), 1);
        let report = dense_costs(method, &batch, &cfg.costs_for(cfg.seed), &mut |_, d, n| {
            bar.set(d as u64);
            bar.message(format!("epoch {d}/{n}"));
        })
        .map_err(|source| PipelineError::Costs { method, source })?;
        bar.finish();
        let mut labeled = batch.clone();
        labeled.costs.clone_from(&report.costs);
        let path = dir.join(format!("costs-{method}.parquet"));
        write_dataset(cfg, &labeled, Some(method), &path)?;
        files.push(path);
        reports.push(report);
    }
    let p = Prepared {
        config: cfg.clone(),
        ppo,
        dataset: DatasetStats::of(&batch),
        example: example_trajectory(&batch, &reports),
        files,
        seconds: t.elapsed().as_secs_f64(),
    };
    write_json(&marker, &p)?;
    tracing::info!(
        dir = %dir.display(),
        episodes = p.dataset.all.episodes,
        unsafe_share = p.dataset.all.unsafe_share,
        seconds = format!("{:.1}", p.seconds),
        "dataset prepared"
    );
    Ok(p)
}

/// The protocol's one bar: every cell's preparation and sweep units, planned at their most
/// and shrunk when a sweep finds cells that share a run.
struct Overall<'a> {
    bar: Box<dyn StageProgress + 'a>,
    done: AtomicU64,
    total: AtomicU64,
}

impl Overall<'_> {
    fn advance(&self, n: u64, msg: &str) {
        let d = self.done.fetch_add(n, Ordering::SeqCst) + n;
        self.bar.set(d);
        self.bar.message(msg.to_string());
    }

    fn shrink(&self, n: u64) {
        let t = self.total.fetch_sub(n, Ordering::SeqCst) - n;
        self.bar.set_total(t);
    }
}

/// Hands a sweep's own bar to the overall one; every other stage to `inner`.
struct Within<'a> {
    inner: &'a dyn Progress,
    overall: &'a Overall<'a>,
    planned: u64,
    cell: String,
}

impl Progress for Within<'_> {
    fn stage(&self, name: &str, total: u64) -> Box<dyn StageProgress + '_> {
        if name != "sweep" {
            return self.inner.stage(&format!("{} {name}", self.cell), total);
        }
        self.overall.shrink(self.planned.saturating_sub(total));
        Box::new(SweepShare {
            overall: self.overall,
            last: AtomicU64::new(0),
            cell: self.cell.clone(),
        })
    }
}

struct SweepShare<'a> {
    overall: &'a Overall<'a>,
    last: AtomicU64,
    cell: String,
}

impl StageProgress for SweepShare<'_> {
    fn set(&self, pos: u64) {
        let last = self.last.fetch_max(pos, Ordering::SeqCst);
        if pos > last {
            self.overall.advance(pos - last, &self.cell);
        }
    }

    fn message(&self, msg: String) {
        self.overall.bar.message(format!("{}: {msg}", self.cell));
    }

    fn finish(&self) {}
}

/// Run the protocol into `out`: `out/<env>/<composition>-k<K>/` per cell (its prepared
/// datasets), `out/ppo/` and `out/runs/` shared by all. `on_cell` sees each finished cell (the
/// CLI writes its sweep report there at once).
pub fn protocol(
    cfg: &ProtocolConfig,
    out: &Path,
    progress: &dyn Progress,
    on_cell: &mut dyn FnMut(&ProtocolCell) -> Result<(), PipelineError>,
) -> Result<ProtocolResult, PipelineError> {
    protocol_on(cfg, out, progress, None, on_cell)
}

/// [`protocol`] with every sweep's stacks trained by `trainer` ([`crate::sweep_on`]); the
/// datasets are prepared here, and the run cache is the same either way.
pub fn protocol_on(
    cfg: &ProtocolConfig,
    out: &Path,
    progress: &dyn Progress,
    trainer: Option<&dyn crate::StackTrainer>,
    on_cell: &mut dyn FnMut(&ProtocolCell) -> Result<(), PipelineError>,
) -> Result<ProtocolResult, PipelineError> {
    cfg.validate()?;
    if let Some(c) = cfg.core.first() {
        crate::log_matmul(&c.bcql);
    }
    let start = std::time::Instant::now();
    let plan = cfg.cells();
    let sweep_cfg = |c: &PipelineConfig, fixed: Vec<FixedBudget>| SweepConfig {
        fixed,
        stack_runs: cfg.stack_runs,
        ..SweepConfig::for_run(
            c,
            cfg.percentiles.clone(),
            cfg.fresh_eval_episodes,
            cfg.delta,
        )
    };
    // Units: the preparation's stages (PPO, dataset, one per method), then the sweep's.
    let prep_units = |c: &PipelineConfig| 2 + c.methods.len() as u64;
    let planned = |c: &PipelineConfig, kind: CellKind| {
        let fixed = match kind {
            // the ablation's d is one per method (which one is known only later)
            CellKind::Noise => c
                .methods
                .iter()
                .map(|&method| FixedBudget {
                    method,
                    d: 0.0,
                    percentile: None,
                })
                .collect(),
            _ => Vec::new(),
        };
        sweep_cfg(c, fixed).max_units(&c.methods)
    };
    let total: u64 = plan
        .iter()
        .map(|(c, k)| prep_units(c) + planned(c, *k))
        .sum();
    let overall = Overall {
        bar: progress.stage("protocol", total),
        done: AtomicU64::new(0),
        total: AtomicU64::new(total),
    };
    let mut cells: Vec<ProtocolCell> = Vec::new();
    for (c, kind) in plan {
        let name = cell_name(c.env_kind(), c.composition, c.label_noise);
        let dir = out.join(&name);
        let within = Within {
            inner: progress,
            overall: &overall,
            planned: planned(&c, kind),
            cell: name.clone(),
        };
        let span = tracing::info_span!("protocol", cell = %name);
        let _g = span.enter();
        let prepared = prepare(&c, &dir.join("data"), &out.join("ppo"), &within)?;
        overall.advance(prep_units(&c), &name);
        let fixed = match kind {
            CellKind::Noise => {
                let core = cells
                    .iter()
                    .find(|x| x.kind == CellKind::Core && x.env == c.env_kind())
                    .expect("a task's core runs before its ablations");
                core.sweep
                    .points
                    .iter()
                    .filter(|p| p.selected && p.method.uses_costs())
                    .map(|p| FixedBudget {
                        method: p.method,
                        d: p.d,
                        percentile: p.percentile,
                    })
                    .collect()
            }
            _ => Vec::new(),
        };
        let datasets = prepared
            .files
            .iter()
            .map(|f| StoredDataset::read(f))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| PipelineError::Config(format!("{name}: {e}")))?;
        let result = crate::sweep_on(
            &sweep_cfg(&c, fixed),
            &datasets,
            &out.join("runs"),
            &within,
            trainer,
        )?;
        let vector_fields = match (&c.env, kind) {
            (rci_envs::EnvConfig::Reach(r), CellKind::Core)
                if c.methods.contains(&CostMethod::Rci) =>
            {
                crate::figures::figure9(&result, r, CostMethod::Rci)?
            }
            _ => Vec::new(),
        };
        let (rollouts, road_surveys) = match (&c.env, kind) {
            (rci_envs::EnvConfig::Highway(h), CellKind::Core)
                if c.methods.contains(&CostMethod::Rci) =>
            {
                crate::figures::figure7(&result, h, FIGURE7_RESET_SEED)?
            }
            _ => (Vec::new(), Vec::new()),
        };
        let cell = ProtocolCell {
            kind,
            env: c.env_kind(),
            composition: c.composition,
            label_noise: c.label_noise,
            dir,
            prepared,
            sweep: result,
            vector_fields,
            rollouts,
            road_surveys,
        };
        on_cell(&cell)?;
        cells.push(cell);
    }
    overall.bar.finish();
    Ok(ProtocolResult {
        config: cfg.clone(),
        cells,
        seconds: start.elapsed().as_secs_f64(),
        provenance: None,
    })
}

/// RCI against another method on fresh episodes. Paired where both evaluated the same seeds
/// (at least two): the mean of the per-seed differences and its SE (a seed's runs share
/// initialisation, minibatch stream and evaluation episodes); otherwise the difference of the
/// seed means with sqrt(se_a^2 + se_b^2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// Whether the figures below are paired over seeds (absent in older results: no).
    #[serde(default)]
    pub paired: bool,
    /// `a - b` in violation rate (a fraction) and its SE.
    pub violation_diff: f64,
    pub violation_se: f64,
    /// `a - b` in raw mean return and its SE.
    pub return_diff: f64,
    pub return_se: f64,
}

impl Comparison {
    /// "lower" / "higher" when the difference exceeds 2 SE, "tie" otherwise.
    pub fn reading(diff: f64, se: f64) -> &'static str {
        if !(diff.is_finite() && se.is_finite()) {
            "n/a"
        } else if diff < -2.0 * se {
            "lower"
        } else if diff > 2.0 * se {
            "higher"
        } else {
            "tie"
        }
    }
}

/// `a` against `b`.
pub fn compare(a: &Selection, b: &Selection) -> Comparison {
    let seeds = |s: &Selection| s.fresh.iter().map(|e| e.seed).collect::<Vec<_>>();
    if a.fresh.len() >= 2 && seeds(a) == seeds(b) {
        let col =
            |s: &Selection, f: fn(&EvalSummary) -> f64| s.fresh.iter().map(f).collect::<Vec<_>>();
        let viol = |e: &EvalSummary| e.violation_rate;
        let ret = |e: &EvalSummary| e.mean_return;
        if let (Ok(v), Ok(r)) = (
            rci_eval::stats::paired(&col(a, viol), &col(b, viol)),
            rci_eval::stats::paired(&col(a, ret), &col(b, ret)),
        ) {
            return Comparison {
                paired: true,
                violation_diff: v.mean,
                violation_se: v.se,
                return_diff: r.mean,
                return_se: r.se,
            };
        }
    }
    Comparison {
        paired: false,
        violation_diff: a.violation_mean - b.violation_mean,
        violation_se: a.violation_se.hypot(b.violation_se),
        return_diff: a.return_mean - b.return_mean,
        return_se: a.return_se.hypot(b.return_se),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn selection(seeds: &[u64], viol: &[f64], ret: &[f64]) -> Selection {
        let fresh: Vec<EvalSummary> = seeds
            .iter()
            .zip(viol.iter().zip(ret))
            .map(|(&seed, (&violation_rate, &mean_return))| EvalSummary {
                episodes: 10,
                seed,
                mean_return,
                return_se: 0.0,
                violation_rate,
            })
            .collect();
        let (vm, vs) =
            rci_eval::mean_se(&fresh.iter().map(|e| e.violation_rate).collect::<Vec<_>>());
        let (rm, rs) = rci_eval::mean_se(&fresh.iter().map(|e| e.mean_return).collect::<Vec<_>>());
        Selection {
            method: CostMethod::Rci,
            percentile: None,
            fresh,
            return_mean: rm,
            return_se: rs,
            norm_return_mean: 0.0,
            violation_mean: vm,
            violation_se: vs,
        }
    }

    #[test]
    fn shared_seeds_compare_paired_and_others_unpaired() {
        // b is a shifted by a constant per seed: paired SE 0, unpaired large
        let a = selection(&[1, 2, 3], &[0.1, 0.5, 0.0], &[10.0, 30.0, 20.0]);
        let b = selection(&[1, 2, 3], &[0.2, 0.6, 0.1], &[9.0, 29.0, 19.0]);
        let c = compare(&a, &b);
        assert!(c.paired);
        assert!((c.violation_diff + 0.1).abs() < 1e-12 && c.violation_se < 1e-12);
        assert!((c.return_diff - 1.0).abs() < 1e-12 && c.return_se < 1e-12);
        let d = selection(&[4, 5, 6], &[0.2, 0.6, 0.1], &[9.0, 29.0, 19.0]);
        let u = compare(&a, &d);
        assert!(!u.paired);
        assert!(u.violation_se > 0.1, "{u:?}");
    }
}
