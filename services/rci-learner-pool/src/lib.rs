//! Learner services as a sweep's trainer ([`rci_pipeline::StackTrainer`]), so `rci sweep` and
//! `rci protocol` can spread their stacks over a cluster (`--cluster`).
//!
//! * **One stack, one TrainMany**: the sweep hands over a stack as it would train it here;
//!   the request carries the sweep's own configuration (`bcql_config_json`), each run's budget
//!   d, seed and dataset, in the sweep's order, so the learner trains the same stacked model.
//! * **As many stacks at once as learners**: a stack goes to a free learner; one that just
//!   failed waits out a back-off first.
//! * **Datasets sent once per learner** (PutDataset, content-addressed there), **checkpoints
//!   fetched back** (GetCheckpoint) into the sweep's cache, where the sweep evaluates them as
//!   its own: the cache is the same whoever trained, so a resumed sweep may mix the two.
//! * **Failures retried**: a learner that dies, restarts or shuts down mid-stack answers
//!   UNAVAILABLE (or the connection drops); the same request goes out again, to it or another
//!   learner. It names the same runs (a run id is the dataset's bytes and the spec), so a
//!   learner that shares the data dir resumes from the last checkpoint; another trains the
//!   stack again. A learner that failed rests (0.5 s, doubling to 10 s, per learner) before
//!   it is tried again. A stack waits as long as some learner's last try succeeded (it may
//!   be busy with another stack); it fails only when every learner has been failing for
//!   [`GIVE_UP`].

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

use rci_pipeline::{PipelineError, StackRun, StackTrainer, learner_config_for};
use rci_proto::MAX_MESSAGE_BYTES;
use rci_proto::v1::{self, learner_client::LearnerClient};
use rci_service::{AuthChannel, Security};
use tonic::{Code, Status};

/// How long a stack goes on trying while every learner fails, before the sweep fails.
pub const GIVE_UP: Duration = Duration::from_secs(600);
/// A learner's rest after its failed tries in a row: doubling from the first to the last.
const BACKOFF: (Duration, Duration) = (Duration::from_millis(500), Duration::from_secs(10));
/// Bytes per PutDataset message.
const CHUNK: usize = 1 << 20;

#[derive(Debug, thiserror::Error)]
pub enum PoolError {
    #[error("no learner addresses given")]
    Empty,
    #[error("learner {0}: {1}")]
    Address(String, rci_service::SecurityError),
    #[error("starting the client runtime: {0}")]
    Runtime(std::io::Error),
}

/// One learner service.
struct Learner {
    addr: String,
    client: LearnerClient<AuthChannel>,
    /// Datasets it holds: the XXH3 of a file's bytes -> its path there.
    sent: Mutex<HashMap<u64, String>>,
}

/// Which learners are free, until when a failed one rests, and how many tries in a row each
/// one failed (0: its last try succeeded, or none was made).
struct Slots {
    free: Vec<usize>,
    rest_until: Vec<Instant>,
    failures: Vec<u32>,
}

/// Learner services that train a sweep's stacks; see the crate docs.
pub struct LearnerPool {
    rt: tokio::runtime::Runtime,
    learners: Vec<Learner>,
    slots: Mutex<Slots>,
    freed: Condvar,
}

impl std::fmt::Debug for LearnerPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let addrs: Vec<&str> = self.learners.iter().map(|l| l.addr.as_str()).collect();
        f.debug_struct("LearnerPool")
            .field("learners", &addrs)
            .finish()
    }
}

/// How a failed try goes on.
enum Failure {
    /// The learner went away or is busy: the same request again, later or elsewhere.
    Retry(String),
    /// The learner no longer has a dataset it was sent: send it again, then retry.
    Resend(String),
    /// The request itself is wrong: retrying cannot help.
    Fatal(String),
}

fn classify(what: &str, s: &Status) -> Failure {
    let msg = format!("{what}: {} ({:?})", s.message(), s.code());
    match s.code() {
        Code::Unavailable
        | Code::Aborted
        | Code::Cancelled
        | Code::Unknown
        | Code::DeadlineExceeded
        | Code::ResourceExhausted => Failure::Retry(msg),
        Code::InvalidArgument if s.message().contains("dataset_path") => Failure::Resend(msg),
        _ => Failure::Fatal(msg),
    }
}

impl LearnerPool {
    /// A pool of the learners at `addrs` (`host:port` or URIs), reached with `security`'s TLS
    /// CA and internal token. Connections open on first use, so a learner still starting is
    /// no error here.
    pub fn new(addrs: &[String], security: &Security) -> Result<Self, PoolError> {
        if addrs.is_empty() {
            return Err(PoolError::Empty);
        }
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .map_err(PoolError::Runtime)?;
        let _guard = rt.enter();
        let learners = addrs
            .iter()
            .map(|addr| {
                let bad = |e| PoolError::Address(addr.clone(), e);
                let channel = security
                    .endpoint(addr)
                    .map_err(bad)?
                    .connect_timeout(Duration::from_secs(5))
                    // a learner that vanished mid-stack is noticed without waiting for TCP
                    .http2_keep_alive_interval(Duration::from_secs(10))
                    .keep_alive_timeout(Duration::from_secs(20))
                    .keep_alive_while_idle(true)
                    .connect_lazy();
                let channel = security
                    .authorize(channel, rci_service::Audience::Internal)
                    .map_err(bad)?;
                Ok(Learner {
                    addr: addr.clone(),
                    client: LearnerClient::new(channel)
                        .max_decoding_message_size(MAX_MESSAGE_BYTES)
                        .max_encoding_message_size(MAX_MESSAGE_BYTES),
                    sent: Mutex::new(HashMap::new()),
                })
            })
            .collect::<Result<Vec<_>, PoolError>>()?;
        let n = learners.len();
        drop(_guard);
        Ok(Self {
            rt,
            learners,
            slots: Mutex::new(Slots {
                free: (0..n).collect(),
                rest_until: vec![Instant::now(); n],
                failures: vec![0; n],
            }),
            freed: Condvar::new(),
        })
    }

    pub fn addrs(&self) -> Vec<&str> {
        self.learners.iter().map(|l| l.addr.as_str()).collect()
    }

    /// A free learner, waiting for one; among the free, one not resting, else the one whose
    /// rest ends first.
    fn take(&self) -> usize {
        let mut s = self.slots.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            let now = Instant::now();
            let soonest = s
                .free
                .iter()
                .enumerate()
                .min_by_key(|&(_, &i)| s.rest_until[i])
                .map(|(at, &i)| (at, s.rest_until[i]));
            match soonest {
                Some((at, until)) if until <= now => return s.free.swap_remove(at),
                Some((_, until)) => {
                    s = self
                        .freed
                        .wait_timeout(s, until - now)
                        .unwrap_or_else(|e| e.into_inner())
                        .0;
                }
                None => s = self.freed.wait(s).unwrap_or_else(|e| e.into_inner()),
            }
        }
    }

    /// Give learner `i` back after a try that succeeded or not; a failed one rests first.
    /// Returns whether every learner's last try failed.
    fn give(&self, i: usize, ok: bool) -> bool {
        let mut s = self.slots.lock().unwrap_or_else(|e| e.into_inner());
        if ok {
            s.failures[i] = 0;
        } else {
            s.failures[i] += 1;
            let doublings = (s.failures[i] - 1).min(16);
            let rest = (BACKOFF.0 * 2u32.pow(doublings)).min(BACKOFF.1);
            s.rest_until[i] = Instant::now() + rest;
        }
        s.free.push(i);
        self.freed.notify_all();
        s.failures.iter().all(|&f| f > 0)
    }

    /// One try of a stack on learner `l`: send what it lacks, TrainMany, fetch the
    /// checkpoints.
    async fn try_stack(
        &self,
        l: &Learner,
        specs: &[v1::TrainSpec],
        files: &[(PathBuf, u64)],
        runs: &[StackRun<'_>],
    ) -> Result<Vec<f64>, Failure> {
        let mut specs = specs.to_vec();
        for (spec, (file, hash)) in specs.iter_mut().zip(files) {
            spec.dataset_path = self.send(l, file, *hash).await?;
        }
        let request = v1::TrainManyRequest {
            dataset_path: String::new(),
            specs,
        };
        let answer = l
            .client
            .clone()
            .train_many(request)
            .await
            .map_err(|s| classify("TrainMany", &s))?
            .into_inner();
        if answer.runs.len() != runs.len() {
            return Err(Failure::Fatal(format!(
                "TrainMany answered {} runs for {}",
                answer.runs.len(),
                runs.len()
            )));
        }
        for (r, run) in answer.runs.iter().zip(runs) {
            fetch_checkpoint(l, &r.run_id, &run.checkpoint).await?;
        }
        Ok(answer.runs.iter().map(|r| r.lambda_max).collect())
    }

    /// The path on `l` of the dataset file `file` (XXH3 `hash`), sending it if `l` does not
    /// hold it yet.
    async fn send(&self, l: &Learner, file: &Path, hash: u64) -> Result<String, Failure> {
        if let Some(p) = l.sent.lock().unwrap_or_else(|e| e.into_inner()).get(&hash) {
            return Ok(p.clone());
        }
        let bytes = std::fs::read(file)
            .map_err(|e| Failure::Fatal(format!("reading {}: {e}", file.display())))?;
        let chunks: Vec<v1::DatasetChunk> = bytes
            .chunks(CHUNK)
            .map(|c| v1::DatasetChunk { data: c.to_vec() })
            .collect();
        let answer = l
            .client
            .clone()
            .put_dataset(tokio_stream::iter(chunks))
            .await
            .map_err(|s| match classify("PutDataset", &s) {
                // a dataset the learner refuses will not become acceptable by retrying
                Failure::Resend(m) => Failure::Fatal(m),
                f => f,
            })?
            .into_inner();
        tracing::info!(learner = %l.addr, file = %file.display(), bytes = answer.bytes, "dataset sent");
        l.sent
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(hash, answer.dataset_path.clone());
        Ok(answer.dataset_path)
    }
}

/// Write run `run_id`'s checkpoint from `l` into `dest` (beside it first, then renamed into
/// place): the files `Bcql::save` wrote, without the learner's `run.json`.
async fn fetch_checkpoint(l: &Learner, run_id: &str, dest: &Path) -> Result<(), Failure> {
    let io = |e: std::io::Error| Failure::Fatal(format!("writing {}: {e}", dest.display()));
    let mut stream = l
        .client
        .clone()
        .get_checkpoint(v1::GetCheckpointRequest {
            run_id: run_id.to_string(),
        })
        .await
        .map_err(|s| classify("GetCheckpoint", &s))?
        .into_inner();
    let mut files: Vec<(String, Vec<u8>)> = Vec::new();
    while let Some(c) = stream
        .message()
        .await
        .map_err(|s| classify("GetCheckpoint", &s))?
    {
        let plain =
            !c.file.is_empty() && c.file != "." && c.file != ".." && !c.file.contains(['/', '\\']);
        if !plain {
            return Err(Failure::Fatal(format!(
                "GetCheckpoint named a file `{}`",
                c.file
            )));
        }
        if files.last().is_none_or(|(name, _)| *name != c.file) {
            files.push((c.file.clone(), Vec::new()));
        }
        let buf = &mut files.last_mut().expect("pushed").1;
        if c.offset != buf.len() as u64 {
            return Err(Failure::Retry(format!(
                "GetCheckpoint: {} jumped to offset {} at {}",
                c.file,
                c.offset,
                buf.len()
            )));
        }
        buf.extend_from_slice(&c.data);
    }
    let mut fresh = dest.as_os_str().to_owned();
    fresh.push(".incoming");
    let fresh = PathBuf::from(fresh);
    let _ = std::fs::remove_dir_all(&fresh);
    std::fs::create_dir_all(&fresh).map_err(io)?;
    for (name, bytes) in files {
        if name != rci_pipeline::RUN_FILE {
            std::fs::write(fresh.join(name), bytes).map_err(io)?;
        }
    }
    let _ = std::fs::remove_dir_all(dest);
    std::fs::rename(&fresh, dest).map_err(io)
}

impl StackTrainer for LearnerPool {
    fn slots(&self) -> usize {
        self.learners.len()
    }

    fn train_stack(&self, runs: &[StackRun<'_>]) -> Result<Vec<f64>, PipelineError> {
        let trainer = format!("the learners {}", self.addrs().join(", "));
        let fail = |reason: String| PipelineError::Trainer {
            trainer: trainer.clone(),
            reason,
        };
        let Some(first) = runs.first() else {
            return Ok(Vec::new());
        };
        let config = serde_json::to_string(first.base)?;
        let mut specs = Vec::with_capacity(runs.len());
        let mut files = Vec::with_capacity(runs.len());
        for (k, r) in runs.iter().enumerate() {
            // the learner applies seed, horizon and multiplier from the dataset itself: it must
            // come to the configuration this sweep would train
            let there = learner_config_for(
                r.base,
                r.dataset.env.episode_len(),
                r.dataset.method,
                r.seed,
            );
            if there != r.cfg || serde_json::to_string(r.base)? != config {
                return Err(fail(format!(
                    "run {k} ({}, seed {}): a learner would train it with another \
                     configuration (the dataset's horizon is {}, the sweep's {})",
                    r.dataset.method,
                    r.seed,
                    r.dataset.env.episode_len(),
                    r.cfg.episode_len
                )));
            }
            // the file's hash names it on the learners: read each file of the stack once
            let hash = match files.iter().find(|(p, _)| *p == r.dataset.path) {
                Some(&(_, h)) => h,
                None => xxhash_rust::xxh3::xxh3_64(&std::fs::read(&r.dataset.path)?),
            };
            files.push((r.dataset.path.clone(), hash));
            specs.push(v1::TrainSpec {
                budget_percentile: 0.0,
                preset: String::new(),
                updates: 0,
                // the sweep evaluates from the checkpoint itself
                eval_episodes: 0,
                seed: r.seed,
                learner: String::new(),
                eval_env: None,
                bcql_config_json: config.clone(),
                budget: Some(r.d),
                dataset_path: String::new(),
            });
        }
        let mut failing_since: Option<Instant> = None;
        for attempt in 1.. {
            let i = self.take();
            let l = &self.learners[i];
            let t = Instant::now();
            let span = tracing::info_span!("stack on learner", learner = %l.addr, runs = runs.len(), attempt);
            let outcome =
                span.in_scope(|| self.rt.block_on(self.try_stack(l, &specs, &files, runs)));
            match outcome {
                Ok(lambda_max) => {
                    tracing::info!(learner = %l.addr, runs = runs.len(), seconds = t.elapsed().as_secs_f64(), "stack trained");
                    self.give(i, true);
                    return Ok(lambda_max);
                }
                Err(Failure::Fatal(why)) => {
                    // the learner answered: it is up
                    self.give(i, true);
                    return Err(fail(format!("{}: {why}", l.addr)));
                }
                Err(Failure::Retry(why) | Failure::Resend(why)) => {
                    // what it held may be gone with it (a restart on a fresh data dir)
                    l.sent.lock().unwrap_or_else(|e| e.into_inner()).clear();
                    tracing::warn!(learner = %l.addr, attempt, error = %why, "stack failed on a learner; trying again");
                    let all_failing = self.give(i, false);
                    let since = *failing_since.get_or_insert_with(Instant::now);
                    if !all_failing {
                        // another learner is up (perhaps busy): wait for it
                        failing_since = None;
                    } else if since.elapsed() >= GIVE_UP {
                        return Err(fail(format!(
                            "every learner has failed for {} s; the last try, on {}: {why}",
                            GIVE_UP.as_secs(),
                            l.addr
                        )));
                    }
                }
            }
        }
        unreachable!("the loop returns")
    }
}
