//! The services end to end: jobs submitted over gRPC produce exactly the dataset the
//! embedded library path produces, a dead actor's lease is re-issued without losing or
//! duplicating an episode, a restarted coordinator resumes its jobs, and malformed input is
//! refused with INVALID_ARGUMENT naming the field while nothing is stored.

use std::time::Duration;

use rci_core::TrajectoryBatch;
use rci_e2e::*;
use rci_proto::v1::actor_registry_client::ActorRegistryClient;
use rci_proto::v1::redistributor_client::RedistributorClient;
use rci_proto::v1::{self, JobState};

/// What the embedded path (`rci_rollout::generate` + `rci_costs::dense_costs`) makes of the
/// same spec.
fn embedded(spec: &v1::GenerateSpec, method: &str) -> TrajectoryBatch {
    let cfg = rci_env_rpc::spec::generate_config(spec, "generate").unwrap();
    let mut batch = rci_rollout::generate(&cfg, &|_| {}).unwrap();
    let cost_cfg = rci_costs::CostConfig {
        seed: spec.seed,
        ..Default::default()
    };
    let report = rci_costs::dense_costs(
        method.parse().unwrap(),
        &batch,
        &cost_cfg,
        &mut |_, _, _| {},
    )
    .unwrap();
    batch.costs = report.costs;
    batch
}

fn read(job: &v1::Job) -> TrajectoryBatch {
    assert_eq!(job.state(), JobState::Succeeded, "{job:?}");
    let (batch, meta) = rci_data::read_dataset(std::path::Path::new(&job.output_path)).unwrap();
    assert_eq!(meta.extra["job_id"], job.job_id.as_str());
    assert_eq!(meta.extra["cost_method"], job.cost_method.as_str());
    batch
}

async fn submit(
    client: &mut rci_proto::v1::coordinator_client::CoordinatorClient<tonic::transport::Channel>,
    spec: v1::GenerateSpec,
    method: &str,
) -> v1::Job {
    client
        .submit_job(v1::SubmitJobRequest {
            generate: Some(spec),
            cost_method: method.into(),
            ..Default::default()
        })
        .await
        .expect("submit")
        .into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn generate_and_label_matches_the_embedded_path() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 30.0).await;
    let a1 = actor("a1", &coord, &red).await;
    let a2 = actor("a2", &coord, &red).await;
    let mut c = coordinator_client(&coord).await;

    for (spec, method) in [
        (reach_spec(64, 11, 0), "sparse"),
        (reach_spec(64, 12, 3), "uniform"),
    ] {
        let job = submit(&mut c, spec.clone(), method).await;
        assert_eq!(job.shards_total, 4);
        let done = wait_job(&mut c, &job.job_id, Duration::from_secs(60)).await;
        assert_eq!((done.episodes_done, done.shards_done), (64, 4));
        let got = read(&done);
        assert_eq!(got.len() as u64, done.steps_done);
        let want = embedded(&spec, method);
        assert!(
            got == want,
            "dataset over gRPC differs from the embedded path ({method})"
        );
        // Once the dataset is written the redistributor drops the job's spooled shards.
        let spooled = dir.path().join("spool").join(&done.job_id);
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while spooled.exists() {
            assert!(
                std::time::Instant::now() < deadline,
                "{} was never released",
                spooled.display()
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    let listed = c
        .list_jobs(v1::ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.jobs.len(), 2);

    // Every server answers the standard health check.
    for s in [&red, &coord, &a1, &a2] {
        let mut h = tonic_health::pb::health_client::HealthClient::new(channel(s).await);
        let r = h
            .check(tonic_health::pb::HealthCheckRequest::default())
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            r.status(),
            tonic_health::pb::health_check_response::ServingStatus::Serving
        );
    }
    // ... and reflection lists its services (what grpcurl needs).
    for (s, want) in [
        (&coord, "rci.v1.Coordinator"),
        (&coord, "rci.v1.ActorRegistry"),
        (&a1, "rci.v1.Actor"),
        (&red, "rci.v1.Redistributor"),
    ] {
        let names = reflected_services(s).await;
        assert!(names.iter().any(|n| n == want), "{want} not in {names:?}");
        assert!(
            names.iter().any(|n| n == "grpc.health.v1.Health"),
            "{names:?}"
        );
    }
    for s in [a1, a2, coord, red] {
        s.stop().await;
    }
}

async fn reflected_services(s: &Server) -> Vec<String> {
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut client = ServerReflectionClient::new(channel(s).await);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = client
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let resp = stream
        .message()
        .await
        .unwrap()
        .expect("a reflection response");
    match resp.message_response {
        Some(MessageResponse::ListServicesResponse(l)) => {
            l.service.into_iter().map(|s| s.name).collect()
        }
        other => panic!("unexpected reflection answer {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_dead_actors_shard_is_reissued_and_counted_once() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 1.0).await;
    let mut c = coordinator_client(&coord).await;
    let spec = reach_spec(48, 5, 2);
    let job = submit(&mut c, spec.clone(), "sparse").await;

    // An actor registers, leases the first shard and dies without a word.
    let mut rogue = ActorRegistryClient::new(channel(&coord).await);
    let id = rogue
        .register(v1::RegisterRequest {
            name: "doomed".into(),
            threads: 1,
        })
        .await
        .unwrap()
        .into_inner()
        .actor_id;
    let lease = rogue
        .pull_work(v1::PullWorkRequest {
            actor_id: id.clone(),
        })
        .await
        .unwrap()
        .into_inner()
        .lease
        .expect("a shard");
    assert_eq!((lease.shard_id, lease.attempt), (0, 1));

    let healthy = actor("healthy", &coord, &red).await;
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(60)).await;
    assert_eq!((done.episodes_done, done.shards_done), (48, 3));
    let got = read(&done);
    let ids: Vec<u64> = got.episodes.iter().map(|e| e.episode_id).collect();
    assert_eq!(
        ids,
        (0..48).collect::<Vec<_>>(),
        "every episode exactly once"
    );
    assert!(got == embedded(&spec, "sparse"));

    // The dead actor's late completion changes nothing.
    let late = rogue
        .complete_shard(v1::CompleteShardRequest {
            actor_id: id,
            job_id: job.job_id.clone(),
            shard_id: 0,
            attempt: 1,
            episodes: 16,
            steps: 999,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(!late.recorded);
    let after = c
        .get_job(v1::GetJobRequest {
            job_id: job.job_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(after.steps_done, done.steps_done);
    for s in [healthy, coord, red] {
        s.stop().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_actor_killed_mid_job_loses_and_duplicates_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 1.0).await;
    let mut c = coordinator_client(&coord).await;
    // Highway is slow enough (tens of ms a shard) to kill the actor between shards.
    let spec = v1::GenerateSpec {
        env: "highway".into(),
        episodes: 48,
        seed: 21,
        ..Default::default()
    };
    let job = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(spec.clone()),
            cost_method: "sparse".into(),
            shard_episodes: 6,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let doomed = actor("doomed", &coord, &red).await;
    let get = v1::GetJobRequest {
        job_id: job.job_id.clone(),
    };
    let before_kill = tokio::time::timeout(Duration::from_secs(60), async {
        loop {
            let j = c.get_job(get.clone()).await.unwrap().into_inner();
            if j.shards_done >= 1 {
                return j;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await
    .expect("the first actor completes a shard");
    doomed.kill().await;
    let at_kill = c.get_job(get.clone()).await.unwrap().into_inner();
    assert!(
        at_kill.shards_done < at_kill.shards_total,
        "the actor finished the whole job before it was killed ({before_kill:?})"
    );
    let rescuer = actor("rescuer", &coord, &red).await;
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(120)).await;
    assert_eq!((done.episodes_done, done.shards_done), (48, 8));
    let got = read(&done);
    let ids: Vec<u64> = got.episodes.iter().map(|e| e.episode_id).collect();
    assert_eq!(
        ids,
        (0..48).collect::<Vec<_>>(),
        "every episode exactly once"
    );
    assert!(got == embedded(&spec, "sparse"));
    for s in [rescuer, coord, red] {
        s.stop().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn shards_the_redistributor_lacks_are_reissued_and_cancel_stops_work() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 30.0).await;
    let mut c = coordinator_client(&coord).await;
    let spec = reach_spec(32, 8, 1);
    let job = submit(&mut c, spec.clone(), "sparse").await;

    // An actor reports shard 0 done without uploading it (its data never arrived).
    let mut reg = ActorRegistryClient::new(channel(&coord).await);
    let id = reg
        .register(v1::RegisterRequest::default())
        .await
        .unwrap()
        .into_inner()
        .actor_id;
    let lease = reg
        .pull_work(v1::PullWorkRequest {
            actor_id: id.clone(),
        })
        .await
        .unwrap()
        .into_inner()
        .lease
        .unwrap();
    let recorded = reg
        .complete_shard(v1::CompleteShardRequest {
            actor_id: id.clone(),
            job_id: job.job_id.clone(),
            shard_id: lease.shard_id,
            attempt: lease.attempt,
            episodes: 16,
            steps: 1,
        })
        .await
        .unwrap()
        .into_inner()
        .recorded;
    assert!(recorded);
    // A real actor does the rest; the coordinator finds shard 0 missing at the
    // redistributor, re-issues it, and the job still ends with every episode once.
    let a = actor("a", &coord, &red).await;
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(60)).await;
    let got = read(&done);
    assert!(got == embedded(&spec, "sparse"));
    assert_eq!(
        done.steps_done,
        got.len() as u64,
        "the bogus count was replaced"
    );
    a.stop().await;

    // A cancelled job hands out no more work.
    let queued = submit(&mut c, reach_spec(16, 1, 0), "sparse").await;
    let cancelled = c
        .cancel_job(v1::GetJobRequest {
            job_id: queued.job_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(cancelled.state(), JobState::Cancelled);
    let none = reg
        .pull_work(v1::PullWorkRequest { actor_id: id })
        .await
        .unwrap()
        .into_inner()
        .lease;
    assert!(none.is_none());
    let watched = wait_job(&mut c, &queued.job_id, Duration::from_secs(5)).await;
    assert_eq!(watched.state(), JobState::Cancelled);
    for s in [coord, red] {
        s.stop().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_restarted_coordinator_resumes_its_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let data = dir.path().join("coord");
    let coord = coordinator(data.clone(), &red, 30.0).await;
    let mut c = coordinator_client(&coord).await;
    let spec = reach_spec(40, 9, 0);
    let job = submit(&mut c, spec.clone(), "uniform").await;
    // Half the work happens before the restart: lease and finish shard 0 by hand.
    let (mut reg, id, lease, part) = upload_one_shard_by_hand(&coord, &red, &job.job_id).await;
    reg.complete_shard(v1::CompleteShardRequest {
        actor_id: id,
        job_id: job.job_id.clone(),
        shard_id: lease.shard_id,
        attempt: lease.attempt,
        episodes: part.num_episodes() as u64,
        steps: part.len() as u64,
    })
    .await
    .unwrap();
    coord.stop().await;

    let coord = coordinator(data, &red, 30.0).await;
    let mut c = coordinator_client(&coord).await;
    let before = c
        .get_job(v1::GetJobRequest {
            job_id: job.job_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((before.state(), before.shards_done), (JobState::Running, 1));
    let a = actor("after-restart", &coord, &red).await;
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(60)).await;
    assert!(read(&done) == embedded(&spec, "uniform"));
    for s in [a, coord, red] {
        s.stop().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_cancelled_job_releases_its_spooled_shards() {
    let dir = tempfile::tempdir().unwrap();
    let spool = dir.path().join("spool");
    let red = redistributor(spool.clone()).await;
    let coord = coordinator(dir.path().join("coord"), &red, 30.0).await;
    let mut c = coordinator_client(&coord).await;
    let job = submit(&mut c, reach_spec(16, 8, 2), "sparse").await;
    // One shard uploaded by hand; the other never comes.
    upload_one_shard_by_hand(&coord, &red, &job.job_id).await;
    let job_spool = spool.join(&job.job_id);
    assert!(job_spool.exists(), "the shard is spooled");
    let cancelled = c
        .cancel_job(v1::GetJobRequest {
            job_id: job.job_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(cancelled.state(), JobState::Cancelled);
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while job_spool.exists() && std::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(
        !job_spool.exists(),
        "the cancelled job's spool was not released"
    );
    for s in [coord, red] {
        s.stop().await;
    }
}

/// Act as an actor by hand: register, lease the next shard, roll it out and upload it
/// (not completed). Returns the registry client, the actor id, the lease and the batch.
async fn upload_one_shard_by_hand(
    coord: &Server,
    red: &Server,
    job_id: &str,
) -> (
    ActorRegistryClient<tonic::transport::Channel>,
    String,
    v1::ShardLease,
    TrajectoryBatch,
) {
    let mut reg = ActorRegistryClient::new(channel(coord).await);
    let mut redc = RedistributorClient::new(channel(red).await);
    let id = reg
        .register(v1::RegisterRequest::default())
        .await
        .unwrap()
        .into_inner()
        .actor_id;
    let lease = reg
        .pull_work(v1::PullWorkRequest {
            actor_id: id.clone(),
        })
        .await
        .unwrap()
        .into_inner()
        .lease
        .unwrap();
    let mut cfg =
        rci_env_rpc::spec::generate_config(lease.generate.as_ref().unwrap(), "g").unwrap();
    cfg.shard = Some(lease.episode_start..lease.episode_end);
    let part = rci_rollout::generate(&cfg, &|_| {}).unwrap();
    let msgs = rci_proto::stream_end::put_shard_messages(
        v1::ShardKey {
            job_id: job_id.to_string(),
            shard_id: lease.shard_id,
            shm_sequence: None,
            episode_start: lease.episode_start,
            episode_end: lease.episode_end,
        },
        rci_proto::batch_to_chunks(&part),
    );
    redc.put_shard(tokio_stream::iter(msgs)).await.unwrap();
    (reg, id, lease, part)
}

/// A redistributor that is down (a crashed one restarting) is not the shard's fault: the
/// actor keeps its lease and retries the upload, so the shard spends no attempt. With one
/// attempt per shard, a shard given back would fail the job (it did before the retry: the
/// compose crash test saw a shard burn all 5 attempts in the 1.5 s a killed redistributor
/// took to come back).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_upload_waits_for_a_restarting_redistributor_without_spending_attempts() {
    let dir = tempfile::tempdir().unwrap();
    // the redistributor's address, free until it starts
    let addr = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    let uri = format!("http://{addr}");
    let coord = rci_cluster::coordinator(rci_coordinator::CoordinatorConfig {
        data_dir: dir.path().join("coord"),
        redistributor: uri.clone(),
        lease_ttl_s: 30.0,
        heartbeat_s: 1.0,
        shard_episodes: 16,
        poll_ms: 50,
        grace_s: 5.0,
        max_attempts: 1,
        ..Default::default()
    })
    .await
    .unwrap();
    let _actor = rci_cluster::actor(rci_actor::ActorConfig {
        coordinator: coord.uri(),
        redistributor: uri,
        name: "patient".into(),
        threads: 1,
        poll_ms: 50,
        grace_s: 5.0,
        ..Default::default()
    })
    .await
    .unwrap();
    let mut c = coordinator_client(&coord).await;
    let job = submit(&mut c, reach_spec(32, 5, 0), "sparse").await;
    // the actor rolls out its first shard and finds no redistributor
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let now = c
        .get_job(v1::GetJobRequest {
            job_id: job.job_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(now.state(), JobState::Running, "{now:?}");
    assert_eq!(now.shards_done, 0, "no redistributor yet: {now:?}");
    let listener = tokio::net::TcpListener::bind(addr).await.unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let red = tokio::spawn(rci_redistributor::serve(
        listener,
        rci_redistributor::RedistributorConfig {
            spool_dir: dir.path().join("spool"),
            grace_s: 5.0,
            ..Default::default()
        },
        async {
            let _ = stopped.await;
        },
    ));
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(60)).await;
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
    assert_eq!((done.episodes_done, done.shards_done), (32, 2));
    let _ = stop.send(());
    red.await.unwrap().unwrap();
}
