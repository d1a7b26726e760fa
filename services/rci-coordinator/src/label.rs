//! Label-my-trajectories: a client's own trajectories, stop-labeled here, dense costs from the
//! redistributor, streamed back and written as Parquet. The whole input is read and checked
//! before anything is stored, so a refused request leaves no trace.

use std::time::Instant;

use prost::Message;
use rci_core::seed::{Stream, derive};
use rci_core::{RawEpisode, StopLabeler, TrajectoryBatch};
use rci_costs::{CostConfig, CostMethod};
use rci_data::DatasetMeta;
use rci_jobs::NewJob;
use rci_proto::FieldError;
use rci_proto::chunk::Assembler;
use rci_proto::stream_end;
use rci_proto::v1::redistributor_client::RedistributorClient;
use rci_proto::v1::{self, label_request, redistribute_request};
use rci_proto::{MAX_MESSAGE_BYTES, batch_to_chunks};
use rci_service::spec::MAX_NOISE_K;
use rci_service::{endpoint_uri, now_ms};
use tonic::{Status, Streaming};
use tracing::Instrument;

use crate::State;
use crate::grpc::store_status;

/// Longest trajectory accepted.
pub const MAX_TRAJECTORY_STEPS: usize = 100_000;
/// Most steps one request may carry in all.
pub const MAX_REQUEST_STEPS: usize = 2_000_000;
/// Largest observation or action dimension accepted.
pub const MAX_DIM: u32 = 4096;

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

/// Read, check and label the whole request.
async fn read_request(
    stream: &mut Streaming<v1::LabelRequest>,
) -> Result<(Header, TrajectoryBatch), Status> {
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
    let mut batch = TrajectoryBatch::new(h.obs_dim, h.act_dim);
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
        if batch.len() + raw.len() > MAX_REQUEST_STEPS {
            return Err(Status::from(FieldError::new(
                format!("trajectory[{i}]"),
                format!("the request exceeds {MAX_REQUEST_STEPS} steps in all"),
            )));
        }
        let id = i as u64;
        let label = h
            .labeler
            .label(&raw.gt_unsafe, derive(h.seed, Stream::LabelNoise, id));
        batch
            .push_labeled(&raw, &label, id, "user")
            .map_err(|e| Status::from(FieldError::new(format!("trajectory[{i}]"), e)))?;
        i += 1;
    }
    if i == 0 {
        return Err(Status::from(FieldError::new(
            "trajectory",
            "no trajectory received",
        )));
    }
    Ok((h, batch))
}

/// The handler's body: everything up to the response messages.
pub(crate) async fn label(
    state: &State,
    mut stream: Streaming<v1::LabelRequest>,
) -> Result<Vec<v1::LabelResponse>, Status> {
    let t0 = Instant::now();
    let (h, batch) = read_request(&mut stream).await?;
    let job_id = format!("label-{}", uuid::Uuid::new_v4().simple());
    let span = tracing::info_span!(
        "label_job",
        job_id = %job_id,
        env = "user",
        method = %h.method,
        seed = h.seed
    );
    costs_and_store(state, h, batch, job_id, t0)
        .instrument(span)
        .await
}

async fn costs_and_store(
    state: &State,
    h: Header,
    batch: TrajectoryBatch,
    job_id: String,
    t0: Instant,
) -> Result<Vec<v1::LabelResponse>, Status> {
    tracing::info!(
        episodes = batch.num_episodes(),
        steps = batch.len(),
        "trajectories received and labeled"
    );
    // Dense costs, inline through the redistributor.
    let channel = tonic::transport::Channel::from_shared(endpoint_uri(&state.cfg.redistributor))
        .map_err(|e| Status::internal(format!("redistributor address: {e}")))?
        .connect()
        .await
        .map_err(|e| Status::unavailable(format!("redistributor unreachable: {e}")))?;
    let mut client = RedistributorClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut msgs = vec![v1::RedistributeRequest {
        msg: Some(redistribute_request::Msg::Header(v1::RedistributeHeader {
            cost_method: h.method.name().into(),
            cost_config_json: serde_json::to_string(&h.cost_config).unwrap_or_default(),
            seed: h.seed,
            job_id: String::new(),
            shards: 0,
            model_id: String::new(),
        })),
    }];
    let mut bytes = 0usize;
    for c in batch_to_chunks(&batch) {
        bytes += c.encoded_len();
        msgs.push(v1::RedistributeRequest {
            msg: Some(redistribute_request::Msg::Chunk(c)),
        });
    }
    msgs.push(v1::RedistributeRequest {
        msg: Some(redistribute_request::Msg::End(stream_end::end(
            msgs.len() - 1,
        ))),
    });
    // this client's own codec limits say OUT_OF_RANGE too; the caller sees the convention
    let mut costed_stream = client
        .redistribute(tokio_stream::iter(msgs))
        .await
        .map_err(rci_service::oversize_is_resource_exhausted)?
        .into_inner();
    let mut asm = Assembler::new();
    while let Some(c) = costed_stream
        .message()
        .await
        .map_err(rci_service::oversize_is_resource_exhausted)?
    {
        bytes += c.encoded_len();
        asm.push(c)
            .map_err(|e| Status::internal(format!("redistributor sent a bad chunk: {e}")))?;
    }
    let costed = asm
        .finish()
        .map_err(|e| Status::internal(e.to_string()))?
        .ok_or_else(|| Status::internal("redistributor returned nothing"))?;
    // Store the job and write its dataset.
    let path = state.output_path(&job_id);
    let new = NewJob {
        job_id: job_id.clone(),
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
        episodes: costed.num_episodes() as u64,
    };
    let mut meta = DatasetMeta::new(
        "user",
        serde_json::json!({ "obs_dim": h.obs_dim, "act_dim": h.act_dim }),
        h.labeler,
        h.seed,
        &costed,
    );
    meta.extra
        .insert("cost_method".into(), h.method.name().into());
    meta.extra.insert("job_id".into(), job_id.clone().into());
    meta.extra
        .insert("source".into(), "label_trajectories".into());
    let (p, b) = (path.clone(), costed.clone());
    tokio::task::spawn_blocking(move || {
        if let Some(dir) = p.parent() {
            std::fs::create_dir_all(dir)?;
        }
        rci_data::write_dataset(&p, &b, &meta).map_err(std::io::Error::other)?;
        Ok::<_, std::io::Error>(())
    })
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
        .succeed_job(&job_id, &output, now)
        .map_err(store_status)?;
    let secs = t0.elapsed().as_secs_f64().max(1e-9);
    tracing::info!(
        output = %output,
        grpc_bytes = bytes,
        trajectories_per_s = costed.num_episodes() as f64 / secs,
        "label job succeeded"
    );
    let mut out: Vec<v1::LabelResponse> = batch_to_chunks(&costed)
        .into_iter()
        .map(|c| v1::LabelResponse {
            msg: Some(v1::label_response::Msg::Chunk(c)),
        })
        .collect();
    out.push(v1::LabelResponse {
        msg: Some(v1::label_response::Msg::Summary(v1::LabelSummary {
            job_id,
            output_path: output,
            episodes: costed.num_episodes() as u64,
            steps: costed.len() as u64,
        })),
    });
    Ok(out)
}
