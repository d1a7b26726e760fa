//! The job driver: finds running jobs whose shards are all done and assembles their
//! datasets (redistributor -> exactly-once check -> Parquet). A job it could not finish
//! (redistributor down, shutdown) stays running and is picked up on a later scan or start.

use std::collections::HashSet;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prost::Message;
use rci_data::{DatasetMeta, PolicyWeight};
use rci_jobs::{JobRecord, JobState};
use rci_proto::MAX_MESSAGE_BYTES;
use rci_proto::v1::redistributor_client::RedistributorClient;
use rci_proto::v1::{self, redistribute_request};
use rci_rollout::EnvSource;
use rci_service::now_ms;
use tokio::sync::watch;
use tracing::Instrument;

use crate::{Dial, State, StoredSpec};

pub(crate) async fn run(state: Arc<State>, mut stop: watch::Receiver<bool>) {
    let poll = Duration::from_millis(state.cfg.poll_ms.max(10));
    let grace = Duration::from_secs_f64(state.cfg.grace_s.max(0.0));
    let inflight: Arc<Mutex<HashSet<String>>> = Arc::default();
    let mut tasks = tokio::task::JoinSet::new();
    loop {
        tokio::select! {
            _ = tokio::time::sleep(poll) => {}
            _ = state.wake.notified() => {}
            _ = stop.wait_for(|s| *s) => break,
        }
        while tasks.try_join_next().is_some() {}
        let ready = match state.store.jobs_in_state(JobState::Running) {
            Ok(jobs) => jobs,
            Err(e) => {
                tracing::error!(error = %e, "scanning jobs");
                continue;
            }
        };
        for job in ready {
            if job.kind != "generate" || job.shards_done < job.shards_total {
                continue;
            }
            if !inflight
                .lock()
                .expect("not poisoned")
                .insert(job.job_id.clone())
            {
                continue;
            }
            let (state, inflight) = (state.clone(), inflight.clone());
            let span = tracing::info_span!(
                "job",
                job_id = %job.job_id,
                env = %job.env,
                method = %job.method,
                seed = job.seed
            );
            tasks.spawn(
                async move {
                    let id = job.job_id.clone();
                    finalize(&state, job).await;
                    inflight.lock().expect("not poisoned").remove(&id);
                }
                .instrument(span),
            );
        }
    }
    if tasks.is_empty() {
        tracing::info!(outcome = "idle", "driver stopped");
        return;
    }
    let n = tasks.len();
    let drained =
        tokio::time::timeout(grace, async { while tasks.join_next().await.is_some() {} }).await;
    match drained {
        Ok(()) => tracing::info!(
            outcome = "drained",
            jobs = n,
            "driver finished in-flight jobs"
        ),
        Err(_) => {
            tasks.abort_all();
            tracing::warn!(
                outcome = "grace_expired",
                jobs = n,
                "driver stopped with jobs in flight; they resume on the next start"
            );
        }
    }
}

enum Outcome {
    Done(String),
    Retry(String),
    Reissue(Vec<u32>),
    Fail(String),
}

async fn finalize(state: &State, job: JobRecord) {
    let start = Instant::now();
    let outcome = assemble(state, &job).await;
    let id = &job.job_id;
    let now = now_ms();
    match outcome {
        Outcome::Done(path) => match state.store.succeed_job(id, &path, now) {
            Ok(true) => {
                tracing::info!(
                    output = %path,
                    episodes = job.episodes,
                    seconds = start.elapsed().as_secs_f64(),
                    "job succeeded"
                );
                release_spool(state, id).await;
            }
            Ok(false) => {
                tracing::info!("job closed meanwhile (cancelled); output left in place");
                release_spool(state, id).await;
            }
            Err(e) => tracing::error!(error = %e, "recording success"),
        },
        Outcome::Retry(why) => {
            tracing::warn!(reason = %why, "job not assembled yet; will retry")
        }
        Outcome::Reissue(shards) => {
            tracing::warn!(?shards, "redistributor lacks shards; re-issuing them");
            if let Err(e) = state.store.reissue_shards(id, &shards, now) {
                tracing::error!(error = %e, "re-issuing shards");
            }
        }
        Outcome::Fail(why) => {
            tracing::error!(error = %why, "job failed");
            if let Err(e) = state.store.fail_job(id, &why, now) {
                tracing::error!(error = %e, "recording failure");
            } else {
                release_spool(state, id).await;
            }
        }
    }
}

/// Ask the redistributor to drop the job's spooled shards. Only after the job's outcome is
/// recorded: until then a re-run of the assembly needs them. Best effort: a failure is logged
/// and the files stay.
pub(crate) async fn release_spool(state: &State, id: &str) {
    let released = async {
        let channel = state
            .dial(&state.cfg.redistributor)
            .await
            .map_err(|e| format!("{e:?}"))?;
        RedistributorClient::new(channel)
            .release_job(v1::ReleaseJobRequest {
                job_id: id.to_string(),
            })
            .await
            .map_err(|e| e.to_string())
    };
    match released.await {
        Ok(r) => {
            let r = r.into_inner();
            tracing::debug!(
                shards = r.shards_removed,
                bytes = r.bytes_freed,
                "spool released"
            );
        }
        Err(e) => tracing::warn!(error = %e, "the redistributor kept the job's spool"),
    }
}

async fn assemble(state: &State, job: &JobRecord) -> Outcome {
    let spec: StoredSpec = match serde_json::from_str(&job.spec_json) {
        Ok(s) => s,
        Err(e) => return Outcome::Fail(format!("stored spec: {e}")),
    };
    let id = &job.job_id;
    // the writer task takes the spec; the training part stays here
    let (train, train_many) = (spec.train.clone(), spec.train_many.clone());
    let training = match (&train, &train_many) {
        (Some(t), _) => Some(crate::Training::One(t)),
        (None, many) if !many.is_empty() => Some(crate::Training::Many(many)),
        _ => None,
    };
    // A retried job (its learner or this coordinator died mid-train) finds its dataset
    // already written, atomically: it trains on that instead of costing and writing again.
    let path = state.output_path(id);
    if written_by(&path, id) == Some(spec.generate.episodes) {
        tracing::info!(path = %path.display(), "dataset already written; reusing it");
        if let Some(t) = training
            && let Some(o) = train_on_learner(state, id, &path, t).await
        {
            return o;
        }
        return Outcome::Done(path.display().to_string());
    }
    let _ = state.store.set_stage(id, "redistribute", now_ms());
    let t0 = Instant::now();
    let channel = match state.dial(&state.cfg.redistributor).await {
        Ok(c) => c,
        Err(Dial::Config(e)) => return Outcome::Fail(format!("redistributor: {e}")),
        Err(Dial::Down(e)) => return Outcome::Retry(format!("redistributor unreachable: {e}")),
    };
    let mut client = RedistributorClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let header = v1::RedistributeRequest {
        msg: Some(redistribute_request::Msg::Header(v1::RedistributeHeader {
            cost_method: spec.method.name().into(),
            cost_config_json: serde_json::to_string(&spec.cost_config).unwrap_or_default(),
            seed: spec.generate.seed,
            job_id: id.clone(),
            shards: job.shards_total,
            model_id: String::new(),
        })),
    };
    let end = v1::RedistributeRequest {
        msg: Some(redistribute_request::Msg::End(rci_proto::stream_end::end(
            0,
        ))),
    };
    let mut stream = match client.redistribute(tokio_stream::iter([header, end])).await {
        Ok(r) => r.into_inner(),
        Err(s) => return status_outcome(s),
    };
    // Chunks hold whole episodes: each is checked and appended to the dataset as it
    // arrives, so the coordinator holds a chunk and the writer's row group, not the job.
    let want = spec.generate.episodes;
    let (tmp_path, (od, ad)) = (path.clone(), spec.generate.env.dims());
    let writer = tokio::task::spawn_blocking(move || {
        if let Some(dir) = tmp_path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        rci_data::DatasetWriter::create(&tmp_path, od, ad, &rci_data::WriteOptions::default())
            .map_err(|e| e.to_string())
    })
    .await;
    let mut writer = match writer {
        Ok(Ok(w)) => w,
        Ok(Err(e)) => return Outcome::Fail(format!("writing the dataset: {e}")),
        Err(e) => return Outcome::Fail(format!("writer task: {e}")),
    };
    let (mut bytes, mut steps, mut next_id) = (0usize, 0usize, 0u64);
    loop {
        let c = match stream.message().await {
            Ok(Some(c)) => c,
            Ok(None) => break,
            Err(s) => return status_outcome(s),
        };
        bytes += c.encoded_len();
        let batch = match rci_proto::chunk::chunks_to_batch([c]) {
            Ok(b) => b,
            Err(e) => return Outcome::Fail(format!("redistributor sent a bad chunk: {e}")),
        };
        // Exactly once: episode i of the dataset is episode id i, for every id.
        for e in &batch.episodes {
            if e.episode_id != next_id || next_id >= want {
                return Outcome::Fail(format!(
                    "exactly-once check failed: episode {} where {next_id} of 0..{want} was due",
                    e.episode_id
                ));
            }
            next_id += 1;
        }
        steps += batch.len();
        writer = match tokio::task::spawn_blocking(move || writer.append(&batch).map(|()| writer))
            .await
        {
            Ok(Ok(w)) => w,
            Ok(Err(e)) => return Outcome::Fail(format!("writing the dataset: {e}")),
            Err(e) => return Outcome::Fail(format!("writer task: {e}")),
        };
    }
    if next_id != want {
        return Outcome::Fail(format!(
            "exactly-once check failed: {next_id} episodes for 0..{want}"
        ));
    }
    let secs = t0.elapsed().as_secs_f64().max(1e-9);
    tracing::info!(
        grpc_bytes = bytes,
        mb_per_s = bytes as f64 / 1e6 / secs,
        steps,
        "dense costs received and written"
    );
    let _ = state.store.set_stage(id, "write", now_ms());
    let job_id = id.clone();
    let written = tokio::task::spawn_blocking(move || {
        let env_json = serde_json::to_value(&spec.generate.env).map_err(|e| e.to_string())?;
        let mut meta = DatasetMeta::new(
            spec.generate.env.name(),
            env_json,
            spec.generate.labeler,
            spec.generate.seed,
            &rci_core::TrajectoryBatch::new(od, ad),
        );
        meta.episodes = want;
        meta.policy_mix = spec
            .generate
            .mix
            .shares()
            .into_iter()
            .map(|(policy, weight)| PolicyWeight { policy, weight })
            .collect();
        meta.extra
            .insert("cost_method".into(), spec.method.name().into());
        meta.extra.insert("job_id".into(), job_id.into());
        if let Ok(c) = serde_json::to_value(&spec.cost_config) {
            meta.extra.insert("cost_config".into(), c);
        }
        writer.finish(&meta).map_err(|e| e.to_string())?;
        Ok::<_, String>(path)
    })
    .await;
    let path = match written {
        Ok(Ok(p)) => p,
        Ok(Err(e)) => return Outcome::Fail(format!("writing the dataset: {e}")),
        Err(e) => return Outcome::Fail(format!("writer task: {e}")),
    };
    if let Some(t) = training
        && let Some(o) = train_on_learner(state, id, &path, t).await
    {
        return o;
    }
    Outcome::Done(path.display().to_string())
}

/// Episodes of the dataset at `path` if this job wrote it (its metadata names the job; a
/// dataset appears only whole, by rename).
fn written_by(path: &std::path::Path, job_id: &str) -> Option<u64> {
    let (meta, _) = rci_data::read_meta(path).ok()?;
    (meta.extra.get("job_id")?.as_str()? == job_id).then_some(meta.episodes)
}

/// How long to wait before asking again a learner that is still training the job's run.
const TRAIN_BUSY_WAIT: Duration = Duration::from_secs(2);

/// Train on the learner; `None` when the result is stored, else what to do with the job.
async fn train_on_learner(
    state: &State,
    id: &str,
    path: &std::path::Path,
    t: crate::Training<'_>,
) -> Option<Outcome> {
    let _ = state.store.set_stage(id, "train", now_ms());
    let Some(addr) = state.cfg.learner.as_deref() else {
        return Some(Outcome::Fail(
            "the job asks for training but no learner is configured".into(),
        ));
    };
    let dataset = match std::path::absolute(path) {
        Ok(p) => p.display().to_string(),
        Err(e) => return Some(Outcome::Fail(format!("dataset path: {e}"))),
    };
    let channel = match state.dial(addr).await {
        Ok(c) => c,
        Err(Dial::Config(e)) => return Some(Outcome::Fail(format!("learner: {e}"))),
        Err(Dial::Down(e)) => return Some(Outcome::Retry(format!("learner unreachable: {e}"))),
    };
    let t0 = Instant::now();
    let mut client = rci_proto::v1::learner_client::LearnerClient::new(channel);
    let r = loop {
        let r = match t {
            crate::Training::One(t) => client
                .train(v1::TrainRequest {
                    dataset_path: dataset.clone(),
                    spec: Some(t.to_wire()),
                })
                .await
                .map(|r| vec![r.into_inner()]),
            crate::Training::Many(specs) => client
                .train_many(v1::TrainManyRequest {
                    dataset_path: dataset.clone(),
                    specs: specs.iter().map(crate::TrainStored::to_wire).collect(),
                })
                .await
                .map(|r| r.into_inner().runs),
        };
        match r {
            // ABORTED: the learner is still training this run for an earlier call, one whose
            // caller went away (this coordinator restarted under it). Not a failed attempt:
            // wait for it; the learner keeps its result under the same run id, so a later
            // call returns it.
            Err(s) if s.code() == tonic::Code::Aborted => {
                tracing::info!(reason = %s.message(), "the learner is still training this run; waiting");
                tokio::time::sleep(TRAIN_BUSY_WAIT).await;
            }
            other => break other,
        }
    };
    let runs = match r {
        Ok(runs) => runs,
        Err(s) if went_away(&s) => {
            // The learner crashed or restarted under the request: the dataset is complete,
            // so train again, a bounded number of times.
            let mut m = state
                .train_attempts
                .lock()
                .unwrap_or_else(|e| e.into_inner());
            let attempts = {
                let n = m.entry(id.to_string()).or_insert(0);
                *n += 1;
                *n
            };
            let why = format!("learner: {} ({:?})", s.message(), s.code());
            if attempts >= state.cfg.max_attempts {
                m.remove(id); // the job ends: forget its count
                return Some(Outcome::Fail(format!(
                    "{why}; training failed on all {attempts} attempts"
                )));
            }
            tracing::warn!(attempt = attempts, reason = %why, "training interrupted; will retry");
            return Some(Outcome::Retry(why));
        }
        Err(s) => return Some(Outcome::Fail(format!("learner: {}", s.message()))),
    };
    state
        .train_attempts
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .remove(id);
    for r in &runs {
        tracing::info!(
            run_id = %r.run_id,
            budget = r.budget,
            seconds = t0.elapsed().as_secs_f64(),
            violation_rate = r.eval.as_ref().map(|e| e.violation_rate),
            runs = runs.len(),
            "trained on the learner"
        );
    }
    let results: Vec<crate::TrainResult> = runs.iter().map(crate::TrainResult::from_wire).collect();
    let json = match (t, results.as_slice()) {
        (crate::Training::One(_), [one]) => serde_json::to_string(one),
        (crate::Training::Many(specs), all) if all.len() == specs.len() => {
            serde_json::to_string(all)
        }
        _ => {
            return Some(Outcome::Fail(format!(
                "the learner answered {} runs, not one per spec",
                results.len()
            )));
        }
    }
    .unwrap_or_default();
    if let Err(e) = state.store.set_result(id, &json, now_ms()) {
        return Some(Outcome::Fail(format!("storing the training result: {e}")));
    }
    None
}

/// Whether a failed call says the service went away (unreachable, or the connection dropped
/// mid-request: tonic reports a reset stream as Unknown "transport error" or Internal "h2
/// protocol error"), not that the request was wrong.
fn went_away(s: &tonic::Status) -> bool {
    use tonic::Code;
    match s.code() {
        Code::Unavailable | Code::Cancelled => true,
        Code::Unknown | Code::Internal => {
            let m = s.message().to_ascii_lowercase();
            [
                "transport error",
                "connection",
                "h2 protocol error",
                "broken pipe",
                "reset",
            ]
            .iter()
            .any(|w| m.contains(w))
        }
        _ => false,
    }
}

fn status_outcome(s: tonic::Status) -> Outcome {
    if let Some(shards) = rci_service::missing_shards(&s) {
        return Outcome::Reissue(shards);
    }
    // a redistributor that died mid-stream (the connection reset under the answer) is one
    // that went away, like an unreachable one: the shards are spooled, assemble again
    if went_away(&s) || s.code() == tonic::Code::DeadlineExceeded {
        return Outcome::Retry(s.to_string());
    }
    Outcome::Fail(format!("redistributor: {}", s.message()))
}

#[cfg(test)]
mod tests {
    use super::{Outcome, status_outcome, went_away};
    use tonic::{Code, Status};

    #[test]
    fn a_dropped_learner_is_retried_a_bad_request_is_not() {
        for s in [
            Status::unavailable("connection refused"),
            Status::unknown("transport error"),
            Status::internal("h2 protocol error: error reading a body from connection"),
            Status::cancelled("request cancelled"),
        ] {
            assert!(went_away(&s), "{s:?}");
        }
        for s in [
            Status::invalid_argument("spec.updates: too many"),
            Status::internal("BCQ-L: non-finite loss"),
            Status::new(Code::NotFound, "dataset"),
        ] {
            assert!(!went_away(&s), "{s:?}");
        }
    }

    /// A redistributor killed while it streams a job's costs (seen in the compose crash test:
    /// "h2 protocol error: error reading a body from connection") is retried, not a failed
    /// job; a refusal is still final.
    #[test]
    fn a_redistributor_dying_mid_stream_is_retried() {
        for s in [
            Status::internal("h2 protocol error: error reading a body from connection"),
            Status::unknown("transport error"),
            Status::unavailable("connection refused"),
            Status::deadline_exceeded("slow"),
        ] {
            assert!(
                matches!(status_outcome(s.clone()), Outcome::Retry(_)),
                "{s:?}"
            );
        }
        let s = Status::invalid_argument("header.cost_method: unknown");
        assert!(matches!(status_outcome(s), Outcome::Fail(_)));
    }
}
