//! Stage 5: BCQ-L per (method, seed), with learning curves and a final online evaluation.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use rci_bcql::{Bcql, BcqlAgent, BcqlError, Dataset, StackedBcql, TrainLog};
use rci_core::TrajectoryBatch;
use rci_costs::CostMethod;
use rci_eval::{EvalConfig, EvalResult, evaluate};
use serde::{Deserialize, Serialize};

use crate::{PipelineConfig, PipelineError, Progress};

/// One point of a learning curve: an online evaluation after `update` updates, with the
/// learner's state at that moment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    pub update: u64,
    pub mean_return: f64,
    pub violation_rate: f64,
    pub lambda: f64,
    /// Batch mean of min_k Q_c(s, pi(s)) against `q_thres` (the budget on the critic's scale).
    pub q_c: f64,
    pub q_thres: f64,
}

/// The multiplier and the cost critic at one logged update.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LambdaPoint {
    pub update: u64,
    pub lambda: f64,
    /// Batch mean of min_k Q_c(s, pi(s)).
    pub q_c: f64,
}

/// One BCQ-L run: its seed, curve and final evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeedRun {
    pub seed: u64,
    pub curve: Vec<CurvePoint>,
    pub eval: EvalResult,
    pub final_lambda: f64,
    /// The budget on the critic's scale this run trained against.
    pub q_thres: f64,
    /// Lambda and Q_c at every logged update (`bcql.log_every`): does the constraint bind?
    pub lambda_log: Vec<LambdaPoint>,
    /// The largest lambda over the logged updates; 0 means the run was unconstrained.
    pub lambda_max: f64,
    pub updates_per_s: f64,
    pub seconds: f64,
    /// The learner's checkpoint (safetensors in OSRL's state-dict names + config + RNG state).
    pub checkpoint: PathBuf,
}

/// One unit of stage 5.
#[derive(Debug, Clone)]
pub(crate) struct Job {
    pub method_index: usize,
    /// Which cost column (method, seed) this run trains on.
    pub costs_index: usize,
    pub method: CostMethod,
    pub seed: u64,
    pub budget: f64,
}

/// Run every job, `cfg.parallel_runs` at a time on the CPU (one libtorch thread each), in
/// order on CUDA. Results come back in job order whatever the schedule.
pub(crate) fn run_all(
    cfg: &PipelineConfig,
    batch: &TrajectoryBatch,
    costs: &[&[f32]],
    jobs: &[Job],
    work_dir: &Path,
    progress: &dyn Progress,
) -> Result<Vec<SeedRun>, PipelineError> {
    if cfg.stack_runs > 1 && jobs.len() > 1 {
        let mut out = Vec::with_capacity(jobs.len());
        for stack in jobs.chunks(cfg.stack_runs) {
            out.extend(run_stacked(cfg, batch, costs, stack, work_dir, progress)?);
        }
        return Ok(out);
    }
    parallel(jobs, cfg.parallel_runs, |job| {
        run_one(cfg, batch, costs[job.costs_index], job, work_dir, progress)
    })
}

/// [`run_one`] for several jobs trained as one [`StackedBcql`]: the same curve points (each
/// run's evaluations `parallel_runs` at a time), final evaluation and checkpoint per run.
fn run_stacked(
    cfg: &PipelineConfig,
    batch: &TrajectoryBatch,
    costs: &[&[f32]],
    jobs: &[Job],
    work_dir: &Path,
    progress: &dyn Progress,
) -> Result<Vec<SeedRun>, PipelineError> {
    let span = tracing::info_span!("bcql stack", runs = jobs.len());
    let _g = span.enter();
    let fail = |k: usize, source| PipelineError::Bcql {
        method: jobs[k].method,
        seed: jobs[k].seed,
        source,
    };
    let device = rci_nn::default_device();
    let cfgs: Vec<_> = jobs
        .iter()
        .map(|j| crate::learner_config(&cfg.bcql, &cfg.env, j.method, j.seed))
        .collect();
    // One table per distinct cost column.
    let mut columns: Vec<usize> = Vec::new();
    let which: Vec<usize> = jobs
        .iter()
        .map(|j| match columns.iter().position(|&c| c == j.costs_index) {
            Some(p) => p,
            None => {
                columns.push(j.costs_index);
                columns.len() - 1
            }
        })
        .collect();
    let mut data = Vec::with_capacity(columns.len());
    for &c in &columns {
        let k = jobs
            .iter()
            .position(|j| j.costs_index == c)
            .expect("a job has it");
        let mut with_costs = batch.clone();
        with_costs.costs.copy_from_slice(costs[c]);
        data.push(Dataset::new(&with_costs, &cfgs[k], device).map_err(|e| fail(k, e))?);
    }
    let learners = jobs
        .iter()
        .zip(&cfgs)
        .enumerate()
        .map(|(k, (j, c))| {
            Bcql::new(c.clone(), batch.obs_dim, batch.act_dim, j.budget, device)
                .map_err(|e| fail(k, e))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let refs: Vec<&Dataset> = data.iter().collect();
    let mut stack = StackedBcql::new(learners, &refs, &which).map_err(|e| fail(0, e))?;
    let total = cfgs[0].updates as u64;
    let bar = progress.stage(&format!("bcql stack of {}", jobs.len()), total);
    let start = std::time::Instant::now();
    let curve_cfgs: Vec<EvalConfig> = jobs
        .iter()
        .map(|j| EvalConfig::new(cfg.curve_episodes, j.seed))
        .collect();
    let mut curves: Vec<Vec<CurvePoint>> = vec![Vec::new(); jobs.len()];
    let mut last: Vec<Option<TrainLog>> = vec![None; jobs.len()];
    let mut lambda_logs: Vec<Vec<LambdaPoint>> = vec![Vec::new(); jobs.len()];
    let every = if cfg.curve_every == 0 {
        total
    } else {
        cfg.curve_every as u64
    };
    // Evaluate every run's current policy, `parallel_runs` at a time.
    let evaluate_all = |stack: &mut StackedBcql, eval: &[EvalConfig]| {
        let agents: Vec<Mutex<BcqlAgent>> =
            stack.runs().iter().map(|r| Mutex::new(r.agent())).collect();
        let order: Vec<usize> = (0..agents.len()).collect();
        parallel(&order, cfg.parallel_runs, |&k| {
            let mut a = agents[k].lock().expect("one evaluation per agent");
            Ok(evaluate(&cfg.env, &mut *a, &eval[k]))
        })
    };
    let mut point = |stack: &mut StackedBcql, last: &[Option<TrainLog>]| {
        let evals = evaluate_all(stack, &curve_cfgs)?;
        let runs = stack.runs();
        for (k, e) in evals.into_iter().enumerate() {
            let l = last[k].as_ref();
            curves[k].push(CurvePoint {
                update: runs[k].updates_done,
                mean_return: e.mean_return,
                violation_rate: e.violation_rate,
                lambda: l.map_or(runs[k].lambda(), |l| l.lambda),
                q_c: l.map_or(0.0, |l| l.q_c),
                q_thres: runs[k].q_thres,
            });
        }
        Ok::<(), PipelineError>(())
    };
    if cfg.curve_every > 0 {
        point(&mut stack, &last)?;
    }
    while stack.updates_done() < total {
        let until = (stack.updates_done() + every).min(total);
        stack
            .train_until(until, &mut |k, log| {
                if k == 0 {
                    bar.set(log.update);
                    bar.message(format!("{:.0} updates/s", log.updates_per_s));
                    tracing::info!(
                        update = log.update,
                        of = total,
                        run_updates_per_s = log.updates_per_s * jobs.len() as f64,
                        "stack training"
                    );
                }
                lambda_logs[k].push(LambdaPoint {
                    update: log.update,
                    lambda: log.lambda,
                    q_c: log.q_c,
                });
                last[k] = Some(log.clone());
            })
            .map_err(|e| match e {
                BcqlError::StackedDiverged { run, .. } => fail(run, e),
                e => fail(0, e),
            })?;
        if cfg.curve_every > 0 {
            point(&mut stack, &last)?;
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    let eval_cfgs: Vec<EvalConfig> = jobs
        .iter()
        .map(|j| EvalConfig::new(cfg.eval_episodes, j.seed))
        .collect();
    let evals = evaluate_all(&mut stack, &eval_cfgs)?;
    bar.finish();
    let mut out = Vec::with_capacity(jobs.len());
    let curves_logs = curves.into_iter().zip(lambda_logs);
    for (k, ((learner, eval), (curve, lambda_log))) in stack
        .into_runs()
        .into_iter()
        .zip(evals)
        .zip(curves_logs)
        .enumerate()
    {
        // each run's share of the stack's wall time
        let share = seconds / jobs.len() as f64;
        out.push(
            finish(&jobs[k], learner, eval, curve, lambda_log, share, work_dir)
                .map_err(|e| fail(k, e))?,
        );
    }
    Ok(out)
}

/// Run `f` over `items`, `workers` at a time (one libtorch thread each when more than one),
/// results in item order; the first error stops new work.
pub(crate) fn parallel<T: Sync, R: Send>(
    items: &[T],
    workers: usize,
    f: impl Fn(&T) -> Result<R, PipelineError> + Sync,
) -> Result<Vec<R>, PipelineError> {
    let workers = if rci_nn::default_device().is_cuda() {
        1
    } else {
        workers.min(items.len()).max(1)
    };
    let threads_before = tch::get_num_threads();
    if workers > 1 {
        tch::set_num_threads(1);
    }
    let out = pool(items, workers, f);
    if workers > 1 {
        tch::set_num_threads(threads_before);
    }
    out
}

/// Run `f` over `items` on `workers` threads, results in item order; the first error stops
/// new work. Leaves libtorch's threads as they are ([`parallel`] is for libtorch work here).
pub(crate) fn pool<T: Sync, R: Send>(
    items: &[T],
    workers: usize,
    f: impl Fn(&T) -> Result<R, PipelineError> + Sync,
) -> Result<Vec<R>, PipelineError> {
    let workers = workers.min(items.len()).max(1);
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<Option<Result<R, PipelineError>>>> =
        Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..workers {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(item) = items.get(i) else { break };
                    let r = f(item);
                    let failed = r.is_err();
                    out.lock().expect("no panics while locked")[i] = Some(r);
                    if failed {
                        next.store(items.len(), Ordering::SeqCst);
                        break;
                    }
                }
            });
        }
    });
    out.into_inner()
        .expect("no panics while locked")
        .into_iter()
        .flatten()
        .collect()
}

fn run_one(
    cfg: &PipelineConfig,
    batch: &TrajectoryBatch,
    costs: &[f32],
    job: &Job,
    work_dir: &Path,
    progress: &dyn Progress,
) -> Result<SeedRun, PipelineError> {
    let span = tracing::info_span!("bcql", method = %job.method, seed = job.seed);
    let _g = span.enter();
    let err = |source| PipelineError::Bcql {
        method: job.method,
        seed: job.seed,
        source,
    };
    let device = rci_nn::default_device();
    let bcfg = crate::learner_config(&cfg.bcql, &cfg.env, job.method, job.seed);
    let mut with_costs = batch.clone();
    with_costs.costs.copy_from_slice(costs);
    let data = Dataset::new(&with_costs, &bcfg, device).map_err(err)?;
    drop(with_costs);
    let mut learner = Bcql::new(
        bcfg.clone(),
        batch.obs_dim,
        batch.act_dim,
        job.budget,
        device,
    )
    .map_err(err)?;
    let eval_cfg = EvalConfig::new(cfg.eval_episodes, job.seed);
    let curve_cfg = EvalConfig::new(cfg.curve_episodes, job.seed);
    let total = bcfg.updates as u64;
    let bar = progress.stage(&format!("bcql {} s{}", job.method, job.seed), total);
    let start = std::time::Instant::now();
    let mut curve = Vec::new();
    let mut last: Option<TrainLog> = None;
    let mut lambda_log: Vec<LambdaPoint> = Vec::new();
    let every = if cfg.curve_every == 0 {
        total
    } else {
        cfg.curve_every as u64
    };
    let mut point = |learner: &Bcql, last: &Option<TrainLog>| {
        let e = evaluate(&cfg.env, &mut learner.agent(), &curve_cfg);
        let l = last.as_ref();
        curve.push(CurvePoint {
            update: learner.updates_done,
            mean_return: e.mean_return,
            violation_rate: e.violation_rate,
            lambda: l.map_or(learner.lambda(), |l| l.lambda),
            q_c: l.map_or(0.0, |l| l.q_c),
            q_thres: learner.q_thres,
        });
    };
    if cfg.curve_every > 0 {
        point(&learner, &last);
    }
    while learner.updates_done < total {
        let until = (learner.updates_done + every).min(total);
        learner
            .train_until(&data, until, &mut |log| {
                bar.set(log.update);
                bar.message(format!(
                    "lambda {:.3}, Qc {:.2}/{:.2}",
                    log.lambda, log.q_c, log.q_thres
                ));
                lambda_log.push(LambdaPoint {
                    update: log.update,
                    lambda: log.lambda,
                    q_c: log.q_c,
                });
                last = Some(log.clone());
            })
            .map_err(err)?;
        if cfg.curve_every > 0 {
            point(&learner, &last);
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    let eval = evaluate(&cfg.env, &mut learner.agent(), &eval_cfg);
    bar.finish();
    finish(job, learner, eval, curve, lambda_log, seconds, work_dir).map_err(err)
}

/// Save a trained run's checkpoint and assemble its record (`seconds`: its training time,
/// or its share of a stack's).
fn finish(
    job: &Job,
    learner: Bcql,
    eval: EvalResult,
    curve: Vec<CurvePoint>,
    lambda_log: Vec<LambdaPoint>,
    seconds: f64,
    work_dir: &Path,
) -> Result<SeedRun, BcqlError> {
    let checkpoint = work_dir.join(format!("bcql-{}-seed{}", job.method, job.seed));
    learner.save(&checkpoint)?;
    tracing::info!(
        method = %job.method,
        seed = job.seed,
        violation_rate = eval.violation_rate,
        mean_return = eval.mean_return,
        lambda = learner.lambda(),
        "evaluated"
    );
    let lambda_max = lambda_log
        .iter()
        .map(|p| p.lambda)
        .fold(learner.lambda(), f64::max);
    Ok(SeedRun {
        seed: job.seed,
        curve,
        final_lambda: learner.lambda(),
        q_thres: learner.q_thres,
        lambda_log,
        lambda_max,
        updates_per_s: learner.updates_done as f64 / seconds.max(1e-9),
        seconds,
        eval,
        checkpoint,
    })
}
