//! Label-my-trajectories: a client's own trajectories, stop-labeled here, dense costs from the
//! redistributor, streamed back and written as Parquet, in windows so that memory stays
//! bounded whatever the request's size.
//!
//! 1. **Read.** Each trajectory is checked and stop-labeled as it arrives and appended to a
//!    window of at most `label_window_bytes` of steps; a full window goes to a spool on disk
//!    (`<data_dir>/label-spool/<job_id>/`). The whole input is read and checked before
//!    anything is stored: a refused or cut request removes its spool and leaves no trace.
//! 2. **Fit** (learned methods). RCI fits its decomposition on the whole request, or, when
//!    that exceeds `label_fit_max_bytes`, on a seeded random subset of whole trajectories
//!    within it (RUDDER's own lessons buffer is bounded too); the fitted model then gives
//!    every trajectory its costs. Hazard has no saved model to apply window by window, so its
//!    requests must fit that bound whole.
//! 3. **Costs.** Window by window through the redistributor; each costed window is appended
//!    to the dataset ([`rci_data::DatasetWriter`]) and streamed back to the client.
//!
//! The coordinator holds one window (and a few numbers per episode); the redistributor one
//! window, or the fit set while fitting.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use prost::Message;
use rci_core::seed::{Stream, derive};
use rci_core::{RawEpisode, StopLabeler, TrajectoryBatch};
use rci_costs::{CostConfig, CostMethod};
use rci_data::{DatasetMeta, DatasetWriter, PolicyWeight, WriteOptions};
use rci_jobs::NewJob;
use rci_proto::FieldError;
use rci_proto::chunk::{Assembler, read_chunk_file, write_chunk_file};
use rci_proto::stream_end;
use rci_proto::v1::redistributor_client::RedistributorClient;
use rci_proto::v1::{self, label_request, redistribute_request};
use rci_proto::{MAX_MESSAGE_BYTES, batch_to_chunks};
use rci_service::now_ms;
use rci_service::spec::MAX_NOISE_K;
use tokio::sync::mpsc;
use tonic::{Status, Streaming};
use tracing::Instrument;

use crate::State;
use crate::grpc::store_status;

/// Longest trajectory accepted.
pub const MAX_TRAJECTORY_STEPS: usize = 100_000;
/// Largest observation or action dimension accepted.
pub const MAX_DIM: u32 = 4096;
/// Where requests being labeled keep their windows, under the data dir.
pub(crate) const SPOOL_DIR: &str = "label-spool";

struct Header {
    obs_dim: usize,
    act_dim: usize,
    method: CostMethod,
    cost_config: CostConfig,
    seed: u64,
    labeler: StopLabeler,
}

fn header(h: &v1::LabelHeader) -> Result<Header, Status> {
    for (name, d) in [("header.obs_dim", h.obs_dim), ("header.act_dim", h.act_dim)] {
        if d == 0 || d > MAX_DIM {
            return Err(Status::from(FieldError::new(
                name,
                format!("{d} is outside 1..={MAX_DIM}"),
            )));
        }
    }
    let method: CostMethod = h.cost_method.parse().map_err(|e: rci_costs::CostError| {
        Status::from(FieldError::new("header.cost_method", e))
    })?;
    if method == CostMethod::Oracle {
        return Err(Status::from(FieldError::new(
            "header.cost_method",
            "oracle needs the ground truth after t*, which a stop label does not carry",
        )));
    }
    let cost_config = if h.cost_config_json.trim().is_empty() {
        CostConfig::default()
    } else {
        serde_json::from_str(&h.cost_config_json)
            .map_err(|e| Status::from(FieldError::new("header.cost_config_json", e)))?
    };
    if h.label_noise_k > MAX_NOISE_K {
        return Err(Status::from(FieldError::new(
            "header.label_noise_k",
            format!("{} exceeds the limit of {MAX_NOISE_K}", h.label_noise_k),
        )));
    }
    Ok(Header {
        obs_dim: h.obs_dim as usize,
        act_dim: h.act_dim as usize,
        method,
        cost_config,
        seed: h.seed,
        labeler: StopLabeler::new(h.label_noise_k),
    })
}

/// Check one trajectory against the header and make it a raw episode.
fn raw_episode(i: usize, t: v1::UserTrajectory, h: &Header) -> Result<RawEpisode, Status> {
    let f = |name: &str| format!("trajectory[{i}].{name}");
    let n = t.rewards.len();
    if n == 0 {
        return Err(Status::from(FieldError::new(f("rewards"), "is empty")));
    }
    if n > MAX_TRAJECTORY_STEPS {
        return Err(Status::from(FieldError::new(
            f("rewards"),
            format!("{n} steps exceed the limit of {MAX_TRAJECTORY_STEPS}"),
        )));
    }
    let next_given = !t.next_observations.is_empty();
    for (name, got, want) in [
        ("observations", t.observations.len(), n * h.obs_dim),
        ("actions", t.actions.len(), n * h.act_dim),
        (
            "next_observations",
            if next_given {
                t.next_observations.len()
            } else {
                n * h.obs_dim
            },
            n * h.obs_dim,
        ),
    ] {
        if got != want {
            return Err(Status::from(FieldError::new(
                f(name),
                format!("has {got} values, expected {want} ({n} steps)"),
            )));
        }
    }
    for (name, v) in [
        ("observations", &t.observations),
        ("next_observations", &t.next_observations),
        ("actions", &t.actions),
        ("rewards", &t.rewards),
    ] {
        if let Some(k) = v.iter().position(|x| !x.is_finite()) {
            return Err(Status::from(FieldError::new(
                f(name),
                format!("non-finite value at index {k}"),
            )));
        }
    }
    if let Some(u) = t.first_unsafe
        && u as usize >= n
    {
        return Err(Status::from(FieldError::new(
            f("first_unsafe"),
            format!("{u} is past the last step {}", n - 1),
        )));
    }
    let next_observations = if next_given {
        t.next_observations
    } else {
        let d = h.obs_dim;
        let mut v = t.observations[d..].to_vec();
        v.extend_from_slice(&t.observations[(n - 1) * d..]);
        v
    };
    let mut gt_unsafe = vec![false; n];
    if let Some(u) = t.first_unsafe {
        gt_unsafe[u as usize] = true;
    }
    let mut terminated = vec![false; n];
    let mut truncated = vec![false; n];
    if t.terminated {
        terminated[n - 1] = true;
    } else {
        truncated[n - 1] = true;
    }
    Ok(RawEpisode {
        observations: t.observations,
        next_observations,
        actions: t.actions,
        rewards: t.rewards,
        terminated,
        truncated,
        gt_unsafe,
        // a user's trajectory has no simulator behind it: its dense ground truth is unknown
        gt_margin: Vec::new(),
    })
}

/// A request read whole onto the spool: its windows, in episode-id order.
struct Spooled {
    h: Header,
    job_id: String,
    spool: SpoolGuard,
    /// (file, episodes in it)
    windows: Vec<(PathBuf, usize)>,
    /// Kept steps of each episode, by id.
    lens: Vec<u32>,
    steps: u64,
    /// The trajectories the learned method fits on; `None` = all of them.
    fit_subset: Option<HashSet<u64>>,
}

/// Removes a request's spool directory when the request ends, however it ends.
struct SpoolGuard(PathBuf);

impl Drop for SpoolGuard {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn too_large(field: impl std::fmt::Display, what: String) -> Status {
    Status::resource_exhausted(format!("{field}: {what}"))
}

/// Write one window to the spool.
async fn spill(
    window: &mut TrajectoryBatch,
    dir: &Path,
    windows: &mut Vec<(PathBuf, usize)>,
) -> Result<(), Status> {
    if window.is_empty() {
        return Ok(());
    }
    let b = std::mem::replace(window, TrajectoryBatch::new(window.obs_dim, window.act_dim));
    let path = dir.join(format!("window-{:06}.pb", windows.len()));
    let (p, n) = (path.clone(), b.num_episodes());
    tokio::task::spawn_blocking(move || write_chunk_file(&p, &batch_to_chunks(&b)))
        .await
        .map_err(|e| Status::internal(e.to_string()))?
        .map_err(|e| Status::internal(format!("spooling the request: {e}")))?;
    windows.push((path, n));
    Ok(())
}

/// Read, check and label the whole request onto the spool.
async fn read_request(
    state: &State,
    stream: &mut Streaming<v1::LabelRequest>,
) -> Result<Spooled, Status> {
    let h = match stream.message().await? {
        Some(v1::LabelRequest {
            msg: Some(label_request::Msg::Header(h)),
        }) => header(&h)?,
        _ => {
            return Err(Status::from(FieldError::new(
                "header",
                "the first message must be the header",
            )));
        }
    };
    let cfg = &state.cfg;
    let job_id = format!("label-{}", uuid::Uuid::new_v4().simple());
    let dir = cfg.data_dir.join(SPOOL_DIR).join(&job_id);
    std::fs::create_dir_all(&dir)
        .map_err(|e| Status::internal(format!("{}: {e}", dir.display())))?;
    let spool = SpoolGuard(dir.clone());
    let row = rci_core::row_bytes(h.obs_dim, h.act_dim) as u64;
    let mut window = TrajectoryBatch::new(h.obs_dim, h.act_dim);
    let mut windows = Vec::new();
    let mut lens = Vec::new();
    let mut steps = 0u64;
    let mut i = 0usize;
    loop {
        // Without its StreamEnd the request was cancelled or cut: nothing is labeled.
        let Some(m) = stream.message().await? else {
            return Err(stream_end::cut());
        };
        let t = match m.msg {
            Some(label_request::Msg::Trajectory(t)) => t,
            Some(label_request::Msg::End(e)) => {
                stream_end::finish(&e, i as u64, stream).await?;
                break;
            }
            _ => {
                return Err(Status::from(FieldError::new(
                    format!("trajectory[{i}]"),
                    "expected a trajectory after the header",
                )));
            }
        };
        let raw = raw_episode(i, t, &h)?;
        let id = i as u64;
        let label = h
            .labeler
            .label(&raw.gt_unsafe, derive(h.seed, Stream::LabelNoise, id));
        let before = window.len();
        window
            .push_labeled(&raw, &label, id, "user")
            .map_err(|e| Status::from(FieldError::new(format!("trajectory[{i}]"), e)))?;
        let kept = (window.len() - before) as u64;
        // A chunk carries whole episodes, so each must fit one message with its costs.
        let max = rci_proto::max_episode_steps(h.obs_dim, h.act_dim) as u64;
        if kept > max {
            return Err(too_large(
                format!("trajectory[{i}].rewards"),
                format!(
                    "{kept} steps (after the stop) at obs_dim {} and act_dim {} answer as one \
                     {}-byte message, over the gRPC message limit of {} bytes: at this width \
                     a trajectory may have at most {max} steps",
                    h.obs_dim,
                    h.act_dim,
                    kept * row,
                    rci_proto::MAX_MESSAGE_BYTES
                ),
            ));
        }
        steps += kept;
        if steps * row > cfg.label_max_bytes {
            return Err(too_large(
                format!("trajectory[{i}]"),
                format!(
                    "the request exceeds label_max_bytes ({} bytes of steps)",
                    cfg.label_max_bytes
                ),
            ));
        }
        lens.push(kept as u32);
        if window.len() as u64 * row >= cfg.label_window_bytes {
            spill(&mut window, &dir, &mut windows).await?;
        }
        i += 1;
    }
    if i == 0 {
        return Err(Status::from(FieldError::new(
            "trajectory",
            "no trajectory received",
        )));
    }
    spill(&mut window, &dir, &mut windows).await?;
    let fit_subset = match h.method {
        CostMethod::Rci | CostMethod::Hazard if steps * row > cfg.label_fit_max_bytes => {
            if h.method == CostMethod::Hazard {
                return Err(too_large(
                    "trajectory",
                    format!(
                        "hazard fits and applies its classifier in one pass, and {} bytes of \
                         steps exceed label_fit_max_bytes ({}); send fewer trajectories, or use rci",
                        steps * row,
                        cfg.label_fit_max_bytes
                    ),
                ));
            }
            Some(fit_subset(&lens, h.seed, cfg.label_fit_max_bytes / row))
        }
        _ => None,
    };
    Ok(Spooled {
        h,
        job_id,
        spool,
        windows,
        lens,
        steps,
        fit_subset,
    })
}

/// A seeded random subset of whole episodes with at most `max_steps` steps in all: episodes
/// in the order of a hash of (seed, id), each taken if it still fits.
fn fit_subset(lens: &[u32], seed: u64, max_steps: u64) -> HashSet<u64> {
    let mut order: Vec<u64> = (0..lens.len() as u64).collect();
    order.sort_by_key(|&id| derive(seed, Stream::FitSubset, id));
    let mut left = max_steps;
    let mut out = HashSet::new();
    for id in order {
        let n = u64::from(lens[id as usize]);
        if n <= left {
            left -= n;
            out.insert(id);
        }
    }
    out
}

/// The handler's body: read the request (errors answer the call), then label it in a task
/// whose results stream back.
pub(crate) async fn label(
    state: &Arc<State>,
    mut stream: Streaming<v1::LabelRequest>,
) -> Result<mpsc::Receiver<Result<v1::LabelResponse, Status>>, Status> {
    let t0 = Instant::now();
    // held until the answer's last message is sent (or the request fails)
    let permit = state
        .label_permits
        .clone()
        .try_acquire_owned()
        .map_err(|_| {
            Status::resource_exhausted(format!(
                "label: {} label requests are in progress, the limit (label_max_concurrent); \
             retry later",
                state.cfg.label_max_concurrent.max(1)
            ))
        })?;
    let spooled = read_request(state, &mut stream).await?;
    let span = tracing::info_span!(
        "label_job",
        job_id = %spooled.job_id,
        env = "user",
        method = %spooled.h.method,
        seed = spooled.h.seed
    );
    span.in_scope(|| {
        tracing::info!(
            episodes = spooled.lens.len(),
            steps = spooled.steps,
            windows = spooled.windows.len(),
            fit_episodes = spooled
                .fit_subset
                .as_ref()
                .map_or(spooled.lens.len(), HashSet::len),
            "trajectories received, labeled and spooled"
        )
    });
    // a few messages in flight: the client's reading speed paces the work
    let (tx, rx) = mpsc::channel(4);
    let state = state.clone();
    tokio::spawn(
        async move {
            let _permit = permit;
            if let Err(s) = costs_and_store(&state, spooled, &tx, t0).await {
                tracing::warn!(error = %s, "label job failed");
                let _ = tx.send(Err(s)).await;
            }
        }
        .instrument(span),
    );
    Ok(rx)
}

fn redistribute_header(h: &Header, model_id: &str) -> v1::RedistributeRequest {
    v1::RedistributeRequest {
        msg: Some(redistribute_request::Msg::Header(v1::RedistributeHeader {
            cost_method: h.method.name().into(),
            cost_config_json: serde_json::to_string(&h.cost_config).unwrap_or_default(),
            seed: h.seed,
            job_id: String::new(),
            shards: 0,
            model_id: model_id.into(),
        })),
    }
}

/// The windows' chunks (only the episodes `keep` accepts), read one window at a time, as a
/// redistributor request stream after `header` and closed by its end marker.
fn window_requests(
    header: v1::RedistributeRequest,
    windows: Vec<PathBuf>,
    keep: Option<HashSet<u64>>,
) -> mpsc::Receiver<v1::RedistributeRequest> {
    let (tx, rx) = mpsc::channel(8);
    tokio::spawn(async move {
        if tx.send(header).await.is_err() {
            return;
        }
        let mut sent = 0usize;
        for path in windows {
            let keep = keep.clone();
            let read = tokio::task::spawn_blocking(move || {
                let chunks = read_chunk_file(&path)?;
                let Some(keep) = keep else {
                    return Ok(chunks);
                };
                let b = rci_proto::chunk::chunks_to_batch(chunks).map_err(std::io::Error::other)?;
                Ok::<_, std::io::Error>(batch_to_chunks(
                    &b.select(|_, m| keep.contains(&m.episode_id)),
                ))
            })
            .await;
            let Ok(Ok(chunks)) = read else {
                // the reader gives up: the missing end marker makes the call fail
                tracing::warn!("reading the label spool failed");
                return;
            };
            for c in chunks {
                sent += 1;
                let m = v1::RedistributeRequest {
                    msg: Some(redistribute_request::Msg::Chunk(c)),
                };
                if tx.send(m).await.is_err() {
                    return;
                }
            }
        }
        let _ = tx
            .send(v1::RedistributeRequest {
                msg: Some(redistribute_request::Msg::End(stream_end::end(sent))),
            })
            .await;
    });
    rx
}

/// Costed chunks of one redistributor call, assembled and checked to hold exactly `ids`.
async fn costed(
    client: &mut RedistributorClient<rci_service::AuthChannel>,
    requests: mpsc::Receiver<v1::RedistributeRequest>,
    ids: std::ops::Range<u64>,
) -> Result<(TrajectoryBatch, Vec<v1::TrajectoryChunk>), Status> {
    // this client's own codec limits say OUT_OF_RANGE too; the caller sees the convention
    let mut stream = client
        .redistribute(tokio_stream::wrappers::ReceiverStream::new(requests))
        .await
        .map_err(rci_service::oversize_is_resource_exhausted)?
        .into_inner();
    let mut asm = Assembler::new();
    let mut chunks = Vec::new();
    while let Some(c) = stream
        .message()
        .await
        .map_err(rci_service::oversize_is_resource_exhausted)?
    {
        asm.push(c.clone())
            .map_err(|e| Status::internal(format!("redistributor sent a bad chunk: {e}")))?;
        chunks.push(c);
    }
    let batch = asm
        .finish()
        .map_err(|e| Status::internal(e.to_string()))?
        .ok_or_else(|| Status::internal("redistributor returned nothing"))?;
    let exact = batch.num_episodes() as u64 == ids.end - ids.start
        && batch
            .episodes
            .iter()
            .zip(ids.clone())
            .all(|(e, id)| e.episode_id == id);
    if !exact {
        return Err(Status::internal(format!(
            "redistributor returned {} episodes for ids {ids:?}",
            batch.num_episodes()
        )));
    }
    Ok((batch, chunks))
}

async fn costs_and_store(
    state: &State,
    sp: Spooled,
    tx: &mpsc::Sender<Result<v1::LabelResponse, Status>>,
    t0: Instant,
) -> Result<(), Status> {
    let h = &sp.h;
    let channel = match state.dial(&state.cfg.redistributor).await {
        Ok(c) => c,
        Err(crate::Dial::Config(e)) => return Err(Status::internal(format!("redistributor: {e}"))),
        Err(crate::Dial::Down(e)) => {
            return Err(Status::unavailable(format!(
                "redistributor unreachable: {e}"
            )));
        }
    };
    let mut client = RedistributorClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let paths: Vec<PathBuf> = sp.windows.iter().map(|(p, _)| p.clone()).collect();
    // RCI: fit once (on the fit set), then apply the saved model window by window.
    let model_id = if h.method == CostMethod::Rci {
        let fit = client
            .fit(tokio_stream::wrappers::ReceiverStream::new(
                window_requests(
                    redistribute_header(h, ""),
                    paths.clone(),
                    sp.fit_subset.clone(),
                ),
            ))
            .await
            .map_err(rci_service::oversize_is_resource_exhausted)?
            .into_inner();
        tracing::info!(
            model_id = %fit.model_id,
            episodes = fit.episodes,
            steps = fit.steps,
            seconds = fit.seconds,
            max_return_error = fit.max_return_error,
            "decomposition fitted"
        );
        fit.model_id
    } else {
        String::new()
    };
    // Hazard fits and applies in one call over everything (bounded at submission); the
    // others go window by window.
    let passes: Vec<(Vec<PathBuf>, usize)> = if h.method == CostMethod::Hazard {
        vec![(paths, sp.lens.len())]
    } else {
        sp.windows
            .iter()
            .map(|(p, n)| (vec![p.clone()], *n))
            .collect()
    };
    let path = state.output_path(&sp.job_id);
    let dir = path.parent().expect("a job output has a dir").to_path_buf();
    let p = path.clone();
    let (od, ad) = (h.obs_dim, h.act_dim);
    // row groups of about a window: the writer gathers no more than the label path holds
    let options = WriteOptions {
        row_group_bytes: usize::try_from(state.cfg.label_window_bytes).unwrap_or(usize::MAX),
        ..WriteOptions::default()
    };
    let mut writer = tokio::task::spawn_blocking(move || {
        std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        DatasetWriter::create(&p, od, ad, &options).map_err(|e| e.to_string())
    })
    .await
    .map_err(|e| Status::internal(e.to_string()))?
    .map_err(|e| Status::internal(format!("writing the dataset: {e}")))?;
    let mut client_here = true;
    let (mut next_id, mut bytes) = (0u64, 0usize);
    for (files, episodes) in passes {
        let ids = next_id..next_id + episodes as u64;
        next_id = ids.end;
        let requests = window_requests(redistribute_header(h, &model_id), files, None);
        let (batch, chunks) = costed(&mut client, requests, ids).await?;
        writer = tokio::task::spawn_blocking(move || writer.append(&batch).map(|()| writer))
            .await
            .map_err(|e| Status::internal(e.to_string()))?
            .map_err(|e| Status::internal(format!("writing the dataset: {e}")))?;
        for c in chunks {
            bytes += c.encoded_len();
            // a client that went away still gets its job stored; it stops being sent to
            if client_here {
                let m = v1::LabelResponse {
                    msg: Some(v1::label_response::Msg::Chunk(c)),
                };
                client_here = tx.send(Ok(m)).await.is_ok();
            }
        }
    }
    if !model_id.is_empty() {
        let r = client
            .release_job(v1::ReleaseJobRequest {
                job_id: model_id.clone(),
            })
            .await;
        if let Err(e) = r {
            tracing::warn!(%model_id, error = %e, "could not release the fitted model");
        }
    }
    // Store the job and finish its dataset.
    let episodes = sp.lens.len() as u64;
    let new = NewJob {
        job_id: sp.job_id.clone(),
        kind: "label".into(),
        spec_json: serde_json::json!({
            "obs_dim": h.obs_dim,
            "act_dim": h.act_dim,
            "method": h.method,
            "cost_config": h.cost_config,
            "seed": h.seed,
            "labeler": h.labeler,
        })
        .to_string(),
        env: "user".into(),
        method: h.method.name().into(),
        seed: h.seed,
        episodes,
    };
    let mut meta = DatasetMeta::new(
        "user",
        serde_json::json!({ "obs_dim": h.obs_dim, "act_dim": h.act_dim }),
        h.labeler,
        h.seed,
        &TrajectoryBatch::new(h.obs_dim, h.act_dim),
    );
    meta.episodes = episodes;
    meta.policy_mix = vec![PolicyWeight {
        policy: "user".into(),
        weight: 1.0,
    }];
    meta.extra
        .insert("cost_method".into(), h.method.name().into());
    meta.extra.insert("job_id".into(), sp.job_id.clone().into());
    meta.extra
        .insert("source".into(), "label_trajectories".into());
    if let Some(s) = &sp.fit_subset {
        meta.extra.insert("fit_episodes".into(), s.len().into());
    }
    tokio::task::spawn_blocking(move || writer.finish(&meta))
        .await
        .map_err(|e| Status::internal(e.to_string()))?
        .map_err(|e| Status::internal(format!("writing the dataset: {e}")))?;
    let now = now_ms();
    state
        .store
        .create_job(&new, &[], now)
        .map_err(store_status)?;
    let output = path.display().to_string();
    state
        .store
        .succeed_job(&sp.job_id, &output, now)
        .map_err(store_status)?;
    let secs = t0.elapsed().as_secs_f64().max(1e-9);
    tracing::info!(
        output = %output,
        grpc_bytes = bytes,
        trajectories_per_s = episodes as f64 / secs,
        "label job succeeded"
    );
    let summary = v1::LabelResponse {
        msg: Some(v1::label_response::Msg::Summary(v1::LabelSummary {
            job_id: sp.job_id.clone(),
            output_path: output,
            episodes,
            steps: sp.steps,
        })),
    };
    if client_here {
        let _ = tx.send(Ok(summary)).await;
    }
    drop(sp.spool);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fit_subset_is_seeded_whole_episodes_within_the_bound() {
        let lens: Vec<u32> = (0..200).map(|i| 5 + i % 17).collect();
        let total: u64 = lens.iter().map(|&n| u64::from(n)).sum();
        let a = fit_subset(&lens, 3, total / 3);
        let steps: u64 = a.iter().map(|&i| u64::from(lens[i as usize])).sum();
        assert!(
            steps <= total / 3 && steps > total / 3 - 25,
            "{steps} of {}",
            total / 3
        );
        assert_eq!(a, fit_subset(&lens, 3, total / 3));
        assert_ne!(a, fit_subset(&lens, 4, total / 3));
        assert_eq!(fit_subset(&lens, 3, total).len(), lens.len());
    }
}
