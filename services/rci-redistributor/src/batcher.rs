//! LSTM inference batched across requests (and so across jobs and clients).
//!
//! Requests that apply a fitted model (`Redistribute` with a `model_id`: label-my-trajectories
//! clients, jobs costed with a shared model) are queued to one inference thread. It forms a
//! batch from the first waiting request plus whatever else arrives, and flushes it when
//!
//! * the batch holds `max_trajectories` trajectories (then the forward passes are as wide as
//!   `rci_decomp`'s own minibatches, 1,024 by default, and waiting longer gains nothing), or
//! * `max_wait` has passed since the first request of the batch arrived (2 ms by default: a
//!   lone request pays at most that in latency).
//!
//! A flushed batch is split by model; each model's requests are concatenated into one
//! `TrajectoryBatch`, redistributed once (length-sorted minibatches inside `rci_decomp`), and
//! each request gets back the cost rows of its own trajectories. Redistribution is per
//! trajectory, so return equivalence holds per request exactly as it would alone. Loaded
//! models stay in a small cache: a saved model never changes (`Fit` makes a new id).

use std::path::PathBuf;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use rci_core::TrajectoryBatch;
use rci_decomp::ReturnDecomposer;
use tokio::sync::oneshot;

/// How cross-request batches are formed and flushed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchPolicy {
    /// Flush once a batch holds this many trajectories; 1 turns batching across requests off.
    pub max_trajectories: usize,
    /// Flush this long after the batch's first request arrived.
    pub max_wait: Duration,
}

/// Why a request got no costs. Only [`RedistributeError::Trajectories`] is the caller's
/// fault (INVALID_ARGUMENT); the others are the service's (INTERNAL).
#[derive(Debug, Clone, thiserror::Error)]
pub enum RedistributeError {
    /// The request's trajectories do not fit the model (dimensions, lengths, values).
    #[error("trajectories: {0}")]
    Trajectories(String),
    /// The model saved for the job could not be loaded.
    #[error("loading the model: {0}")]
    Model(String),
    #[error("the inference thread has stopped")]
    Stopped,
    #[error("the inference thread dropped the request")]
    Dropped,
}

impl From<RedistributeError> for tonic::Status {
    fn from(e: RedistributeError) -> Self {
        match e {
            RedistributeError::Trajectories(_) => tonic::Status::invalid_argument(e.to_string()),
            _ => tonic::Status::internal(e.to_string()),
        }
    }
}

/// Models kept loaded; beyond this the least recently used is dropped.
const MODEL_CACHE: usize = 8;

/// The request's batch comes back with its costs (or why there are none).
type Reply = oneshot::Sender<(TrajectoryBatch, Result<Vec<f32>, RedistributeError>)>;

struct Request {
    model_dir: PathBuf,
    batch: TrajectoryBatch,
    reply: Reply,
}

/// The handle services hold; cloning shares the one inference thread.
#[derive(Debug, Clone)]
pub struct Batcher {
    tx: mpsc::Sender<Request>,
}

/// One flushed inference batch, as the metrics see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Flush {
    pub requests: usize,
    pub trajectories: usize,
    pub seconds: f64,
}

impl Batcher {
    /// Start the inference thread.
    pub fn start(policy: BatchPolicy) -> Self {
        Self::start_observed(policy, |_| {})
    }

    /// Start the inference thread; `on_flush` sees every flushed batch.
    pub fn start_observed(policy: BatchPolicy, on_flush: impl Fn(Flush) + Send + 'static) -> Self {
        let (tx, rx) = mpsc::channel();
        std::thread::Builder::new()
            .name("rci-inference".into())
            .spawn(move || run(rx, policy, on_flush))
            .expect("spawning the inference thread");
        Self { tx }
    }

    /// `batch` with its cost column replaced by the dense costs of the model saved in
    /// `model_dir`.
    pub async fn redistribute(
        &self,
        model_dir: PathBuf,
        batch: TrajectoryBatch,
    ) -> Result<TrajectoryBatch, RedistributeError> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Request {
                model_dir,
                batch,
                reply,
            })
            .map_err(|_| RedistributeError::Stopped)?;
        let (mut batch, costs) = rx.await.map_err(|_| RedistributeError::Dropped)?;
        batch.costs = costs?;
        Ok(batch)
    }
}

fn run(rx: mpsc::Receiver<Request>, policy: BatchPolicy, on_flush: impl Fn(Flush)) {
    let mut models: Vec<(PathBuf, ReturnDecomposer)> = Vec::new();
    // Ends when every Batcher handle (the service) is gone.
    let size = |r: &Request| r.batch.num_episodes();
    while let Some(pending) =
        rci_service::batch::gather(&rx, policy.max_trajectories, policy.max_wait, size)
    {
        let trajectories: usize = pending.iter().map(size).sum();
        let requests = pending.len();
        let start = Instant::now();
        // Group by model, keeping arrival order inside a group.
        let mut groups: Vec<(PathBuf, Vec<Request>)> = Vec::new();
        for r in pending {
            match groups.iter_mut().find(|(d, _)| *d == r.model_dir) {
                Some((_, g)) => g.push(r),
                None => groups.push((r.model_dir.clone(), vec![r])),
            }
        }
        for (dir, group) in groups {
            let model = match cached(&mut models, &dir) {
                Ok(m) => m,
                Err(e) => {
                    for r in group {
                        let _ = r.reply.send((r.batch, Err(e.clone())));
                    }
                    continue;
                }
            };
            serve_group(model, group);
        }
        let secs = start.elapsed().as_secs_f64().max(1e-9);
        tracing::debug!(
            requests,
            trajectories,
            seconds = secs,
            trajectories_per_s = trajectories as f64 / secs,
            "inference batch flushed"
        );
        on_flush(Flush {
            requests,
            trajectories,
            seconds: secs,
        });
    }
}

/// The model saved at `dir`, loading it on first use.
fn cached<'a>(
    models: &'a mut Vec<(PathBuf, ReturnDecomposer)>,
    dir: &PathBuf,
) -> Result<&'a ReturnDecomposer, RedistributeError> {
    if let Some(i) = models.iter().position(|(d, _)| d == dir) {
        // Most recently used goes last.
        let m = models.remove(i);
        models.push(m);
    } else {
        let m = ReturnDecomposer::load(dir).map_err(|e| RedistributeError::Model(e.to_string()))?;
        if models.len() >= MODEL_CACHE {
            models.remove(0);
        }
        models.push((dir.clone(), m));
    }
    Ok(&models.last().expect("just pushed").1)
}

/// Redistribute a group of requests for one model in one call, and answer each.
fn serve_group(model: &ReturnDecomposer, group: Vec<Request>) {
    if group.len() == 1 {
        let r = group.into_iter().next().expect("one request");
        let out = model
            .redistribute(&r.batch)
            .map(|d| d.costs)
            .map_err(|e| RedistributeError::Trajectories(e.to_string()));
        let _ = r.reply.send((r.batch, out));
        return;
    }
    let first = &group[0].batch;
    let mut all = TrajectoryBatch::new(first.obs_dim, first.act_dim);
    let mut ranges = Vec::with_capacity(group.len());
    let mut joined = Vec::with_capacity(group.len());
    for r in group {
        let start = all.len();
        // A request whose shape differs from the group's is answered on its own.
        match all.extend(&r.batch) {
            Ok(()) => {
                ranges.push(start..all.len());
                joined.push(r);
            }
            Err(_) => serve_group(model, vec![r]),
        }
    }
    match model.redistribute(&all) {
        Ok(d) => {
            for (r, range) in joined.into_iter().zip(ranges) {
                let _ = r.reply.send((r.batch, Ok(d.costs[range].to_vec())));
            }
        }
        Err(e) => {
            // One bad request must not fail the others: answer each on its own.
            tracing::debug!(error = %e, "batched inference failed; retrying requests one by one");
            for r in joined {
                serve_group(model, vec![r]);
            }
        }
    }
}
