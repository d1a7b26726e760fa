//! Malformed input, table-driven: each request fails with INVALID_ARGUMENT naming the
//! field, nothing is stored, and the services keep serving.

use rci_e2e::*;
use rci_proto::v1;
use rci_proto::v1::redistributor_client::RedistributorClient;
use tonic::Code;

fn submission(f: impl FnOnce(&mut v1::SubmitJobRequest)) -> v1::SubmitJobRequest {
    let mut r = v1::SubmitJobRequest {
        generate: Some(reach_spec(8, 1, 0)),
        cost_method: "sparse".into(),
        ..Default::default()
    };
    f(&mut r);
    r
}

fn spec_with(f: impl FnOnce(&mut v1::GenerateSpec)) -> v1::SubmitJobRequest {
    submission(|r| f(r.generate.as_mut().unwrap()))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_submissions_and_chunks_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 30.0).await;
    let mut c = coordinator_client(&coord).await;

    let cases: Vec<(v1::SubmitJobRequest, &str)> = vec![
        (submission(|r| r.generate = None), "generate"),
        (spec_with(|g| g.env = "mars".into()), "generate.env"),
        (spec_with(|g| g.env = String::new()), "generate.env"),
        (spec_with(|g| g.episodes = 0), "generate.episodes"),
        (spec_with(|g| g.episodes = u64::MAX), "generate.episodes"),
        (
            spec_with(|g| g.label_noise_k = u32::MAX),
            "generate.label_noise_k",
        ),
        (
            spec_with(|g| g.env_config_json = "[1, 2]".into()),
            "generate.env_config_json",
        ),
        (
            spec_with(|g| g.env_config_json = r#"{"env": "highway"}"#.into()),
            "generate.env_config_json",
        ),
        (
            spec_with(|g| {
                g.policy_mix = vec![v1::PolicyWeight {
                    policy: "oracle-driver".into(),
                    weight: 1,
                }]
            }),
            "generate.policy_mix[0].policy",
        ),
        (
            spec_with(|g| {
                g.policy_mix = vec![v1::PolicyWeight {
                    policy: "ppo".into(),
                    weight: 1,
                }]
            }),
            "generate.policy_mix[0].policy",
        ),
        // poison configs that once passed and then made every actor panic or overflow
        (
            spec_with(|g| g.env_config_json = r#"{"target_range": 0.0}"#.into()),
            "generate.env_config_json",
        ),
        (
            spec_with(|g| g.env_config_json = r#"{"target_range": 1e39}"#.into()),
            "generate.env_config_json",
        ),
        (
            spec_with(|g| {
                g.env_config_json = r#"{"max_steps": 500000, "hazard_radius": 0.0}"#.into();
                g.episodes = 1;
            }),
            "generate.env_config_json",
        ),
        // within the simulator's limits, but a shard over the coordinator's max_shard_bytes
        (
            submission(|r| {
                r.generate.as_mut().unwrap().env_config_json = r#"{"max_steps": 10000}"#.into();
                r.generate.as_mut().unwrap().episodes = 1_000;
                r.shard_episodes = 1_000;
            }),
            "shard_episodes",
        ),
        (
            submission(|r| r.cost_method = "magic".into()),
            "cost_method",
        ),
        (submission(|r| r.cost_method = String::new()), "cost_method"),
        (
            submission(|r| r.cost_config_json = "{nope".into()),
            "cost_config_json",
        ),
        (
            submission(|r| r.cost_config_json = r#"{"unknown_knob": 1}"#.into()),
            "cost_config_json",
        ),
        (
            submission(|r| r.cost_config_json = r#"{"decomp": {"hidden": 0}}"#.into()),
            "cost_config_json.decomp.hidden",
        ),
        (
            submission(|r| {
                r.generate.as_mut().unwrap().episodes = 1_000_000;
                r.shard_episodes = 1;
            }),
            "shard_episodes",
        ),
    ];
    for (req, field) in cases {
        let e = c.submit_job(req.clone()).await.expect_err(field);
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(
            e.message().starts_with(&format!("{field}: ")),
            "expected the message to name `{field}`: {}",
            e.message()
        );
    }
    for bad_id in ["", "no-such-job"] {
        let e = c
            .get_job(v1::GetJobRequest {
                job_id: bad_id.into(),
            })
            .await
            .unwrap_err();
        assert!(matches!(e.code(), Code::InvalidArgument | Code::NotFound));
    }
    let listed = c.list_jobs(v1::ListJobsRequest::default()).await.unwrap();
    assert!(
        listed.into_inner().jobs.is_empty(),
        "a refused job was stored"
    );

    // Malformed trajectory chunks to the redistributor: refused, and nothing spooled.
    let good = {
        let cfg = rci_env_rpc::spec::generate_config(&reach_spec(2, 1, 0), "g").unwrap();
        rci_proto::batch_to_chunks(&rci_rollout::generate(&cfg, &|_| {}).unwrap()).remove(0)
    };
    type Mutation = Box<dyn Fn(&mut v1::TrajectoryChunk)>;
    let chunk_cases: Vec<(Mutation, &str)> = vec![
        (
            Box::new(|c: &mut v1::TrajectoryChunk| c.rewards[0] = f32::NAN),
            "chunk[0].rewards",
        ),
        (
            Box::new(|c: &mut v1::TrajectoryChunk| c.observations[3] = f32::INFINITY),
            "chunk[0].observations",
        ),
        (
            Box::new(|c: &mut v1::TrajectoryChunk| c.obs_dim += 1),
            "chunk[0].observations",
        ),
        (
            Box::new(|c: &mut v1::TrajectoryChunk| c.act_dim = 0),
            "chunk[0].act_dim",
        ),
        (
            Box::new(|c: &mut v1::TrajectoryChunk| {
                c.actions.pop();
            }),
            "chunk[0].actions",
        ),
        (
            Box::new(|c: &mut v1::TrajectoryChunk| c.episode_lengths.clear()),
            "chunk[0].episode_lengths",
        ),
        (
            Box::new(|c: &mut v1::TrajectoryChunk| c.episodes.clear()),
            "chunk[0].episodes",
        ),
        (
            Box::new(|c: &mut v1::TrajectoryChunk| c.episode_lengths[0] = 0),
            "chunk[0].episode_lengths[0]",
        ),
    ];
    let mut r = RedistributorClient::new(channel(&red).await);
    let key = |job_id: &str, ids: std::ops::Range<u64>| v1::ShardKey {
        job_id: job_id.into(),
        shard_id: 0,
        shm_sequence: None,
        episode_start: ids.start,
        episode_end: ids.end,
    };
    let put = |job_id: &str, chunk: Option<v1::TrajectoryChunk>| {
        let msgs = rci_proto::stream_end::put_shard_messages(
            key(job_id, 0..2),
            chunk.into_iter().collect(),
        );
        tokio_stream::iter(msgs)
    };
    for (mutate, field) in chunk_cases {
        let mut chunk = good.clone();
        mutate(&mut chunk);
        let e = r.put_shard(put("bad-job", Some(chunk))).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(e.message().starts_with(field), "{field}: {}", e.message());
    }
    for (job_id, chunk, field) in [
        ("bad-job", None, "chunk"),
        ("../escape", Some(good.clone()), "key.job_id"),
        ("", Some(good.clone()), "key.job_id"),
    ] {
        let e = r.put_shard(put(job_id, chunk)).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(e.message().starts_with(field), "{field}: {}", e.message());
    }
    // Streams cut short, miscounted, or with ids that are not the key's range in order.
    let all = |job_id: &str, ids, chunk: v1::TrajectoryChunk| {
        rci_proto::stream_end::put_shard_messages(key(job_id, ids), vec![chunk])
    };
    let mut cut = all("bad-job", 0..2, good.clone());
    cut.pop(); // a cancelled client: the stream just stops
    let mut miscounted = all("bad-job", 0..2, good.clone());
    miscounted[2] = v1::PutShardRequest {
        msg: Some(v1::put_shard_request::Msg::End(rci_proto::stream_end::end(
            2,
        ))),
    };
    let mut after_end = all("bad-job", 0..2, good.clone());
    after_end.push(after_end[1].clone());
    let mut duplicated = good.clone();
    duplicated.episodes[1].episode_id = duplicated.episodes[0].episode_id;
    let mut reordered = good.clone();
    let (a, b) = (
        reordered.episodes[0].episode_id,
        reordered.episodes[1].episode_id,
    );
    reordered.episodes[0].episode_id = b;
    reordered.episodes[1].episode_id = a;
    let stream_cases: Vec<(Vec<v1::PutShardRequest>, &str)> = vec![
        (cut, "end"),
        (miscounted, "end.messages"),
        (after_end, "end"),
        (all("bad-job", 0..2, duplicated), "chunk"),
        (all("bad-job", 0..2, reordered), "chunk"),
        (all("bad-job", 4..6, good.clone()), "chunk"),
        (all("bad-job", 0..3, good.clone()), "chunk"),
        (all("bad-job", 2..2, good.clone()), "key.episode_end"),
    ];
    for (msgs, field) in stream_cases {
        let e = r.put_shard(tokio_stream::iter(msgs)).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(e.message().starts_with(field), "{field}: {}", e.message());
    }
    assert!(
        !dir.path().join("spool").join("bad-job").exists(),
        "a refused shard was spooled"
    );
    // Unknown cost method on Redistribute.
    let header = v1::RedistributeRequest {
        msg: Some(v1::redistribute_request::Msg::Header(
            v1::RedistributeHeader {
                cost_method: "telepathy".into(),
                ..Default::default()
            },
        )),
    };
    let e = r
        .redistribute(tokio_stream::iter([
            header,
            v1::RedistributeRequest {
                msg: Some(v1::redistribute_request::Msg::End(
                    rci_proto::stream_end::end(0),
                )),
            },
        ]))
        .await
        .unwrap_err();
    assert!(
        e.message().starts_with("header.cost_method"),
        "{}",
        e.message()
    );

    // Both still serve: a good shard is stored and a good job accepted.
    r.put_shard(put("good-job", Some(good))).await.unwrap();
    let ok = c.submit_job(submission(|_| {})).await.unwrap().into_inner();
    assert_eq!(ok.state(), v1::JobState::Queued);
    coord.stop().await;
    red.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn release_job_refuses_paths_and_is_idempotent() {
    let dir = tempfile::tempdir().unwrap();
    let spool = dir.path().join("spool");
    let red = redistributor(spool.clone()).await;
    let mut r = RedistributorClient::new(channel(&red).await);
    for bad in ["", "../etc", "a/b", "models"] {
        let e = r
            .release_job(v1::ReleaseJobRequest { job_id: bad.into() })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{bad:?}: {e:?}");
        assert!(e.message().starts_with("job_id"), "{}", e.message());
    }
    assert!(spool.exists(), "the spool itself is untouched");
    let none = r
        .release_job(v1::ReleaseJobRequest {
            job_id: "never-seen".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((none.shards_removed, none.bytes_freed), (0, 0));
    red.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_keyed_submission_is_idempotent() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 30.0).await;
    let mut c = coordinator_client(&coord).await;
    let keyed = |seed: u64, key: &str| v1::SubmitJobRequest {
        generate: Some(reach_spec(8, seed, 0)),
        cost_method: "sparse".into(),
        request_id: key.into(),
        ..Default::default()
    };
    let first = c
        .submit_job(keyed(1, "retry-me"))
        .await
        .unwrap()
        .into_inner();
    let again = c
        .submit_job(keyed(1, "retry-me"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(first.job_id, "job-retry-me");
    assert_eq!(again.job_id, first.job_id);
    let e = c.submit_job(keyed(2, "retry-me")).await.unwrap_err();
    assert_eq!(e.code(), Code::AlreadyExists, "{e:?}");
    assert!(e.message().starts_with("request_id"), "{}", e.message());
    let e = c.submit_job(keyed(1, "no/slashes")).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().starts_with("request_id"), "{}", e.message());
    let listed = c
        .list_jobs(v1::ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.jobs.len(), 1, "one job for three keyed submissions");
    for s in [coord, red] {
        s.stop().await;
    }
}

/// A message over the receiver's limit is RESOURCE_EXHAUSTED (the gRPC convention; tonic's
/// codec says OUT_OF_RANGE), on a unary call and inside a client stream, and the service
/// keeps serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_oversize_message_is_resource_exhausted() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 30.0).await;
    let mut c = coordinator_client(&coord).await;
    let huge = " ".repeat(rci_proto::MAX_MESSAGE_BYTES + 1);
    let e = c
        .submit_job(spec_with(|g| g.env_config_json = huge.clone()))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("too large"), "{}", e.message());

    let mut r = RedistributorClient::connect(red.uri()).await.unwrap();
    let key = v1::ShardKey {
        job_id: "big-job".into(),
        shard_id: 0,
        shm_sequence: None,
        episode_start: 0,
        episode_end: 1,
    };
    let mut msgs = rci_proto::stream_end::put_shard_messages(key, vec![]);
    // the stream's second message (where the chunk goes) padded past the limit
    msgs.insert(
        1,
        v1::PutShardRequest {
            msg: Some(v1::put_shard_request::Msg::Chunk(v1::TrajectoryChunk {
                observations: vec![0.0; rci_proto::MAX_MESSAGE_BYTES / 4 + 1],
                ..Default::default()
            })),
        },
    );
    let e = r.put_shard(tokio_stream::iter(msgs)).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");

    let ok = c.submit_job(submission(|_| {})).await.unwrap().into_inner();
    assert_eq!(ok.state(), v1::JobState::Queued);
    coord.stop().await;
    red.stop().await;
}

/// A shard an actor was still uploading when its job ended (a cancel, or a duplicate lease
/// finishing late) lands after the release and is not kept; a restarted redistributor
/// sweeps what a crash left: released jobs' directories and half-written files.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shards_after_a_release_and_crash_leftovers_are_not_kept() {
    let dir = tempfile::tempdir().unwrap();
    let spool = dir.path().join("spool");
    let red = redistributor(spool.clone()).await;
    let mut r = RedistributorClient::new(channel(&red).await);
    let chunk = {
        let cfg = rci_env_rpc::spec::generate_config(&reach_spec(2, 1, 0), "g").unwrap();
        rci_proto::batch_to_chunks(&rci_rollout::generate(&cfg, &|_| {}).unwrap()).remove(0)
    };
    let put = |job_id: &str, shard_id: u32| {
        let key = v1::ShardKey {
            job_id: job_id.into(),
            shard_id,
            shm_sequence: None,
            episode_start: 0,
            episode_end: 2,
        };
        tokio_stream::iter(rci_proto::stream_end::put_shard_messages(
            key,
            vec![chunk.clone()],
        ))
    };
    r.put_shard(put("job-a", 0)).await.unwrap();
    let released = r
        .release_job(v1::ReleaseJobRequest {
            job_id: "job-a".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(released.shards_removed, 1);
    // the in-flight upload lands 0.2 s later: refused, and nothing of it stays
    let e = r.put_shard(put("job-a", 1)).await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(e.message().starts_with("key.job_id: "), "{}", e.message());
    assert!(!spool.join("job-a").exists(), "a late shard was kept");
    for reserved in ["models", "released"] {
        let e = r.put_shard(put(reserved, 0)).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{reserved}: {e:?}");
    }
    // other jobs are untouched
    r.put_shard(put("job-b", 0)).await.unwrap();
    red.stop().await;

    // What a crash leaves: a released job's directory (crash between the tombstone and the
    // removal) and a half-written shard of a live job.
    std::fs::create_dir_all(spool.join("job-a")).unwrap();
    std::fs::write(spool.join("job-a").join("shard-000003.pb"), b"late").unwrap();
    std::fs::write(spool.join("job-b").join(".shard-000001.pb.tmp-77"), b"half").unwrap();
    let red = redistributor(spool.clone()).await;
    // the sweep runs before the server answers its first call
    let mut r = RedistributorClient::new(channel(&red).await);
    let e = r.put_shard(put("models", 0)).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(!spool.join("job-a").exists(), "the orphan was not swept");
    assert!(!spool.join("job-b").join(".shard-000001.pb.tmp-77").exists());
    assert!(
        spool.join("job-b").join("shard-000000.pb").exists(),
        "a live job's shard was swept"
    );
    red.stop().await;
}
