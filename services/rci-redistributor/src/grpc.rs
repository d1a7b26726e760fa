//! The `Redistributor` gRPC service: `PutShard` into the spool (or the shared-memory
//! inbox), `Redistribute` over a spooled job or an inline batch, `Fit`, `Release`.

use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use prost::Message;
use rci_core::TrajectoryBatch;
use rci_costs::{CostConfig, CostMethod};
use rci_proto::FieldError;
use rci_proto::batch_to_chunks;
use rci_proto::chunk::Assembler;
use rci_proto::stream_end;
use rci_proto::v1::redistributor_server::Redistributor;
use rci_proto::v1::{self, put_shard_request, redistribute_request};
use rci_service::{BulkPath, Meter};
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::spool::{
    MODELS, RELEASED, check_shards, load_job, load_shard, release, shard_path, tombstone,
    write_spool, write_tombstone,
};
use crate::{batcher, inbox};

type ChunkStream = Pin<Box<dyn Stream<Item = Result<v1::TrajectoryChunk, Status>> + Send>>;

#[derive(Debug)]
pub(crate) struct Service {
    pub(crate) spool: PathBuf,
    /// Present when `bulk_path = shm`.
    pub(crate) inbox: Option<Arc<inbox::Inbox>>,
    pub(crate) shm_wait: Duration,
    pub(crate) batcher: batcher::Batcher,
    /// Where fits and the learned methods' costs run: one long-lived thread
    /// ([`rci_service::TorchWorkers`]), so fits queue behind each other.
    pub(crate) torch: rci_service::TorchWorkers,
    pub(crate) meter: Arc<Meter>,
}

/// Job ids become directory names in the spool.
fn check_job_id(field: &str, id: &str) -> Result<(), Status> {
    rci_service::file_safe_id(field, id, 64)
}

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
        if key.job_id == MODELS || key.job_id == RELEASED {
            return Err(Status::from(FieldError::new(
                "key.job_id",
                format!(
                    "`{}` is a reserved name of the spool, not a job",
                    key.job_id
                ),
            )));
        }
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
            check_episode_ids(&key, &batch)?;
            let path = shard_path(&self.spool, &key.job_id, key.shard_id);
            let (spool, job_id) = (self.spool.clone(), key.job_id.clone());
            // Written, then checked against the job's release: whichever comes first, the
            // shard of a released job does not stay (release writes its tombstone before it
            // removes the job's directory).
            let written = tokio::task::spawn_blocking(move || {
                let n = write_spool(&path, &chunks)?;
                if tombstone(&spool, &job_id).exists() {
                    std::fs::remove_file(&path)?;
                    let _ = std::fs::remove_dir(spool.join(&job_id)); // only if empty
                    return Ok(None);
                }
                Ok::<_, std::io::Error>(Some(n))
            })
            .await
            .map_err(|e| Status::internal(e.to_string()))?
            .map_err(|e| Status::internal(format!("spooling the shard: {e}")))?;
            let Some(written) = written else {
                tracing::info!(
                    episodes = batch.num_episodes(),
                    "shard of a released job arrived late; not kept"
                );
                return Err(Status::failed_precondition(format!(
                    "key.job_id: job `{}` was released (finished, failed or cancelled); the \
                     shard was not kept",
                    key.job_id
                )));
            };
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
        if model.is_none() && !header.job_id.is_empty() && per_episode(method) {
            return self
                .shard_by_shard(header, method, cost_cfg, &mut stream, span)
                .await;
        }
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
                let work = move || {
                    let _g = span.enter();
                    let mut batch = batch;
                    batch.costs =
                        rci_costs::dense_costs(method, &batch, &cost_cfg, &mut |stage, d, n| {
                            tracing::debug!(stage, done = d, total = n, "cost progress")
                        })
                        .map_err(cost_status)?
                        .costs;
                    Ok::<_, Status>(batch)
                };
                // libtorch work on its one thread; the rest does not wait behind a fit
                if per_episode(method) {
                    tokio::task::spawn_blocking(work)
                        .await
                        .map_err(|e| Status::internal(e.to_string()))??
                } else {
                    self.torch.run(work).await??
                }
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
        let out = self
            .torch
            .run(move || {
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
            .await??;
        Ok(Response::new(v1::FitResponse { model_id, ..out }))
    }

    async fn release_job(
        &self,
        request: Request<v1::ReleaseJobRequest>,
    ) -> Result<Response<v1::ReleaseJobResponse>, Status> {
        let job_id = request.into_inner().job_id;
        check_job_id("job_id", &job_id)?;
        if job_id == MODELS || job_id == RELEASED {
            return Err(Status::from(FieldError::new(
                "job_id",
                "names a store of the spool, not a job",
            )));
        }
        // a fitted model is released like a job's spool (the label path fits one per request)
        let model = job_id.starts_with("model-");
        let dir = if model {
            self.spool.join(MODELS).join(&job_id)
        } else {
            self.spool.join(&job_id)
        };
        let spool = self.spool.clone();
        let id = job_id.clone();
        let (shards, bytes) = tokio::task::spawn_blocking(move || {
            if !model {
                write_tombstone(&spool, &id)?;
            }
            release(&dir)
        })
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

/// Methods whose costs of an episode depend on that episode alone, so a spooled job costs the
/// same shard by shard as whole (the learned ones fit on the whole job first).
fn per_episode(method: CostMethod) -> bool {
    matches!(
        method,
        CostMethod::Vanilla | CostMethod::Sparse | CostMethod::Uniform | CostMethod::Oracle
    )
}

/// A header that names a job's stored shards: its id checked, and nothing but the end after it.
async fn job_stream_end(
    header: &v1::RedistributeHeader,
    stream: &mut Streaming<v1::RedistributeRequest>,
) -> Result<(), Status> {
    check_job_id("header.job_id", &header.job_id)?;
    expect_end(
        stream,
        |m| match m.msg {
            Some(redistribute_request::Msg::End(e)) => Some(e),
            _ => None,
        },
        "no chunks may follow a header that names a job's stored shards",
    )
    .await
}

/// Shards costed ahead of the client's reading: memory is a few shards, not the job.
const SHARDS_AHEAD: usize = 2;

impl Service {
    /// A spooled job under a per-episode method: each shard loaded, costed and streamed back
    /// in shard (= episode-id) order, at most [`SHARDS_AHEAD`] ahead of the reader.
    async fn shard_by_shard(
        &self,
        header: v1::RedistributeHeader,
        method: CostMethod,
        cost_cfg: CostConfig,
        stream: &mut Streaming<v1::RedistributeRequest>,
        span: tracing::Span,
    ) -> Result<Response<ChunkStream>, Status> {
        job_stream_end(&header, stream).await?;
        let (spool, job, shards) = (self.spool.clone(), header.job_id.clone(), header.shards);
        {
            let (spool, job) = (spool.clone(), job.clone());
            tokio::task::spawn_blocking(move || check_shards(&spool, &job, shards))
                .await
                .map_err(|e| Status::internal(e.to_string()))??;
        }
        let (tx, rx) =
            tokio::sync::mpsc::channel::<Result<v1::TrajectoryChunk, Status>>(SHARDS_AHEAD);
        let meter = self.meter.clone();
        tokio::spawn(
            async move {
                let start = Instant::now();
                let (mut episodes, mut steps) = (0usize, 0usize);
                for s in 0..shards {
                    let (spool, job, cfg) = (spool.clone(), job.clone(), cost_cfg.clone());
                    let costed = tokio::task::spawn_blocking(move || {
                        let Some(mut batch) = load_shard(&spool, &job, s)? else {
                            return Ok(None);
                        };
                        batch.costs =
                            rci_costs::dense_costs(method, &batch, &cfg, &mut |_, _, _| {})
                                .map_err(cost_status)?
                                .costs;
                        Ok::<_, Status>(Some(batch))
                    })
                    .await
                    .map_err(|e| Status::internal(e.to_string()))
                    .and_then(|r| r);
                    let batch = match costed {
                        Ok(Some(b)) => b,
                        Ok(None) => continue,
                        Err(e) => {
                            let _ = tx.send(Err(e)).await;
                            return;
                        }
                    };
                    episodes += batch.num_episodes();
                    steps += batch.len();
                    Meter::add(&meter.redistributed, batch.num_episodes() as u64);
                    for c in batch_to_chunks(&batch) {
                        if tx.send(Ok(c)).await.is_err() {
                            return; // the client went away
                        }
                    }
                }
                let secs = start.elapsed().as_secs_f64().max(1e-9);
                tracing::info!(
                    episodes,
                    steps,
                    seconds = secs,
                    trajectories_per_s = episodes as f64 / secs,
                    shards,
                    "dense costs computed shard by shard"
                );
            }
            .instrument(span),
        );
        let out = tokio_stream::wrappers::ReceiverStream::new(rx);
        Ok(Response::new(Box::pin(out) as ChunkStream))
    }
}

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

/// The chunks after a shard key up to its StreamEnd, reassembled and checked; also their
/// encoded size.
async fn read_chunks(
    stream: &mut Streaming<v1::PutShardRequest>,
) -> Result<(TrajectoryBatch, Vec<v1::TrajectoryChunk>, u64), Status> {
    let mut asm = Assembler::new();
    let mut chunks = Vec::new();
    let mut bytes = 0u64;
    loop {
        let Some(m) = stream.message().await? else {
            return Err(stream_end::cut());
        };
        match m.msg {
            Some(put_shard_request::Msg::Chunk(c)) => {
                bytes += c.encoded_len() as u64;
                asm.push(c.clone())
                    .map_err(|e| Status::invalid_argument(e.to_string()))?;
                chunks.push(c);
            }
            Some(put_shard_request::Msg::End(e)) => {
                stream_end::finish(&e, chunks.len() as u64, stream).await?;
                break;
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

/// The key's id range, and the batch holding exactly those episode ids in order: a shard
/// with a duplicated, reused or out-of-order id is refused before anything is stored.
fn check_episode_ids(key: &v1::ShardKey, batch: &TrajectoryBatch) -> Result<(), Status> {
    if key.episode_end <= key.episode_start {
        return Err(Status::from(FieldError::new(
            "key.episode_end",
            format!(
                "{} must be greater than key.episode_start {}",
                key.episode_end, key.episode_start
            ),
        )));
    }
    let want = key.episode_end - key.episode_start;
    if batch.num_episodes() as u64 != want {
        return Err(Status::from(FieldError::new(
            "chunk",
            format!(
                "{} episodes, but the key's range {}..{} has {want}",
                batch.num_episodes(),
                key.episode_start,
                key.episode_end
            ),
        )));
    }
    for (i, e) in batch.episodes.iter().enumerate() {
        let id = key.episode_start + i as u64;
        if e.episode_id != id {
            return Err(Status::from(FieldError::new(
                "chunk",
                format!(
                    "episode {i} has id {}, not {id} (ids must be the key's range, in order, \
                     each once)",
                    e.episode_id
                ),
            )));
        }
    }
    Ok(())
}

/// A client's own trajectories carry each episode id once (costs come back by id, and a
/// shard's ids are checked the same way by [`check_episode_ids`]).
fn check_unique_ids(batch: &TrajectoryBatch) -> Result<(), Status> {
    let mut seen = std::collections::HashSet::with_capacity(batch.episodes.len());
    for (i, e) in batch.episodes.iter().enumerate() {
        if !seen.insert(e.episode_id) {
            return Err(Status::from(FieldError::new(
                "chunk",
                format!(
                    "episode {i} repeats episode id {} (each trajectory's id must be unique)",
                    e.episode_id
                ),
            )));
        }
    }
    Ok(())
}

/// A stream that must carry nothing more than its StreamEnd (0 data messages).
async fn expect_end<T>(
    stream: &mut Streaming<T>,
    end_of: impl Fn(T) -> Option<v1::StreamEnd>,
    what: &str,
) -> Result<(), Status> {
    match stream.message().await? {
        None => Err(stream_end::cut()),
        Some(m) => match end_of(m) {
            Some(e) => stream_end::finish(&e, 0, stream).await,
            None => Err(Status::from(FieldError::new("chunk", what.to_string()))),
        },
    }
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
        expect_end(
            stream,
            |m| match m.msg {
                Some(put_shard_request::Msg::End(e)) => Some(e),
                _ => None,
            },
            "no chunks may follow a key with shm_sequence",
        )
        .await?;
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
            let mut received = 0u64;
            loop {
                let Some(m) = stream.message().await? else {
                    return Err(stream_end::cut());
                };
                match m.msg {
                    Some(redistribute_request::Msg::Chunk(c)) => {
                        received += 1;
                        asm.push(c)
                            .map_err(|e| Status::invalid_argument(e.to_string()))?
                    }
                    Some(redistribute_request::Msg::End(e)) => {
                        stream_end::finish(&e, received, stream).await?;
                        break;
                    }
                    _ => {
                        return Err(Status::from(FieldError::new(
                            "chunk",
                            "expected a chunk after the header",
                        )));
                    }
                }
            }
            let batch = asm
                .finish()
                .map_err(|e| Status::invalid_argument(e.to_string()))?
                .ok_or_else(|| Status::from(FieldError::new("chunk", "no trajectories to cost")))?;
            check_unique_ids(&batch)?;
            Ok(batch)
        } else {
            job_stream_end(header, stream).await?;
            let spool = self.spool.clone();
            let (job, shards) = (header.job_id.clone(), header.shards);
            tokio::task::spawn_blocking(move || load_job(&spool, &job, shards))
                .await
                .map_err(|e| Status::internal(e.to_string()))?
        }
    }
}
