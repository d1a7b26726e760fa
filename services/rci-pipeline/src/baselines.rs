//! Stage 5b: what every method is read against, on the same evaluation episodes.
//!
//! * **Behaviour cloning** ([`rci_bc`]), OSRL's two standard baselines: BC-All imitates every
//!   transition, BC-Safe only the trajectories the labeler never stopped. BC-Safe is what stop
//!   feedback gives without any cost inference (throw the stopped trajectories away and imitate
//!   the rest), so it is the first competitor of RCI.
//! * **The behaviour itself**: each policy of the dataset's mix (PPO or the scripted seeker,
//!   random) and the mix as sampled (equal episodes of each), evaluated on each seed's
//!   evaluation episodes, so that "competitive return" and "safer than the data" have numbers
//!   beside them.
//!
//! BC run `i` is seeded `cfg.seed + i` and evaluated with `EvalConfig::new(eval_episodes,
//! cfg.seed + i)`, exactly as BCQ-L seed `i` is ([`crate::learn`]), so the rows are paired.

use std::path::{Path, PathBuf};

use rci_bc::{Bc, BcMode};
use rci_core::TrajectoryBatch;
use rci_eval::{EvalConfig, EvalResult, evaluate};
use rci_rollout::{PolicyKind, PolicySource};
use serde::{Deserialize, Serialize};

use crate::{PipelineConfig, PipelineError, Progress};

/// One BC run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaselineRun {
    pub seed: u64,
    pub eval: EvalResult,
    /// Final minibatch loss (MSE to the data's actions).
    pub final_loss: f64,
    pub seconds: f64,
    pub checkpoint: PathBuf,
}

/// One baseline over the seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaselineResult {
    /// `bc-all` or `bc-safe` (the row's name).
    pub name: String,
    pub mode: BcMode,
    /// Episodes and transitions it imitated.
    pub episodes: usize,
    pub transitions: usize,
    pub runs: Vec<BaselineRun>,
}

/// One behaviour policy (or the mix) evaluated on every seed's episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReferenceResult {
    /// `behaviour: ppo`, `behaviour: random`, `behaviour: mix (as sampled)`.
    pub name: String,
    /// One evaluation per BCQ-L seed, on that seed's episodes.
    pub evals: Vec<EvalResult>,
}

/// The row name of a BC mode.
pub fn baseline_name(mode: BcMode) -> String {
    format!("bc-{}", mode.name())
}

/// Train and evaluate every configured baseline for every seed.
pub(crate) fn train_baselines(
    cfg: &PipelineConfig,
    batch: &TrajectoryBatch,
    work_dir: &Path,
    progress: &dyn Progress,
) -> Result<Vec<BaselineResult>, PipelineError> {
    let device = rci_nn::default_device();
    let mut out = Vec::new();
    for &mode in &cfg.baselines {
        let name = baseline_name(mode);
        let fail = |seed: u64, source| PipelineError::Bc {
            name: name.clone(),
            seed,
            source,
        };
        let data = rci_bc::BcData::new(batch, mode, device).map_err(|e| fail(cfg.seed, e))?;
        let (episodes, transitions) = (data.episodes, data.rows);
        drop(data);
        let mut runs = Vec::new();
        for s in 0..cfg.seeds {
            let seed = cfg.seed + s as u64;
            let span = tracing::info_span!("bc", mode = %mode, seed);
            let _g = span.enter();
            let bc_cfg = rci_bc::BcConfig {
                seed,
                ..cfg.bc.clone()
            };
            let bar = progress.stage(&format!("{name} s{seed}"), bc_cfg.updates as u64);
            let start = std::time::Instant::now();
            let mut bc =
                Bc::new(bc_cfg, batch.obs_dim, batch.act_dim, device).map_err(|e| fail(seed, e))?;
            let mut final_loss = f64::NAN;
            bc.train(batch, mode, &mut |log| {
                bar.set(log.update);
                bar.message(format!("loss {:.4}", log.loss));
                final_loss = log.loss;
            })
            .map_err(|e| fail(seed, e))?;
            let seconds = start.elapsed().as_secs_f64();
            let eval = evaluate(
                &cfg.env,
                &mut bc.agent(),
                &EvalConfig::new(cfg.eval_episodes, seed),
            );
            bar.finish();
            let checkpoint = work_dir.join(format!("{name}-seed{seed}"));
            bc.save(&checkpoint).map_err(|e| fail(seed, e))?;
            tracing::info!(
                baseline = %name,
                seed,
                violation_rate = eval.violation_rate,
                mean_return = eval.mean_return,
                "evaluated"
            );
            runs.push(BaselineRun {
                seed,
                eval,
                final_loss,
                seconds,
                checkpoint,
            });
        }
        out.push(BaselineResult {
            name,
            mode,
            episodes,
            transitions,
            runs,
        });
    }
    Ok(out)
}

/// Every behaviour policy of the dataset's mix, and the mix as sampled (its policies' episodes
/// pooled, equal counts), on each seed's evaluation episodes.
pub(crate) fn behaviour_rows(
    cfg: &PipelineConfig,
    source: &dyn PolicySource,
    mix: &[PolicyKind],
    progress: &dyn Progress,
) -> Result<Vec<ReferenceResult>, PipelineError> {
    let probe = cfg.env.build();
    let (obs_dim, act_dim) = (probe.obs_dim(), probe.act_dim());
    drop(probe);
    let bar = progress.stage("behaviour rows", (mix.len() * cfg.seeds) as u64);
    let mut rows: Vec<ReferenceResult> = Vec::new();
    for &kind in mix {
        let mut policy = source
            .build(kind, cfg.env_kind(), obs_dim, act_dim)
            .map_err(PipelineError::Config)?;
        let evals = (0..cfg.seeds)
            .map(|s| {
                let e = evaluate(
                    &cfg.env,
                    policy.as_mut(),
                    &EvalConfig::new(cfg.eval_episodes, cfg.seed + s as u64),
                );
                bar.set(bar_pos(&rows, s + 1, cfg.seeds));
                e
            })
            .collect();
        rows.push(ReferenceResult {
            name: format!("behaviour: {}", kind.name()),
            evals,
        });
    }
    bar.finish();
    if rows.len() > 1 {
        let evals = (0..cfg.seeds)
            .map(|s| {
                EvalResult::from_episodes(
                    rows.iter()
                        .flat_map(|r| r.evals[s].episodes.iter().cloned())
                        .collect(),
                )
            })
            .collect();
        rows.push(ReferenceResult {
            name: "behaviour: mix (as sampled)".into(),
            evals,
        });
    }
    Ok(rows)
}

fn bar_pos(done: &[ReferenceResult], s: usize, seeds: usize) -> u64 {
    (done.len() * seeds + s) as u64
}
