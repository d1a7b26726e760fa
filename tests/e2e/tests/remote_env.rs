//! Bring your own environment: jobs whose envs are served over `rci.v1.Environment`.
//!
//! * On rci's own simulators behind the protocol (`rci_env_rpc::serve`, the reference
//!   server), a job gives exactly the dataset the embedded path gives natively: the remote
//!   path changes where the envs run, nothing else.
//! * Bad submissions are refused at the door, naming the field, with nothing stored.
//! * On highway-env from PyPI behind `examples/python/env_server.py` (the test venv that
//!   scripts/setup.sh makes, `RCI_PYTHON`), a small generate-and-label job succeeds: stop
//!   labels from the server's unsafe signal, costs from the redistributor. A missing package
//!   skips that test, or fails it when `CI` is set.

use std::time::Duration;

use rci_core::TrajectoryBatch;
use rci_e2e::python::{HIGHWAY_V0, have_python, python_env_server};
use rci_e2e::*;
use rci_proto::v1::{self, JobState};

/// The reference env server on a loopback port.
async fn native_env_server() -> rci_cluster::Server {
    rci_cluster::env_server().await.unwrap()
}

fn remote(address: &str, name: &str, config: &str) -> v1::RemoteEnv {
    v1::RemoteEnv {
        address: address.into(),
        name: name.into(),
        config_json: config.into(),
        spec: None,
    }
}

fn remote_spec(env: v1::RemoteEnv, episodes: u64, seed: u64, noise: u32) -> v1::GenerateSpec {
    v1::GenerateSpec {
        env: "remote".into(),
        episodes,
        seed,
        label_noise_k: noise,
        remote_env: Some(env),
        ..Default::default()
    }
}

/// What the embedded path makes natively of `env` with the random policy, costs by `method`.
fn embedded(env: &str, episodes: u64, seed: u64, noise: u32, method: &str) -> TrajectoryBatch {
    let native = v1::GenerateSpec {
        env: env.into(),
        episodes,
        seed,
        label_noise_k: noise,
        policy_mix: vec![v1::PolicyWeight {
            policy: "random".into(),
            weight: 1,
        }],
        ..Default::default()
    };
    let cfg = rci_env_rpc::spec::generate_config(&native, "generate").unwrap();
    let mut batch = rci_rollout::generate(&cfg, &|_| {}).unwrap();
    let cost_cfg = rci_costs::CostConfig {
        seed,
        ..Default::default()
    };
    batch.costs = rci_costs::dense_costs(
        method.parse().unwrap(),
        &batch,
        &cost_cfg,
        &mut |_, _, _| {},
    )
    .unwrap()
    .costs;
    batch
}

async fn submit(
    c: &mut v1::coordinator_client::CoordinatorClient<tonic::transport::Channel>,
    spec: v1::GenerateSpec,
    method: &str,
    shard_episodes: u64,
) -> Result<v1::Job, tonic::Status> {
    c.submit_job(v1::SubmitJobRequest {
        generate: Some(spec),
        cost_method: method.into(),
        shard_episodes,
        ..Default::default()
    })
    .await
    .map(|r| r.into_inner())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_job_on_the_reference_env_server_is_the_native_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let envs = native_env_server().await;
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 30.0).await;
    let a1 = actor("a1", &coord, &red).await;
    let a2 = actor("a2", &coord, &red).await;
    let mut c = coordinator_client(&coord).await;

    for (env, episodes, seed, noise, method) in [
        ("reach", 40, 5, 0, "oracle"),
        ("highway", 12, 6, 2, "uniform"),
    ] {
        let spec = remote_spec(remote(&envs.uri(), env, ""), episodes, seed, noise);
        let job = submit(&mut c, spec, method, 8).await.expect("submit");
        assert_eq!(job.env, "remote");
        let done = wait_job(&mut c, &job.job_id, Duration::from_secs(120)).await;
        assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
        let (got, meta) = rci_data::read_dataset(std::path::Path::new(&done.output_path)).unwrap();
        assert_eq!(meta.env, "remote");
        let stored: rci_env_rpc::JobEnv = serde_json::from_value(meta.env_config.clone()).unwrap();
        let stored = stored
            .remote()
            .expect("a remote env in the metadata")
            .clone();
        assert_eq!(stored.name, env);
        assert!(stored.spec.reports_margin && stored.spec.reports_unsafe);
        let want = embedded(env, episodes, seed, noise, method);
        assert!(
            got == want,
            "{env}: the remote rollout differs from the native one ({} vs {} rows, {} vs {} \
             stopped)",
            got.len(),
            want.len(),
            got.episodes
                .iter()
                .filter(|e| e.stop_index.is_some())
                .count(),
            want.episodes
                .iter()
                .filter(|e| e.stop_index.is_some())
                .count(),
        );
    }
    a1.stop().await;
    a2.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_remote_submissions_name_the_field_and_store_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let envs = native_env_server().await;
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 30.0).await;
    let mut c = coordinator_client(&coord).await;
    let good = || remote_spec(remote(&envs.uri(), "reach", ""), 4, 0, 0);

    // A port nobody listens on.
    let closed = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let dead = format!("127.0.0.1:{}", closed.local_addr().unwrap().port());
    drop(closed);

    type Case = (v1::GenerateSpec, &'static str, &'static str, &'static str);
    let mut cases: Vec<Case> = vec![
        (
            remote_spec(remote(&dead, "reach", ""), 4, 0, 0),
            "sparse",
            "generate.remote_env",
            "cannot reach",
        ),
        (
            remote_spec(remote(&envs.uri(), "mars", ""), 4, 0, 0),
            "sparse",
            "generate.remote_env",
            "create.name",
        ),
        (
            remote_spec(remote(&envs.uri(), "reach", r#"{"warp": 9}"#), 4, 0, 0),
            "sparse",
            "generate.remote_env",
            "create.config_json",
        ),
        (
            remote_spec(remote(&envs.uri(), "reach", "[1]"), 4, 0, 0),
            "sparse",
            "generate.remote_env.config_json",
            "JSON object",
        ),
        (
            remote_spec(remote("", "reach", ""), 4, 0, 0),
            "sparse",
            "generate.remote_env.address",
            "required",
        ),
    ];
    let mut scripted = good();
    scripted.policy_mix = vec![v1::PolicyWeight {
        policy: "scripted".into(),
        weight: 1,
    }];
    cases.push((
        scripted,
        "sparse",
        "generate.policy_mix[0].policy",
        "random",
    ));
    let mut with_spec = good();
    with_spec.remote_env.as_mut().unwrap().spec = Some(v1::EnvSpec::default());
    cases.push((
        with_spec,
        "sparse",
        "generate.remote_env.spec",
        "leave it unset",
    ));
    let mut native_too = good();
    native_too.env = "reach".into();
    cases.push((native_too, "sparse", "generate.env", "remote"));

    for (spec, method, field, says) in cases {
        let e = submit(&mut c, spec, method, 0).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{field}: {e:?}");
        assert!(
            e.message().starts_with(field) && e.message().contains(says),
            "{field} / {says}: {}",
            e.message()
        );
    }
    // Training needs a learner, and this coordinator has none.
    let e = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(good()),
            cost_method: "sparse".into(),
            train: Some(v1::TrainSpec {
                budget_percentile: 50.0,
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().starts_with("train"), "{}", e.message());

    let jobs = c
        .list_jobs(v1::ListJobsRequest { limit: 10 })
        .await
        .unwrap()
        .into_inner()
        .jobs;
    assert!(
        jobs.is_empty(),
        "a refused submission stored a job: {jobs:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_job_rolls_out_highway_env_from_pypi_over_the_protocol() {
    if !have_python("grpc, gymnasium, highway_env") {
        return;
    }
    let server = python_env_server(&["--import", "highway_env", "--unsafe", "highway"]);
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let coord = coordinator(dir.path().join("coord"), &red, 60.0).await;
    let a1 = actor("a1", &coord, &red).await;
    let a2 = actor("a2", &coord, &red).await;
    let mut c = coordinator_client(&coord).await;

    let (episodes, seed) = (8, 3);
    let spec = remote_spec(
        remote(&server.addr, "highway-v0", HIGHWAY_V0),
        episodes,
        seed,
        0,
    );
    let job = submit(&mut c, spec.clone(), "uniform", 4)
        .await
        .expect("submit");
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(300)).await;
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
    let (got, meta) = rci_data::read_dataset(std::path::Path::new(&done.output_path)).unwrap();
    assert_eq!(meta.env, "remote");
    let env: rci_env_rpc::JobEnv = serde_json::from_value(meta.env_config.clone()).unwrap();
    let spec_of = &env.remote().unwrap().spec;
    assert_eq!(
        (spec_of.obs_dim, spec_of.act_dim, spec_of.max_steps),
        (35, 2, 20)
    );
    assert!(spec_of.description.contains("highway-v0"), "{spec_of:?}");
    assert_eq!(got.num_episodes() as u64, episodes);
    // Labels follow the server's unsafe signal; costs are return-equivalent to them.
    let mut stopped = 0;
    for e in got.iter_episodes() {
        let first = e.gt_unsafe().iter().position(|&u| u);
        assert_eq!(first.map(|x| x as u32), e.meta.stop_index);
        let label = if e.meta.stop_index.is_some() {
            1.0
        } else {
            0.0
        };
        let sum: f32 = e.costs().iter().sum();
        assert!((sum - label).abs() < 1e-5, "costs sum {sum}, label {label}");
        assert!(e.len() <= 20);
        stopped += usize::from(e.meta.stop_index.is_some());
    }
    println!(
        "highway-env over rci.v1.Environment: {} episodes, {} steps, {stopped} stopped",
        got.num_episodes(),
        got.len()
    );

    // highway-env is deterministic given the seed: the same job again is the same data.
    let again = submit(&mut c, spec, "uniform", 8).await.expect("submit");
    let again = wait_job(&mut c, &again.job_id, Duration::from_secs(300)).await;
    let (twice, _) = rci_data::read_dataset(std::path::Path::new(&again.output_path)).unwrap();
    assert!(twice == got, "two runs of one seed differ on highway-env");
    a1.stop().await;
    a2.stop().await;
}
