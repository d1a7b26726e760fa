//! The inference thread: `Act` calls queue here, a flush is gathered like the
//! redistributor's ([`rci_service::batch::gather`]: up to `max_rows` rows or `max_wait` after
//! the first call), split by (run, deterministic), and each group's states go through one
//! forward pass; every call gets back the rows of its own states, in order.
//!
//! With `deterministic` the latent is 0, so a row's action does not depend on what it was
//! batched with: merging is invisible to the caller (a test checks it bit for bit). Other
//! calls act as the training's evaluation did (OSRL's `act` by default), drawing each row's
//! latent from the policy's seeded stream, so their distribution is the same batched or not.

use std::path::PathBuf;
use std::sync::mpsc;
use std::time::Instant;

use rci_bcql::{Bcql, BcqlAgent, EvalLatent};
use rci_proto::v1;
use tokio::sync::oneshot;

use crate::{BatchOptions, PolicyStore};

/// Policies kept loaded; beyond this the least recently used is dropped.
const POLICY_CACHE: usize = 8;

/// Why a call got no actions.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ActError {
    /// A field of the request is wrong (INVALID_ARGUMENT).
    #[error("{0}")]
    Invalid(rci_proto::FieldError),
    /// No servable policy of that name (NOT_FOUND).
    #[error("{0}")]
    NotFound(String),
    /// The checkpoint is there but does not load (INTERNAL).
    #[error("loading the policy: {0}")]
    Load(String),
    #[error("the inference thread has stopped")]
    Stopped,
}

impl From<ActError> for tonic::Status {
    fn from(e: ActError) -> Self {
        match e {
            ActError::Invalid(f) => f.into(),
            ActError::NotFound(m) => tonic::Status::not_found(m),
            _ => tonic::Status::internal(e.to_string()),
        }
    }
}

/// One flushed forward pass group, as the metrics see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Flush {
    pub requests: usize,
    pub rows: usize,
    pub seconds: f64,
}

enum Request {
    Act {
        run: String,
        obs: Vec<f32>,
        rows: usize,
        deterministic: bool,
        reply: oneshot::Sender<Result<v1::ActResponse, ActError>>,
    },
    Describe {
        run: String,
        reply: oneshot::Sender<Result<v1::PolicyInfo, ActError>>,
    },
}

impl Request {
    fn rows(&self) -> usize {
        match self {
            Request::Act { rows, .. } => *rows,
            Request::Describe { .. } => 0,
        }
    }
}

/// The handle the gRPC service holds; cloning shares the one inference thread.
#[derive(Debug, Clone)]
pub struct PolicyBatcher {
    tx: mpsc::Sender<Request>,
    default_run: Option<String>,
}

impl PolicyBatcher {
    /// Start the inference thread; `on_flush` sees every forward pass.
    pub fn start(
        store: PolicyStore,
        opts: BatchOptions,
        on_flush: impl Fn(Flush) + Send + 'static,
    ) -> Self {
        let (tx, rx) = mpsc::channel();
        let default_run = store.default_run.clone();
        std::thread::Builder::new()
            .name("rci-policy".into())
            .spawn(move || run(rx, store, opts, on_flush))
            .expect("spawning the policy inference thread");
        Self { tx, default_run }
    }

    /// The run an `ActRequest.run_id` names (empty = the server's one policy); the id's form
    /// is checked at the door (`grpc.rs`).
    pub fn resolve(&self, run_id: &str) -> Result<String, ActError> {
        if run_id.is_empty() {
            return self.default_run.clone().ok_or_else(|| {
                ActError::Invalid(rci_proto::FieldError::new(
                    "run_id",
                    "is required (this server serves many runs)",
                ))
            });
        }
        Ok(run_id.to_string())
    }

    /// Actions for `rows` states (`obs`, row-major).
    pub async fn act(
        &self,
        run: String,
        obs: Vec<f32>,
        rows: usize,
        deterministic: bool,
    ) -> Result<v1::ActResponse, ActError> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Request::Act {
                run,
                obs,
                rows,
                deterministic,
                reply,
            })
            .map_err(|_| ActError::Stopped)?;
        rx.await.map_err(|_| ActError::Stopped)?
    }

    pub async fn describe(&self, run: String) -> Result<v1::PolicyInfo, ActError> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Request::Describe { run, reply })
            .map_err(|_| ActError::Stopped)?;
        rx.await.map_err(|_| ActError::Stopped)?
    }
}

struct Loaded {
    run: String,
    agent: BcqlAgent,
    info: v1::PolicyInfo,
}

fn load(store: &PolicyStore, run: &str) -> Result<Loaded, ActError> {
    let dir: PathBuf = store.root.join(run);
    let servable = dir.join(rci_bcql::checkpoint::STATE_FILE).is_file()
        && store.marker.as_ref().is_none_or(|m| dir.join(m).is_file());
    if !servable {
        return Err(ActError::NotFound(format!(
            "policy `{run}`: no finished run or checkpoint of that name"
        )));
    }
    let learner =
        Bcql::load(&dir, rci_nn::default_device()).map_err(|e| ActError::Load(e.to_string()))?;
    let env_json = crate::recorded_env(&dir);
    let agent = learner.agent();
    let info = v1::PolicyInfo {
        run_id: run.to_string(),
        obs_dim: agent.obs_dim as u32,
        act_dim: agent.act_dim as u32,
        max_action: agent.actor().max_action,
        final_lambda: agent.lambda(),
        env_json,
        updates: learner.updates_done,
    };
    tracing::info!(
        run_id = run,
        obs_dim = info.obs_dim,
        act_dim = info.act_dim,
        "policy loaded"
    );
    Ok(Loaded {
        run: run.to_string(),
        agent,
        info,
    })
}

/// The policy `run`, loading it on first use (most recently used last).
fn cached<'a>(
    cache: &'a mut Vec<Loaded>,
    store: &PolicyStore,
    run: &str,
) -> Result<&'a Loaded, ActError> {
    if let Some(i) = cache.iter().position(|l| l.run == run) {
        let l = cache.remove(i);
        cache.push(l);
    } else {
        let l = load(store, run)?;
        if cache.len() >= POLICY_CACHE {
            cache.remove(0);
        }
        cache.push(l);
    }
    Ok(cache.last().expect("just pushed"))
}

type ActReply = oneshot::Sender<Result<v1::ActResponse, ActError>>;

/// One queued call's states, its row count and where its answer goes.
type Call = (Vec<f32>, usize, ActReply);

fn run(
    rx: mpsc::Receiver<Request>,
    store: PolicyStore,
    opts: BatchOptions,
    on_flush: impl Fn(Flush),
) {
    let mut cache: Vec<Loaded> = Vec::new();
    // Ends when every handle (the service) is gone.
    while let Some(pending) =
        rci_service::batch::gather(&rx, opts.max_rows, opts.max_wait, Request::rows)
    {
        // Group the Act calls by (run, deterministic), keeping arrival order in a group.
        let mut groups: Vec<((String, bool), Vec<Call>)> = Vec::new();
        for r in pending {
            match r {
                Request::Describe { run, reply } => {
                    let _ = reply.send(cached(&mut cache, &store, &run).map(|l| l.info.clone()));
                }
                Request::Act {
                    run,
                    obs,
                    rows,
                    deterministic,
                    reply,
                } => {
                    let key = (run, deterministic);
                    match groups.iter_mut().find(|(k, _)| *k == key) {
                        Some((_, g)) => g.push((obs, rows, reply)),
                        None => groups.push((key, vec![(obs, rows, reply)])),
                    }
                }
            }
        }
        for ((run, deterministic), group) in groups {
            let policy = match cached(&mut cache, &store, &run) {
                Ok(p) => p,
                Err(e) => {
                    for (_, _, reply) in group {
                        let _ = reply.send(Err(e.clone()));
                    }
                    continue;
                }
            };
            let start = Instant::now();
            let requests = group.len();
            let rows = act_group(policy, deterministic, group);
            on_flush(Flush {
                requests,
                rows,
                seconds: start.elapsed().as_secs_f64(),
            });
        }
    }
}

/// One forward pass for every call of the group whose states fit the policy; calls that do
/// not fit are refused on their own. Returns the rows computed.
fn act_group(policy: &Loaded, deterministic: bool, group: Vec<Call>) -> usize {
    let (s, a) = (policy.agent.obs_dim, policy.agent.act_dim);
    let mut obs = Vec::new();
    let mut joined = Vec::with_capacity(group.len());
    for (o, rows, reply) in group {
        if o.len() != rows * s {
            let _ = reply.send(Err(ActError::Invalid(rci_proto::FieldError::new(
                "observations",
                format!(
                    "holds {} floats; policy `{}` takes rows * obs_dim = {rows} * {s}",
                    o.len(),
                    policy.run
                ),
            ))));
            continue;
        }
        obs.extend_from_slice(&o);
        joined.push((rows, reply));
    }
    let n: usize = joined.iter().map(|(r, _)| r).sum();
    if n == 0 {
        return 0;
    }
    // not deterministic: the latent rule the training evaluated with
    let latent = if deterministic {
        EvalLatent::Zero
    } else {
        policy.agent.latent
    };
    let mut out = vec![0f32; n * a];
    policy.agent.act_with(latent, &obs, n, &mut out);
    let mut at = 0;
    for (rows, reply) in joined {
        let _ = reply.send(Ok(v1::ActResponse {
            actions: out[at * a..(at + rows) * a].to_vec(),
            rows: rows as u32,
            act_dim: a as u32,
        }));
        at += rows;
    }
    n
}
