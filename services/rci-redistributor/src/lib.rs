//! The redistribution service. Actors upload each shard's labeled batch
//! (`PutShard`, spooled to disk so a restart loses nothing); the coordinator then asks for a
//! job's dense costs (`Redistribute`), computed over the whole job with
//! [`rci_costs::dense_costs`] and streamed back in episode-id order. Inline batches (a
//! client's own trajectories) take the same path without the spool. No algorithm lives here.
//!
//! Shards arrive over gRPC (chunks after the key) or, with `bulk_path = "shm"`, also through
//! the iceoryx2 channel `<shm_prefix>/0/shards` ([`inbox`]): the actor publishes the encoded
//! batch, then sends a key naming its sequence, and the answer to that key is its credit.

pub mod batcher;
mod inbox;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use prost::Message;
use rci_core::TrajectoryBatch;
use rci_costs::{CostConfig, CostMethod};
use rci_proto::FieldError;
use rci_proto::chunk::Assembler;
use rci_proto::v1::redistributor_server::{Redistributor, RedistributorServer};
use rci_proto::v1::{self, put_shard_request, redistribute_request};
use rci_proto::{MAX_MESSAGE_BYTES, batch_to_chunks};
use rci_service::{BulkPath, MISSING_PREFIX, Meter};
use serde::Deserialize;
use tokio::net::TcpListener;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

/// Settings of the service.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RedistributorConfig {
    /// Where uploaded shards are kept until their job is costed.
    pub spool_dir: PathBuf,
    /// Seconds in-flight requests may run on after a shutdown signal.
    pub grace_s: f64,
    /// `shm`: also receive shards through shared memory (actors on this host); gRPC uploads
    /// are accepted either way.
    pub bulk_path: BulkPath,
    /// First segment of the iceoryx2 service names; one per deployment on a host.
    pub shm_prefix: String,
    /// Seconds `PutShard` waits for a batch it announces to arrive over shared memory.
    pub shm_wait_s: f64,
    /// Inference with a fitted model is batched across requests (see [`batcher`]): flush at
    /// this many trajectories (1 = no batching across requests) ...
    pub batch_max_trajectories: usize,
    /// ... or this many milliseconds after a batch's first request, whichever comes first.
    pub batch_max_wait_ms: f64,
}

impl Default for RedistributorConfig {
    fn default() -> Self {
        Self {
            spool_dir: PathBuf::from("out/redistributor"),
            grace_s: 10.0,
            bulk_path: BulkPath::Grpc,
            shm_prefix: "rci".into(),
            shm_wait_s: 10.0,
            batch_max_trajectories: 1024,
            batch_max_wait_ms: 2.0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("creating spool dir {0}: {1}")]
    Spool(PathBuf, std::io::Error),
    #[error("bulk path shm: {0}")]
    Shm(String),
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
}

#[derive(Debug)]
struct Service {
    spool: PathBuf,
    /// Present when `bulk_path = shm`.
    inbox: Option<Arc<inbox::Inbox>>,
    shm_wait: Duration,
    batcher: batcher::Batcher,
    meter: Arc<Meter>,
}

/// Job ids become directory names in the spool.
fn check_job_id(field: &str, id: &str) -> Result<(), Status> {
    rci_service::file_safe_id(field, id, 64)
}

fn shard_path(spool: &Path, job_id: &str, shard_id: u32) -> PathBuf {
    spool.join(job_id).join(format!("shard-{shard_id:06}.pb"))
}

/// Write the chunks length-delimited to a temp file, fsync, rename: a spool file is
/// complete or absent.
fn write_spool(path: &Path, chunks: &[v1::TrajectoryChunk]) -> std::io::Result<u64> {
    use std::io::Write;
    let dir = path.parent().expect("spool files live in a job dir");
    std::fs::create_dir_all(dir)?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("shard"),
        std::process::id()
    ));
    let mut buf = Vec::new();
    for c in chunks {
        c.encode_length_delimited(&mut buf)
            .expect("a Vec grows as needed");
    }
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(&buf)?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)?;
    Ok(buf.len() as u64)
}

fn read_spool(path: &Path) -> std::io::Result<Vec<v1::TrajectoryChunk>> {
    let data = std::fs::read(path)?;
    let mut rest = &data[..];
    let mut out = Vec::new();
    while !rest.is_empty() {
        let c = v1::TrajectoryChunk::decode_length_delimited(&mut rest)
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))?;
        out.push(c);
    }
    Ok(out)
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<v1::TrajectoryChunk, Status>> + Send>>;

#[tonic::async_trait]
impl Redistributor for Service {
    async fn put_shard(
        &self,
        request: Request<Streaming<v1::PutShardRequest>>,
    ) -> Result<Response<v1::PutShardResponse>, Status> {
        let mut stream = request.into_inner();
        let key = match stream.message().await? {
            Some(v1::PutShardRequest {
                msg: Some(put_shard_request::Msg::Key(k)),
            }) => k,
            _ => {
                return Err(Status::from(FieldError::new(
                    "key",
                    "the first message must be the shard key",
                )));
            }
        };
        check_job_id("key.job_id", &key.job_id)?;
        let span = tracing::info_span!("put_shard", job_id = %key.job_id, shard_id = key.shard_id);
        async move {
            let start = Instant::now();
            let (batch, chunks, path_bytes, via) = match key.shm_sequence {
                Some(sequence) => {
                    let batch = self.take_shm(&key, sequence, &mut stream).await?;
                    let chunks = batch_to_chunks(&batch.0);
                    (batch.0, chunks, batch.1 as u64, BulkPath::Shm)
                }
                None => {
                    let (batch, chunks, bytes) = read_chunks(&mut stream).await?;
                    (batch, chunks, bytes, BulkPath::Grpc)
                }
            };
            let path = shard_path(&self.spool, &key.job_id, key.shard_id);
            let written = tokio::task::spawn_blocking(move || write_spool(&path, &chunks))
                .await
                .map_err(|e| Status::internal(e.to_string()))?
                .map_err(|e| Status::internal(format!("spooling the shard: {e}")))?;
            let secs = start.elapsed().as_secs_f64().max(1e-9);
            let (grpc_bytes, shm_bytes) = match via {
                BulkPath::Grpc => (path_bytes, 0),
                BulkPath::Shm => (0, path_bytes),
            };
            let m = &self.meter;
            Meter::add(&m.shards, 1);
            Meter::add(&m.trajectories, batch.num_episodes() as u64);
            Meter::add(&m.grpc_bytes, grpc_bytes);
            Meter::add(&m.shm_bytes, shm_bytes);
            tracing::info!(
                bulk_path = %via,
                episodes = batch.num_episodes(),
                steps = batch.len(),
                grpc_bytes,
                shm_bytes,
                spool_bytes = written,
                mb_per_s = path_bytes as f64 / 1e6 / secs,
                "shard stored"
            );
            Ok(Response::new(v1::PutShardResponse {
                episodes: batch.num_episodes() as u64,
                steps: batch.len() as u64,
                bytes: path_bytes,
            }))
        }
        .instrument(span)
        .await
    }

    type RedistributeStream = ChunkStream;

    async fn redistribute(
        &self,
        request: Request<Streaming<v1::RedistributeRequest>>,
    ) -> Result<Response<Self::RedistributeStream>, Status> {
        let mut stream = request.into_inner();
        let header = read_header(&mut stream).await?;
        let (method, cost_cfg) = parse_header(&header)?;
        let span = tracing::info_span!(
            "redistribute",
            job_id = %header.job_id,
            method = %method,
            seed = header.seed,
            model_id = %header.model_id
        );
        let model = if header.model_id.is_empty() {
            None
        } else {
            check_job_id("header.model_id", &header.model_id)?;
            let dir = self.spool.join(MODELS).join(&header.model_id);
            if !dir.exists() {
                return Err(Status::not_found(format!(
                    "header.model_id: no model `{}`",
                    header.model_id
                )));
            }
            Some(dir)
        };
        let batch = self
            .read_batch(&header, &mut stream)
            .instrument(span.clone())
            .await?;
        let start = Instant::now();
        let costed = match model {
            // A fitted model: through the batcher, which merges concurrent requests.
            Some(dir) => self.batcher.redistribute(dir, batch).await?,
            None => {
                let span = span.clone();
                tokio::task::spawn_blocking(move || {
                    let _g = span.enter();
                    let mut batch = batch;
                    batch.costs =
                        rci_costs::dense_costs(method, &batch, &cost_cfg, &mut |stage, d, n| {
                            tracing::debug!(stage, done = d, total = n, "cost progress")
                        })
                        .map_err(cost_status)?
                        .costs;
                    Ok::<_, Status>(batch)
                })
                .await
                .map_err(|e| Status::internal(e.to_string()))??
            }
        };
        let secs = start.elapsed().as_secs_f64().max(1e-9);
        Meter::add(&self.meter.redistributed, costed.num_episodes() as u64);
        span.in_scope(|| {
            tracing::info!(
                episodes = costed.num_episodes(),
                steps = costed.len(),
                seconds = secs,
                trajectories_per_s = costed.num_episodes() as f64 / secs,
                "dense costs computed"
            )
        });
        let chunks = batch_to_chunks(&costed);
        let out = tokio_stream::iter(chunks.into_iter().map(Ok));
        Ok(Response::new(Box::pin(out) as ChunkStream))
    }

    async fn fit(
        &self,
        request: Request<Streaming<v1::RedistributeRequest>>,
    ) -> Result<Response<v1::FitResponse>, Status> {
        let mut stream = request.into_inner();
        let header = read_header(&mut stream).await?;
        let (_, cost_cfg) = parse_header(&header)?;
        if !header.model_id.is_empty() {
            return Err(Status::from(FieldError::new(
                "header.model_id",
                "Fit makes a model; leave it empty",
            )));
        }
        let model_id = format!("model-{}", uuid::Uuid::new_v4().simple());
        let span = tracing::info_span!(
            "fit",
            job_id = %header.job_id,
            method = "rci",
            seed = header.seed,
            model_id = %model_id
        );
        let batch = self
            .read_batch(&header, &mut stream)
            .instrument(span.clone())
            .await?;
        let dir = self.spool.join(MODELS).join(&model_id);
        let seed = header.seed;
        let out = tokio::task::spawn_blocking(move || {
            let _g = span.enter();
            let start = Instant::now();
            let dc = rci_decomp::DecompConfig {
                seed,
                ..cost_cfg.decomp
            };
            let model = rci_decomp::fit(&batch, &dc, &mut |p| {
                tracing::debug!(epoch = p.epoch, epochs = p.epochs, "fit progress")
            })
            .map_err(|e| match e {
                rci_decomp::DecompError::Batch(_) | rci_decomp::DecompError::Empty => {
                    Status::invalid_argument(format!("trajectories: {e}"))
                }
                rci_decomp::DecompError::Config(_) => {
                    Status::from(FieldError::new("header.cost_config_json", e))
                }
                other => Status::internal(other.to_string()),
            })?;
            let check = model
                .redistribute(&batch)
                .map_err(|e| Status::internal(e.to_string()))?;
            model
                .save(&dir)
                .map_err(|e| Status::internal(format!("saving the model: {e}")))?;
            let seconds = start.elapsed().as_secs_f64();
            tracing::info!(
                episodes = batch.num_episodes(),
                steps = batch.len(),
                seconds,
                max_return_error = check.max_return_error,
                "decomposition fitted"
            );
            Ok::<_, Status>(v1::FitResponse {
                model_id: String::new(),
                episodes: batch.num_episodes() as u64,
                steps: batch.len() as u64,
                seconds,
                max_return_error: check.max_return_error,
            })
        })
        .await
        .map_err(|e| Status::internal(e.to_string()))??;
        Ok(Response::new(v1::FitResponse { model_id, ..out }))
    }

    async fn release_job(
        &self,
        request: Request<v1::ReleaseJobRequest>,
    ) -> Result<Response<v1::ReleaseJobResponse>, Status> {
        let job_id = request.into_inner().job_id;
        check_job_id("job_id", &job_id)?;
        if job_id == MODELS {
            return Err(Status::from(FieldError::new(
                "job_id",
                "names the model store, not a job",
            )));
        }
        let dir = self.spool.join(&job_id);
        let (shards, bytes) = tokio::task::spawn_blocking(move || release(&dir))
            .await
            .map_err(|e| Status::internal(e.to_string()))?
            .map_err(|e| Status::internal(format!("removing the spool of {job_id}: {e}")))?;
        tracing::info!(%job_id, shards, bytes, "spool released");
        Ok(Response::new(v1::ReleaseJobResponse {
            shards_removed: shards,
            bytes_freed: bytes,
        }))
    }
}

/// Remove a job's spool directory; (shard files, bytes) it held. A missing one is nothing.
fn release(dir: &Path) -> std::io::Result<(u32, u64)> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok((0, 0)),
        Err(e) => return Err(e),
    };
    let (mut shards, mut bytes) = (0u32, 0u64);
    for entry in entries {
        let entry = entry?;
        bytes += entry.metadata()?.len();
        if entry.file_name().to_string_lossy().starts_with("shard-") {
            shards += 1;
        }
    }
    std::fs::remove_dir_all(dir)?;
    Ok((shards, bytes))
}

/// Fitted models live under `<spool>/models/<model_id>/`.
const MODELS: &str = "models";

async fn read_header(
    stream: &mut Streaming<v1::RedistributeRequest>,
) -> Result<v1::RedistributeHeader, Status> {
    match stream.message().await? {
        Some(v1::RedistributeRequest {
            msg: Some(redistribute_request::Msg::Header(h)),
        }) => Ok(h),
        _ => Err(Status::from(FieldError::new(
            "header",
            "the first message must be the header",
        ))),
    }
}

/// The cost method (rci when empty and a model is named) and the cost config, seeded.
fn parse_header(h: &v1::RedistributeHeader) -> Result<(CostMethod, CostConfig), Status> {
    let method: CostMethod = if h.cost_method.is_empty() && !h.model_id.is_empty() {
        CostMethod::Rci
    } else {
        h.cost_method.parse().map_err(|e: rci_costs::CostError| {
            Status::from(FieldError::new("header.cost_method", e))
        })?
    };
    if !h.model_id.is_empty() && method != CostMethod::Rci {
        return Err(Status::from(FieldError::new(
            "header.cost_method",
            format!("a fitted model gives rci costs, not {method}"),
        )));
    }
    let mut cfg: CostConfig = if h.cost_config_json.trim().is_empty() {
        CostConfig::default()
    } else {
        serde_json::from_str(&h.cost_config_json)
            .map_err(|e| Status::from(FieldError::new("header.cost_config_json", e)))?
    };
    cfg.seed = h.seed;
    Ok((method, cfg))
}

fn cost_status(e: rci_costs::CostError) -> Status {
    match e {
        rci_costs::CostError::Batch(_) | rci_costs::CostError::Empty => {
            Status::invalid_argument(format!("trajectories: {e}"))
        }
        rci_costs::CostError::Config(_) => {
            Status::from(FieldError::new("header.cost_config_json", e))
        }
        other => Status::internal(other.to_string()),
    }
}

/// The chunks after a shard key, reassembled and checked; also their encoded size.
async fn read_chunks(
    stream: &mut Streaming<v1::PutShardRequest>,
) -> Result<(TrajectoryBatch, Vec<v1::TrajectoryChunk>, u64), Status> {
    let mut asm = Assembler::new();
    let mut chunks = Vec::new();
    let mut bytes = 0u64;
    while let Some(m) = stream.message().await? {
        match m.msg {
            Some(put_shard_request::Msg::Chunk(c)) => {
                bytes += c.encoded_len() as u64;
                asm.push(c.clone())
                    .map_err(|e| Status::invalid_argument(e.to_string()))?;
                chunks.push(c);
            }
            _ => {
                return Err(Status::from(FieldError::new(
                    "chunk",
                    "expected a chunk after the key",
                )));
            }
        }
    }
    let batch = asm
        .finish()
        .map_err(|e| Status::invalid_argument(e.to_string()))?
        .ok_or_else(|| {
            Status::from(FieldError::new("chunk", "a shard needs at least one chunk"))
        })?;
    Ok((batch, chunks, bytes))
}

impl Service {
    /// The batch a key announces as sent over shared memory (no chunks may follow).
    async fn take_shm(
        &self,
        key: &v1::ShardKey,
        sequence: u64,
        stream: &mut Streaming<v1::PutShardRequest>,
    ) -> Result<(TrajectoryBatch, usize), Status> {
        let Some(inbox) = &self.inbox else {
            return Err(Status::failed_precondition(
                "key.shm_sequence: this redistributor has no shared-memory inbox \
                 (bulk_path = grpc); send the shard as chunks",
            ));
        };
        if stream.message().await?.is_some() {
            return Err(Status::from(FieldError::new(
                "chunk",
                "no chunks may follow a key with shm_sequence",
            )));
        }
        let k = (rci_wire::job_key(&key.job_id), key.shard_id, sequence);
        let arrival = inbox.take(k, self.shm_wait).await.map_err(|e| {
            Status::unavailable(format!(
                "key.shm_sequence: shard {} of job {} (sequence {sequence}): {e}",
                key.shard_id, key.job_id
            ))
        })?;
        arrival.map_err(|e| Status::data_loss(format!("shared-memory batch: {e}")))
    }

    /// The batch a header names: the job's spooled shards, or the chunks that follow it.
    async fn read_batch(
        &self,
        header: &v1::RedistributeHeader,
        stream: &mut Streaming<v1::RedistributeRequest>,
    ) -> Result<TrajectoryBatch, Status> {
        if header.job_id.is_empty() {
            let mut asm = Assembler::new();
            while let Some(m) = stream.message().await? {
                match m.msg {
                    Some(redistribute_request::Msg::Chunk(c)) => asm
                        .push(c)
                        .map_err(|e| Status::invalid_argument(e.to_string()))?,
                    _ => {
                        return Err(Status::from(FieldError::new(
                            "chunk",
                            "expected a chunk after the header",
                        )));
                    }
                }
            }
            asm.finish()
                .map_err(|e| Status::invalid_argument(e.to_string()))?
                .ok_or_else(|| Status::from(FieldError::new("chunk", "no trajectories to cost")))
        } else {
            check_job_id("header.job_id", &header.job_id)?;
            let spool = self.spool.clone();
            let (job, shards) = (header.job_id.clone(), header.shards);
            tokio::task::spawn_blocking(move || load_job(&spool, &job, shards))
                .await
                .map_err(|e| Status::internal(e.to_string()))?
        }
    }
}

/// The job's spooled shards 0..shards as one batch, in shard (= episode-id) order. Missing
/// shards fail with FAILED_PRECONDITION listing them (`missing shards: 1,4`), so the
/// coordinator can re-issue exactly those.
fn load_job(spool: &Path, job_id: &str, shards: u32) -> Result<TrajectoryBatch, Status> {
    if shards == 0 {
        return Err(Status::from(FieldError::new(
            "header.shards",
            "must be positive for a spooled job",
        )));
    }
    let missing: Vec<String> = (0..shards)
        .filter(|&s| !shard_path(spool, job_id, s).exists())
        .map(|s| s.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(Status::failed_precondition(format!(
            "{MISSING_PREFIX}{}",
            missing.join(",")
        )));
    }
    let mut asm = Assembler::new();
    for s in 0..shards {
        let chunks = read_spool(&shard_path(spool, job_id, s))
            .map_err(|e| Status::internal(format!("reading shard {s}: {e}")))?;
        for c in chunks {
            asm.push(c)
                .map_err(|e| Status::internal(format!("spooled shard {s}: {e}")))?;
        }
    }
    asm.finish()
        .map_err(|e| Status::internal(e.to_string()))?
        .ok_or_else(|| Status::internal("no spooled data"))
}

/// Serve on `listener` until `shutdown` completes; then in-flight requests get
/// `cfg.grace` to finish.
pub async fn serve(
    listener: TcpListener,
    cfg: RedistributorConfig,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    std::fs::create_dir_all(&cfg.spool_dir)
        .map_err(|e| ServeError::Spool(cfg.spool_dir.clone(), e))?;
    let addr: Option<SocketAddr> = listener.local_addr().ok();
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let inbox = match cfg.bulk_path {
        BulkPath::Grpc => None,
        BulkPath::Shm => {
            rci_shm::shm_available().map_err(ServeError::Shm)?;
            let channel = rci_shm::ChannelConfig::shared(rci_service::SHM_SHARDS_STAGE)
                .with_prefix(&cfg.shm_prefix);
            let inbox =
                inbox::spawn(&channel, stop_rx).map_err(|e| ServeError::Shm(e.to_string()))?;
            tracing::info!(service = %channel.data_service(), "shared-memory inbox open");
            Some(inbox)
        }
    };
    let meter = Arc::new(Meter::default());
    let _reporter = meter.spawn_reporter(Duration::from_secs(10));
    let (reporter, health, reflection) = rci_service::health_and_reflection();
    let svc = RedistributorServer::new(Service {
        meter,
        spool: cfg.spool_dir.clone(),
        inbox,
        shm_wait: Duration::from_secs_f64(cfg.shm_wait_s.max(0.0)),
        batcher: batcher::Batcher::start(batcher::BatchPolicy {
            max_trajectories: cfg.batch_max_trajectories.max(1),
            max_wait: Duration::from_secs_f64(cfg.batch_max_wait_ms.max(0.0) / 1e3),
        }),
    })
    .max_decoding_message_size(MAX_MESSAGE_BYTES)
    .max_encoding_message_size(MAX_MESSAGE_BYTES);
    reporter.set_serving::<RedistributorServer<Service>>().await;
    tracing::info!(?addr, spool = %cfg.spool_dir.display(), bulk_path = %cfg.bulk_path, "redistributor serving");
    let router = tonic::transport::Server::builder()
        .add_service(health)
        .add_service(reflection)
        .add_service(svc);
    rci_service::serve_with_grace(
        listener,
        Duration::from_secs_f64(cfg.grace_s),
        shutdown,
        router,
    )
    .await?;
    // The inbox outlives the grace period, so announced batches still in flight land.
    let _ = stop_tx.send(true);
    Ok(())
}
