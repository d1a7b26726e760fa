//! The iceoryx2 bulk path between actors and the redistributor: a job whose shards travel
//! through shared memory (and, from a second actor, over gRPC at the same time) yields
//! exactly the embedded dataset; a key announcing a batch that never arrives, or sent to a
//! redistributor without an inbox, fails with a status naming `key.shm_sequence` and stores
//! nothing. Skipped, with a message, where /dev/shm is unusable.

use std::time::Duration;

use rci_e2e::*;
use rci_proto::v1::redistributor_client::RedistributorClient;
use rci_proto::v1::{self, JobState};
use rci_service::BulkPath;
use tonic::Code;

fn skip() -> bool {
    match rci_shm::shm_available() {
        Ok(()) => false,
        Err(why) => {
            eprintln!("SKIPPED: shared memory unusable here: {why}");
            true
        }
    }
}

/// A service-name prefix no other test (or test run) shares.
fn prefix(test: &str) -> String {
    format!("rci-e2e-{}-{test}", std::process::id())
}

/// What the embedded path makes of `spec` with uniform costs.
fn embedded(spec: &v1::GenerateSpec) -> rci_core::TrajectoryBatch {
    let cfg = rci_env_rpc::spec::generate_config(spec, "generate").unwrap();
    let mut want = rci_rollout::generate(&cfg, &|_| {}).unwrap();
    let costs = rci_costs::dense_costs(
        rci_costs::CostMethod::Uniform,
        &want,
        &rci_costs::CostConfig {
            seed: spec.seed,
            ..Default::default()
        },
        &mut |_, _, _| {},
    )
    .unwrap();
    want.costs = costs.costs;
    want
}

async fn run_job(
    c: &mut rci_proto::v1::coordinator_client::CoordinatorClient<tonic::transport::Channel>,
    spec: &v1::GenerateSpec,
) -> rci_core::TrajectoryBatch {
    let job = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(spec.clone()),
            cost_method: "uniform".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let done = wait_job(c, &job.job_id, Duration::from_secs(90)).await;
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
    assert_eq!(done.episodes_done, spec.episodes);
    rci_data::read_dataset(std::path::Path::new(&done.output_path))
        .unwrap()
        .0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn shards_over_shared_memory_equal_the_embedded_dataset() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = prefix("job");
    let red = redistributor_with(dir.path().join("spool"), BulkPath::Shm, &p).await;
    let coord = coordinator(dir.path().join("coord"), &red, 30.0).await;
    let mut c = coordinator_client(&coord).await;

    // Only a shared-memory actor: every shard crosses iceoryx2.
    let shm = actor_with("shm", &coord, &red, BulkPath::Shm, &p).await;
    let spec = reach_spec(96, 21, 2);
    assert!(
        run_job(&mut c, &spec).await == embedded(&spec),
        "dataset over shared memory differs from the embedded path"
    );
    // A gRPC actor joins: both paths into one redistributor at once.
    let grpc = actor_with("grpc", &coord, &red, BulkPath::Grpc, &p).await;
    let spec = reach_spec(160, 22, 0);
    assert!(
        run_job(&mut c, &spec).await == embedded(&spec),
        "dataset over mixed bulk paths differs from the embedded path"
    );
    for s in [shm, grpc, coord, red] {
        s.stop().await;
    }
}

fn key_only(job_id: &str, sequence: u64) -> impl tokio_stream::Stream<Item = v1::PutShardRequest> {
    tokio_stream::iter(rci_proto::stream_end::put_shard_messages(
        v1::ShardKey {
            job_id: job_id.into(),
            shard_id: 0,
            shm_sequence: Some(sequence),
            episode_start: 0,
            episode_end: 1,
        },
        vec![],
    ))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_announced_batch_that_never_arrives_is_refused_and_nothing_is_stored() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let spool = dir.path().join("spool");
    let red = rci_cluster::redistributor(rci_redistributor::RedistributorConfig {
        spool_dir: spool.clone(),
        grace_s: 1.0,
        bulk_path: BulkPath::Shm,
        shm_prefix: prefix("lost"),
        shm_wait_s: 0.5,
        ..Default::default()
    })
    .await
    .unwrap();
    let mut r = RedistributorClient::new(channel(&red).await);
    let e = r.put_shard(key_only("lost-job", 7)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    assert!(
        e.message().starts_with("key.shm_sequence"),
        "{}",
        e.message()
    );
    assert!(!spool.join("lost-job").exists(), "nothing may be spooled");

    // A redistributor without an inbox says so instead of waiting.
    let plain = redistributor(dir.path().join("plain")).await;
    let mut r = RedistributorClient::new(channel(&plain).await);
    let e = r.put_shard(key_only("lost-job", 7)).await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(
        e.message().starts_with("key.shm_sequence"),
        "{}",
        e.message()
    );
    for s in [red, plain] {
        s.stop().await;
    }
}
