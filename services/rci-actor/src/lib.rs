//! The rollout actor. It serves `rci.v1.Actor` (roll out on demand, stream the labeled batch
//! back) and runs a work loop against the coordinator: register, heartbeat, pull a shard
//! lease, roll it out and label it with [`rci_rollout::generate`], upload the batch to the
//! redistributor, record the shard done. The generation is the library's; this crate only
//! moves work and data.
//!
//! The upload goes as gRPC chunks, or with `bulk_path = "shm"` as one iceoryx2 sample on the
//! redistributor's channel followed by a key-only `PutShard` naming its sequence. One shard
//! is in flight at a time: the answer to that `PutShard` is the credit for the next.

use std::pin::Pin;
use std::time::{Duration, Instant};

use prost::Message;
use rci_core::TrajectoryBatch;
use rci_env_rpc::JobEnv;
use rci_proto::FieldError;
use rci_proto::v1::actor_registry_client::ActorRegistryClient;
use rci_proto::v1::actor_server::{Actor, ActorServer};
use rci_proto::v1::redistributor_client::RedistributorClient;
use rci_proto::v1::{self, put_shard_request};
use rci_proto::{MAX_MESSAGE_BYTES, batch_to_chunks};
use rci_rollout::GenerateConfig;
pub use rci_service::BulkPath;
use rci_service::Meter;
use rci_service::{Audience, AuthChannel};
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};
use tracing::Instrument;

rci_service::service_config! {
    /// Settings of an actor.
    pub struct ActorConfig, flags ActorFlags {
        /// Coordinator address (`host:port` or a URI).
        coordinator: String = "127.0.0.1:50051".into(),
        /// Redistributor address.
        redistributor: String = "127.0.0.1:50053".into(),
        /// A name for logs.
        name: String = "actor".into(),
        /// How batches reach the redistributor (`grpc`, or `shm` on one host).
        bulk_path: BulkPath = BulkPath::Grpc,
        /// First segment of the iceoryx2 service names; the redistributor's must match.
        shm_prefix: String = "rci".into(),
        /// Rollout threads; 0 = every core.
        threads: usize = 0,
        /// Pause between pulls when there is no work, in milliseconds.
        poll_ms: u64 = 200,
        /// Seconds a shard in flight may take to finish after a shutdown signal; after that
        /// its lease is handed back.
        grace_s: f64 = 10.0,
        /// Whether to pull work from the coordinator (false: serve `RunRollouts` only).
        pull_work: bool = true,
        /// Address of the Prometheus `/metrics` endpoint (e.g. 0.0.0.0:9464); unset = off.
        metrics_listen: Option<String> = None,
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("bulk path shm: {0}")]
    Shm(String),
    #[error("bad address `{0}`: {1}")]
    Address(String, String),
    #[error("thread pool: {0}")]
    Pool(String),
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("metrics: {0}")]
    Metrics(#[from] rci_service::metrics::MetricError),
    #[error("security: {0}")]
    Security(#[from] rci_service::SecurityError),
}

#[derive(Debug)]
struct Service {
    pool: std::sync::Arc<rayon::ThreadPool>,
    meter: std::sync::Arc<Meter>,
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<v1::TrajectoryChunk, Status>> + Send>>;

/// Roll out `cfg` (its shard) on `pool`, logging throughput.
async fn roll_out(
    pool: std::sync::Arc<rayon::ThreadPool>,
    cfg: GenerateConfig<JobEnv>,
    meter: std::sync::Arc<Meter>,
) -> Result<TrajectoryBatch, Status> {
    tokio::task::spawn_blocking(move || {
        let start = Instant::now();
        let b = pool.install(|| rci_rollout::generate_with(&cfg, &rci_rollout::Builtin, &|_| {}));
        let secs = start.elapsed().as_secs_f64().max(1e-9);
        if let Ok(b) = &b {
            Meter::add(&meter.env_steps, b.len() as u64);
            Meter::add(&meter.trajectories, b.num_episodes() as u64);
            tracing::info!(
                episodes = b.num_episodes(),
                steps = b.len(),
                env_steps_per_s = b.len() as f64 / secs,
                trajectories_per_s = b.num_episodes() as f64 / secs,
                "rolled out"
            );
        }
        b
    })
    .await
    .map_err(|e| Status::internal(e.to_string()))?
    .map_err(|e| Status::internal(format!("rollout: {e}")))
}

fn shard_config(
    generate: Option<&v1::GenerateSpec>,
    start: u64,
    end: u64,
) -> Result<GenerateConfig<JobEnv>, Status> {
    let spec = generate.ok_or_else(|| Status::from(FieldError::new("generate", "is required")))?;
    let mut cfg = rci_env_rpc::spec::job_config(spec, "generate")?;
    if start >= end || end > cfg.episodes {
        return Err(Status::from(FieldError::new(
            "episode_start",
            format!(
                "range {start}..{end} is empty or outside 0..{}",
                cfg.episodes
            ),
        )));
    }
    cfg.shard = Some(start..end);
    Ok(cfg)
}

#[tonic::async_trait]
impl Actor for Service {
    type RunRolloutsStream = ChunkStream;

    async fn run_rollouts(
        &self,
        request: Request<v1::RunRolloutsRequest>,
    ) -> Result<Response<Self::RunRolloutsStream>, Status> {
        let r = request.into_inner();
        let cfg = shard_config(r.generate.as_ref(), r.episode_start, r.episode_end)?;
        let span = tracing::info_span!(
            "run_rollouts",
            env = cfg.env.name(),
            seed = cfg.seed,
            start = r.episode_start,
            end = r.episode_end
        );
        let batch = roll_out(self.pool.clone(), cfg, self.meter.clone())
            .instrument(span)
            .await?;
        let chunks = batch_to_chunks(&batch);
        Ok(Response::new(
            Box::pin(tokio_stream::iter(chunks.into_iter().map(Ok))) as ChunkStream,
        ))
    }
}

/// A channel to the coordinator or the redistributor as configured: TLS when `tls_ca` is
/// set, the internal token on every call.
async fn connect(
    cfg: &ActorConfig,
    addr: &str,
) -> Result<AuthChannel, Box<dyn std::error::Error + Send + Sync>> {
    let sec = cfg.security();
    let channel = sec
        .endpoint(addr)?
        .connect_timeout(Duration::from_secs(2))
        .connect()
        .await?;
    Ok(sec.authorize(channel, Audience::Internal)?)
}

/// Serve `rci.v1.Actor` on `listener` and, if configured, pull work until `shutdown`.
pub async fn serve(
    listener: TcpListener,
    cfg: ActorConfig,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let mut server = cfg.security().server()?;
    for a in [&cfg.coordinator, &cfg.redistributor] {
        cfg.security()
            .endpoint(a)
            .map_err(|e| ServeError::Address(a.clone(), e.to_string()))?;
    }
    let pool = std::sync::Arc::new(
        rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.threads)
            .build()
            .map_err(|e| ServeError::Pool(e.to_string()))?,
    );
    let bulk = match cfg.bulk_path {
        BulkPath::Grpc => Bulk::Grpc,
        BulkPath::Shm => {
            rci_shm::shm_available().map_err(ServeError::Shm)?;
            let channel = rci_shm::ChannelConfig::shared(rci_service::SHM_SHARDS_STAGE)
                .with_prefix(&cfg.shm_prefix);
            let publisher = rci_shm::BulkPublisher::create(&channel)
                .map_err(|e| ServeError::Shm(e.to_string()))?;
            tracing::info!(service = %channel.data_service(), "shared-memory publisher open");
            Bulk::Shm(std::sync::Arc::new(ShmSender::new(publisher)))
        }
    };
    tracing::info!(bulk_path = %cfg.bulk_path, "shards go to the redistributor over {}", cfg.bulk_path);
    let (stop_tx, stop_rx) = watch::channel(false);
    let grace = Duration::from_secs_f64(cfg.grace_s.max(0.0));
    let meter = std::sync::Arc::new(Meter::default());
    let _reporter = meter.spawn_reporter(METER_EVERY);
    let metrics = rci_service::Metrics::new("actor");
    metrics.meter(&meter)?;
    rci_service::metrics::watch_dev_shm(&metrics)?;
    let _metrics_endpoint =
        rci_service::metrics::maybe_serve(cfg.metrics_listen.as_deref(), &metrics).await?;
    // The work loop runs inside this future (not spawned), so dropping `serve` stops it too:
    // a crashed actor leaves its lease to expire, as a killed process would.
    let worker = {
        let (cfg, pool, rx, meter) = (cfg.clone(), pool.clone(), stop_rx.clone(), meter.clone());
        async move {
            if cfg.pull_work {
                work_loop(cfg, pool, bulk, meter, rx).await;
            }
        }
    };
    let (reporter, health, reflection) = rci_service::health_and_reflection();
    reporter.set_serving::<ActorServer<Service>>().await;
    let svc = ActorServer::new(Service {
        pool,
        meter: meter.clone(),
    })
    .max_decoding_message_size(MAX_MESSAGE_BYTES)
    .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let router = server
        .add_service(health)
        .add_service(reflection)
        .add_service(svc);
    tracing::info!(addr = ?listener.local_addr().ok(), name = %cfg.name, "actor serving");
    let signal = async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    };
    // The loop bounds its in-flight shard by the grace period itself.
    let (served, ()) = tokio::join!(
        rci_service::serve_with_grace(listener, grace, signal, router),
        worker
    );
    served?;
    Ok(())
}

/// How often the `throughput` line is logged.
const METER_EVERY: Duration = Duration::from_secs(10);

/// Wait until `stop` turns true (or its sender is gone).
async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

/// The upload path, opened once at start-up.
#[derive(Debug, Clone)]
enum Bulk {
    Grpc,
    Shm(std::sync::Arc<ShmSender>),
}

/// The iceoryx2 publisher and this process's sequence numbers. Sequences start at a random
/// base so two actors (or a restarted one) never announce the same (job, shard, sequence).
#[derive(Debug)]
struct ShmSender {
    publisher: rci_shm::BulkPublisher,
    next: std::sync::atomic::AtomicU64,
}

impl ShmSender {
    fn new(publisher: rci_shm::BulkPublisher) -> Self {
        use std::hash::BuildHasher;
        // std's per-process random hasher keys: no RNG dependency needed for a nonce.
        let base = std::collections::hash_map::RandomState::new().hash_one(std::process::id())
            & !0xFFFF_FFFF;
        Self {
            publisher,
            next: std::sync::atomic::AtomicU64::new(base),
        }
    }

    /// Publish `batch` for `(job_id, shard)`; returns its sequence and payload bytes.
    fn send(
        &self,
        batch: &TrajectoryBatch,
        job_id: &str,
        shard: u32,
    ) -> Result<(u64, u64), Status> {
        if self.publisher.subscribers() == 0 {
            return Err(Status::unavailable(format!(
                "no redistributor is subscribed to shared-memory channel {}",
                self.publisher.config().data_service()
            )));
        }
        let sequence = self.next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let ids = rci_wire::BatchIds {
            job_id: rci_wire::job_key(job_id),
            shard,
            sequence,
        };
        let header = self
            .publisher
            .send(batch, ids)
            .map_err(|e| Status::internal(format!("shared-memory send: {e}")))?;
        Ok((sequence, header.payload_len))
    }
}

/// What a shard needs besides its lease: the rollout threads, the upload path, the counters.
struct Worker {
    pool: std::sync::Arc<rayon::ThreadPool>,
    bulk: Bulk,
    meter: std::sync::Arc<Meter>,
}

async fn work_loop(
    cfg: ActorConfig,
    pool: std::sync::Arc<rayon::ThreadPool>,
    bulk: Bulk,
    meter: std::sync::Arc<Meter>,
    mut stop: watch::Receiver<bool>,
) {
    let poll = Duration::from_millis(cfg.poll_ms.max(10));
    let grace = Duration::from_secs_f64(cfg.grace_s.max(0.0));
    let worker = Worker { pool, bulk, meter };
    // Connect and register, retrying until the coordinator is up.
    let (mut registry, actor_id, heartbeat) = loop {
        if *stop.borrow() {
            return;
        }
        match register(&cfg).await {
            Ok(x) => break x,
            Err(e) => {
                tracing::warn!(error = %e, "coordinator not reachable; retrying");
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                    _ = stopped(&mut stop) => return,
                }
            }
        }
    };
    tracing::info!(%actor_id, "registered");
    // The lease being worked on: heartbeats extend it and nothing else, so a lease this
    // actor gave up on but could not hand back expires (see HeartbeatRequest.working_on).
    let working_on: std::sync::Arc<std::sync::Mutex<Option<v1::HeldLease>>> = Default::default();
    let hb = {
        let (mut client, id, mut stop) = (registry.clone(), actor_id.clone(), stop.clone());
        let working_on = working_on.clone();
        tokio::spawn(async move {
            loop {
                tokio::select! {
                    _ = tokio::time::sleep(heartbeat) => {}
                    _ = stopped(&mut stop) => return,
                }
                let held = working_on.lock().unwrap_or_else(|p| p.into_inner()).clone();
                let r = client
                    .heartbeat(v1::HeartbeatRequest {
                        actor_id: id.clone(),
                        working_on: held,
                    })
                    .await;
                if let Err(e) = r {
                    tracing::warn!(error = %e, "heartbeat failed");
                }
            }
        })
    };
    let mut redistributor: Option<RedistributorClient<AuthChannel>> = None;
    loop {
        if *stop.borrow() {
            break;
        }
        let lease = match registry
            .pull_work(v1::PullWorkRequest {
                actor_id: actor_id.clone(),
            })
            .await
        {
            Ok(r) => r.into_inner().lease,
            Err(e) => {
                tracing::warn!(error = %e, "pull failed");
                None
            }
        };
        let Some(lease) = lease else {
            tokio::select! {
                _ = tokio::time::sleep(poll) => {}
                _ = stopped(&mut stop) => break,
            }
            continue;
        };
        let span = tracing::info_span!(
            "shard",
            job_id = %lease.job_id,
            shard_id = lease.shard_id,
            attempt = lease.attempt,
            env = lease.generate.as_ref().map(|g| g.env.as_str()).unwrap_or(""),
            seed = lease.generate.as_ref().map_or(0, |g| g.seed),
        );
        let set_working = |l: Option<&v1::ShardLease>| {
            *working_on.lock().unwrap_or_else(|p| p.into_inner()) = l.map(|l| v1::HeldLease {
                job_id: l.job_id.clone(),
                shard_id: l.shard_id,
                attempt: l.attempt,
            });
        };
        set_working(Some(&lease));
        let outcome = {
            let work = run_shard(
                &cfg,
                &worker,
                &mut redistributor,
                &mut registry,
                &actor_id,
                &lease,
            )
            .instrument(span.clone());
            tokio::pin!(work);
            tokio::select! {
                r = &mut work => Some(r),
                _ = stopped(&mut stop) => {
                    match tokio::time::timeout(grace, &mut work).await {
                        Ok(r) => {
                            span.in_scope(|| tracing::info!(outcome = "finished_in_grace", "shard in flight at shutdown"));
                            Some(r)
                        }
                        Err(_) => None,
                    }
                }
            }
        };
        // done with it, or about to hand it back: no more heartbeats for this lease
        set_working(None);
        let failure = match outcome {
            Some(Ok(())) => continue,
            Some(Err(e)) => e.to_string(),
            None => "shut down before the shard finished".to_string(),
        };
        span.in_scope(
            || tracing::warn!(error = %failure, outcome = "released", "shard given back"),
        );
        let _ = registry
            .fail_shard(v1::FailShardRequest {
                actor_id: actor_id.clone(),
                job_id: lease.job_id.clone(),
                shard_id: lease.shard_id,
                attempt: lease.attempt,
                error: failure,
            })
            .await;
    }
    hb.abort();
    tracing::info!("work loop stopped");
}

async fn register(
    cfg: &ActorConfig,
) -> Result<
    (ActorRegistryClient<AuthChannel>, String, Duration),
    Box<dyn std::error::Error + Send + Sync>,
> {
    let channel = connect(cfg, &cfg.coordinator).await?;
    let mut client = ActorRegistryClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let r = client
        .register(v1::RegisterRequest {
            name: cfg.name.clone(),
            threads: cfg.threads as u32,
        })
        .await?
        .into_inner();
    let hb = Duration::from_millis(r.heartbeat_interval_ms.max(50));
    Ok((client, r.actor_id, hb))
}

async fn run_shard(
    cfg: &ActorConfig,
    worker: &Worker,
    redistributor: &mut Option<RedistributorClient<AuthChannel>>,
    registry: &mut ActorRegistryClient<AuthChannel>,
    actor_id: &str,
    lease: &v1::ShardLease,
) -> Result<(), Status> {
    let gen_cfg = shard_config(
        lease.generate.as_ref(),
        lease.episode_start,
        lease.episode_end,
    )?;
    let Worker { pool, bulk, meter } = worker;
    let mut batch = roll_out(pool.clone(), gen_cfg, meter.clone()).await?;
    let start = Instant::now();
    // A redistributor that is down (restarting after a crash) is not the shard's fault: keep
    // the lease (the heartbeats go on) and retry the upload, instead of giving the shard back
    // and spending one of its attempts. Found by the compose crash test: uploads failing in
    // 4 ms each burnt all 5 attempts of a shard in the 1.5 s a killed redistributor took to
    // come back, and failed the job.
    let mut backoff = UPLOAD_RETRY_FIRST;
    let (grpc_bytes, shm_bytes) = loop {
        let (back, sent) = upload(cfg, bulk, redistributor, lease, batch).await?;
        batch = back;
        match sent {
            Ok(bytes) => break bytes,
            Err(e)
                if e.code() == tonic::Code::Unavailable
                    && start.elapsed() + backoff < UPLOAD_RETRY_FOR =>
            {
                tracing::warn!(error = %e, retry_in_s = backoff.as_secs_f64(), "redistributor unavailable; retrying the upload");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(UPLOAD_RETRY_MAX);
            }
            Err(e) => return Err(e),
        }
    };
    Meter::add(&meter.shards, 1);
    Meter::add(&meter.grpc_bytes, grpc_bytes);
    Meter::add(&meter.shm_bytes, shm_bytes);
    let secs = start.elapsed().as_secs_f64().max(1e-9);
    tracing::info!(
        bulk_path = %cfg.bulk_path,
        grpc_bytes,
        shm_bytes,
        mb_per_s = (grpc_bytes + shm_bytes) as f64 / 1e6 / secs,
        "shard uploaded"
    );
    let done = registry
        .complete_shard(v1::CompleteShardRequest {
            actor_id: actor_id.to_string(),
            job_id: lease.job_id.clone(),
            shard_id: lease.shard_id,
            attempt: lease.attempt,
            episodes: batch.num_episodes() as u64,
            steps: batch.len() as u64,
        })
        .await?
        .into_inner();
    tracing::info!(recorded = done.recorded, "shard complete");
    Ok(())
}

/// How long an upload is retried while the redistributor is unavailable (it restarts in
/// seconds, and the lease lives on through heartbeats), and the backoff between tries.
const UPLOAD_RETRY_FOR: Duration = Duration::from_secs(30);
const UPLOAD_RETRY_FIRST: Duration = Duration::from_millis(100);
const UPLOAD_RETRY_MAX: Duration = Duration::from_secs(2);

/// One upload of a shard's batch to the redistributor by the configured bulk path,
/// connecting first when there is no connection. The batch comes back with the bytes sent
/// (gRPC, shared memory) or the upload's error; after an error the connection is dropped, so
/// the next try reconnects to a restarted redistributor. The outer error loses the batch (the
/// encoding task panicked).
async fn upload(
    cfg: &ActorConfig,
    bulk: &Bulk,
    redistributor: &mut Option<RedistributorClient<AuthChannel>>,
    lease: &v1::ShardLease,
    batch: TrajectoryBatch,
) -> Result<(TrajectoryBatch, Result<(u64, u64), Status>), Status> {
    if redistributor.is_none() {
        match connect(cfg, &cfg.redistributor).await {
            Ok(ch) => {
                *redistributor = Some(
                    RedistributorClient::new(ch)
                        .max_decoding_message_size(MAX_MESSAGE_BYTES)
                        .max_encoding_message_size(MAX_MESSAGE_BYTES),
                )
            }
            Err(e) => {
                let e = Status::unavailable(format!("redistributor: {e}"));
                return Ok((batch, Err(e)));
            }
        }
    }
    let client = redistributor.as_mut().expect("connected above");
    let key = |shm_sequence| v1::PutShardRequest {
        msg: Some(put_shard_request::Msg::Key(v1::ShardKey {
            job_id: lease.job_id.clone(),
            shard_id: lease.shard_id,
            shm_sequence,
            episode_start: lease.episode_start,
            episode_end: lease.episode_end,
        })),
    };
    let end = |messages| v1::PutShardRequest {
        msg: Some(put_shard_request::Msg::End(rci_proto::stream_end::end(
            messages,
        ))),
    };
    let (batch, put, grpc_bytes, shm_bytes) = match bulk {
        Bulk::Grpc => {
            let chunks = batch_to_chunks(&batch);
            let bytes: usize = chunks.iter().map(Message::encoded_len).sum();
            let n = chunks.len();
            let msgs = std::iter::once(key(None))
                .chain(chunks.into_iter().map(|c| v1::PutShardRequest {
                    msg: Some(put_shard_request::Msg::Chunk(c)),
                }))
                .chain(std::iter::once(end(n)));
            let put = client.put_shard(tokio_stream::iter(msgs)).await;
            (batch, put, bytes as u64, 0)
        }
        Bulk::Shm(sender) => {
            let (job, shard, sender) = (lease.job_id.clone(), lease.shard_id, sender.clone());
            // Encoding straight into the loan is synchronous and CPU-bound: off the runtime.
            let (batch, sent) = tokio::task::spawn_blocking(move || {
                let r = sender.send(&batch, &job, shard);
                (batch, r)
            })
            .await
            .map_err(|e| Status::internal(e.to_string()))?;
            let (sequence, bytes) = match sent {
                Ok(s) => s,
                Err(e) => return Ok((batch, Err(e))),
            };
            let put = client
                .put_shard(tokio_stream::iter([key(Some(sequence)), end(0)]))
                .await;
            (batch, put, 0, bytes)
        }
    };
    if put.is_err() {
        // Reconnect next time: the redistributor may have restarted.
        *redistributor = None;
    }
    Ok((batch, put.map(|_| (grpc_bytes, shm_bytes))))
}
