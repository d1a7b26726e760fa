//! The test face of `rci-cluster`: short constructors with test settings (fast polls, short
//! grace periods, one rollout thread per actor) that panic on harness failures, so each test
//! reads as its scenario.

use std::path::PathBuf;
use std::time::Duration;

pub use rci_cluster::Server;
use rci_proto::v1;
use rci_proto::v1::coordinator_client::CoordinatorClient;
use rci_service::BulkPath;
use tonic::transport::Channel;

pub async fn redistributor(spool: PathBuf) -> Server {
    redistributor_with(spool, BulkPath::Grpc, "").await
}

/// A redistributor that also listens on the iceoryx2 channel `<shm_prefix>/0/shards`.
pub async fn redistributor_with(spool: PathBuf, bulk_path: BulkPath, shm_prefix: &str) -> Server {
    rci_cluster::redistributor(rci_redistributor::RedistributorConfig {
        spool_dir: spool,
        grace_s: 5.0,
        bulk_path,
        shm_prefix: shm_prefix.into(),
        ..Default::default()
    })
    .await
    .expect("redistributor")
}

pub async fn coordinator(data_dir: PathBuf, redistributor: &Server, lease_ttl_s: f64) -> Server {
    coordinator_with(data_dir, redistributor, lease_ttl_s, None).await
}

pub async fn coordinator_with(
    data_dir: PathBuf,
    redistributor: &Server,
    lease_ttl_s: f64,
    learner: Option<&Server>,
) -> Server {
    coordinator_from(rci_coordinator::CoordinatorConfig {
        learner: learner.map(Server::uri),
        lease_ttl_s,
        heartbeat_s: (lease_ttl_s / 4.0).min(1.0),
        shard_episodes: 16,
        ..coordinator_config(data_dir, redistributor)
    })
    .await
}

/// The tests' coordinator settings (fast polls, a short grace) around `data_dir`, with the
/// rest at the defaults, for a test that changes one more field.
pub fn coordinator_config(
    data_dir: PathBuf,
    redistributor: &Server,
) -> rci_coordinator::CoordinatorConfig {
    rci_coordinator::CoordinatorConfig {
        data_dir,
        redistributor: redistributor.uri(),
        poll_ms: 50,
        grace_s: 5.0,
        ..Default::default()
    }
}

pub async fn coordinator_from(cfg: rci_coordinator::CoordinatorConfig) -> Server {
    rci_cluster::coordinator(cfg).await.expect("coordinator")
}

pub async fn learner(data_dir: PathBuf, dataset_root: PathBuf) -> Server {
    rci_cluster::learner(rci_learner::LearnerConfig {
        data_dir,
        dataset_root,
        grace_s: 5.0,
        ..Default::default()
    })
    .await
    .expect("learner")
}

pub async fn actor(name: &str, coordinator: &Server, redistributor: &Server) -> Server {
    actor_with(name, coordinator, redistributor, BulkPath::Grpc, "").await
}

/// An actor uploading over `bulk_path` (`shm`: the channel under `shm_prefix`).
pub async fn actor_with(
    name: &str,
    coordinator: &Server,
    redistributor: &Server,
    bulk_path: BulkPath,
    shm_prefix: &str,
) -> Server {
    rci_cluster::actor(rci_actor::ActorConfig {
        coordinator: coordinator.uri(),
        redistributor: redistributor.uri(),
        name: name.into(),
        threads: 1,
        poll_ms: 50,
        grace_s: 5.0,
        bulk_path,
        shm_prefix: shm_prefix.into(),
        ..Default::default()
    })
    .await
    .expect("actor")
}

pub async fn channel(server: &Server) -> Channel {
    rci_cluster::channel(server).await.expect("connect")
}

pub async fn coordinator_client(server: &Server) -> CoordinatorClient<Channel> {
    rci_cluster::coordinator_client(server)
        .await
        .expect("coordinator client")
}

/// Follow WatchJob until the job is terminal (at most `timeout`); the last snapshot.
pub async fn wait_job(
    client: &mut CoordinatorClient<Channel>,
    job_id: &str,
    timeout: Duration,
) -> v1::Job {
    rci_cluster::wait_job(client, job_id, timeout)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
}

/// A small generate spec: reach (fast), scripted + random.
pub fn reach_spec(episodes: u64, seed: u64, noise: u32) -> v1::GenerateSpec {
    v1::GenerateSpec {
        env: "reach".into(),
        episodes,
        seed,
        label_noise_k: noise,
        ..Default::default()
    }
}
