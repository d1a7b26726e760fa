//! Every service's Prometheus endpoint, scraped over HTTP after a real job: the coordinator's
//! job and shard gauges, the actors' and redistributor's throughput counters, the batcher's
//! flush sizes and the learner's request counts.

use std::time::Duration;

use rci_e2e::*;
use rci_proto::v1::redistributor_client::RedistributorClient;
use rci_proto::v1::{self, JobState};

/// A free local address (bound once and released; the service binds it again).
fn free_addr() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().to_string()
}

async fn scrape(addr: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    // the endpoint comes up as the service starts serving: retry for a while
    let mut tries = 0;
    let mut s = loop {
        match tokio::net::TcpStream::connect(addr).await {
            Ok(s) => break s,
            Err(e) if tries < 100 => {
                tries += 1;
                let _ = e;
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(e) => panic!("metrics endpoint {addr}: {e}"),
        }
    };
    s.write_all(b"GET /metrics HTTP/1.1\r\nhost: rci\r\n\r\n")
        .await
        .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    assert!(out.starts_with("HTTP/1.1 200"), "{out}");
    out
}

/// The value of the series `name` with exactly these labels (in any order).
fn value(text: &str, name: &str, labels: &[(&str, &str)]) -> f64 {
    let mut want: Vec<String> = labels.iter().map(|(k, v)| format!("{k}=\"{v}\"")).collect();
    want.sort();
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .find_map(|l| {
            let (series, v) = l.rsplit_once(' ')?;
            let (n, rest) = series.split_once('{').unwrap_or((series, "}"));
            let mut got: Vec<String> = rest
                .trim_end_matches('}')
                .split(',')
                .filter(|p| !p.is_empty())
                .map(str::to_string)
                .collect();
            got.sort();
            (n == name && got == want).then(|| v.parse().ok())?
        })
        .unwrap_or_else(|| panic!("no series {name}{labels:?} in:\n{text}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn every_service_exports_its_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let (m_red, m_coord, m_actor, m_learner) = (free_addr(), free_addr(), free_addr(), free_addr());
    let red = rci_cluster::redistributor(rci_redistributor::RedistributorConfig {
        spool_dir: dir.path().join("spool"),
        grace_s: 5.0,
        metrics_listen: Some(m_red.clone()),
        ..Default::default()
    })
    .await
    .unwrap();
    let learner = rci_cluster::learner(rci_learner::LearnerConfig {
        data_dir: dir.path().join("learner"),
        dataset_root: dir.path().to_path_buf(),
        grace_s: 5.0,
        metrics_listen: Some(m_learner.clone()),
        ..Default::default()
    })
    .await
    .unwrap();
    let coord = rci_cluster::coordinator(rci_coordinator::CoordinatorConfig {
        data_dir: dir.path().join("coord"),
        redistributor: red.uri(),
        learner: Some(learner.uri()),
        lease_ttl_s: 10.0,
        heartbeat_s: 1.0,
        shard_episodes: 16,
        poll_ms: 50,
        grace_s: 5.0,
        metrics_listen: Some(m_coord.clone()),
        ..Default::default()
    })
    .await
    .unwrap();
    let _actor = rci_cluster::actor(rci_actor::ActorConfig {
        coordinator: coord.uri(),
        redistributor: red.uri(),
        name: "metrics-actor".into(),
        threads: 1,
        poll_ms: 50,
        grace_s: 5.0,
        metrics_listen: Some(m_actor.clone()),
        ..Default::default()
    })
    .await
    .unwrap();

    // before any job: every state is listed at 0
    let before = scrape(&m_coord).await;
    assert_eq!(
        value(
            &before,
            "rci_jobs",
            &[("service", "coordinator"), ("state", "succeeded")]
        ),
        0.0
    );

    let mut client = coordinator_client(&coord).await;
    let job = client
        .submit_job(v1::SubmitJobRequest {
            generate: Some(reach_spec(48, 3, 0)),
            cost_method: "sparse".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let done = wait_job(&mut client, &job.job_id, Duration::from_secs(240)).await;
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");

    let c = scrape(&m_coord).await;
    assert_eq!(
        value(
            &c,
            "rci_jobs",
            &[("service", "coordinator"), ("state", "succeeded")]
        ),
        1.0
    );
    assert_eq!(
        value(
            &c,
            "rci_shards_completed_total",
            &[("service", "coordinator")]
        ),
        3.0
    );
    assert!(value(&c, "rci_shards_leased_total", &[("service", "coordinator")]) >= 3.0);
    assert_eq!(
        value(
            &c,
            "rci_lease_expiries_total",
            &[("service", "coordinator")]
        ),
        0.0
    );
    assert_eq!(
        value(
            &c,
            "rci_shards",
            &[("service", "coordinator"), ("state", "pending")]
        ),
        0.0
    );

    let a = scrape(&m_actor).await;
    assert_eq!(
        value(&a, "rci_trajectories_total", &[("service", "actor")]),
        48.0
    );
    assert_eq!(
        value(&a, "rci_env_steps_total", &[("service", "actor")]),
        done.steps_done as f64
    );
    // a fitted model's inference goes through the cross-request batcher
    let mut rc = RedistributorClient::new(channel(&red).await);
    let cfg = rci_env_rpc::spec::generate_config(&reach_spec(24, 3, 0), "g").unwrap();
    let batch = rci_rollout::generate(&cfg, &|_| {}).unwrap();
    let header = |model_id: &str| v1::RedistributeHeader {
        cost_method: if model_id.is_empty() { "rci" } else { "" }.into(),
        cost_config_json: r#"{"decomp": {"hidden": 8, "epochs": 2, "batch_size": 8}}"#.into(),
        seed: 5,
        model_id: model_id.into(),
        ..Default::default()
    };
    let msgs = |h| {
        tokio_stream::iter(rci_proto::stream_end::redistribute_messages(
            h,
            rci_proto::batch_to_chunks(&batch),
        ))
    };
    let fitted = rc.fit(msgs(header(""))).await.unwrap().into_inner();
    let mut out = rc
        .redistribute(msgs(header(&fitted.model_id)))
        .await
        .unwrap()
        .into_inner();
    while out.message().await.unwrap().is_some() {}

    let r = scrape(&m_red).await;
    let red_series = |name| value(&r, name, &[("service", "redistributor")]);
    assert_eq!(red_series("rci_redistributed_total"), 48.0 + 24.0);
    assert!(red_series("rci_batcher_flush_trajectories_count") >= 1.0);
    assert_eq!(red_series("rci_batcher_flush_trajectories_sum"), 24.0);

    // the learner answers a bad request and counts it by outcome
    let mut lc = rci_proto::v1::learner_client::LearnerClient::new(channel(&learner).await);
    let bad = lc.train(v1::TrainRequest::default()).await;
    assert!(bad.is_err());
    let l = scrape(&m_learner).await;
    assert_eq!(
        value(
            &l,
            "rci_learner_trainings_total",
            &[("outcome", "invalid_argument"), ("service", "learner")]
        ),
        1.0
    );
    assert_eq!(
        value(
            &l,
            "rci_learner_active",
            &[("kind", "train"), ("service", "learner")]
        ),
        0.0
    );

    // the learner's policy service counts its forward passes (none yet: a Describe of an
    // unknown run is refused before any)
    let mut pc = rci_proto::v1::policy_client::PolicyClient::new(channel(&learner).await);
    let e = pc
        .describe(v1::DescribeRequest {
            run_id: "run-none".into(),
        })
        .await
        .expect_err("no such run");
    assert_eq!(e.code(), tonic::Code::NotFound, "{e:?}");
    let l = scrape(&m_learner).await;
    assert_eq!(
        value(
            &l,
            "rci_policy_flush_requests_count",
            &[("service", "learner")]
        ),
        0.0
    );

    // every metric the shipped Grafana dashboard queries is one some service exports
    let all = [c, a, r, l].concat();
    let dash = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../deploy/observability/grafana/dashboards/rci-metrics.json");
    let dash: serde_json::Value = serde_json::from_slice(&std::fs::read(dash).unwrap()).unwrap();
    let mut queried = Vec::new();
    for p in dash["panels"].as_array().unwrap() {
        for t in p["targets"].as_array().unwrap() {
            queried.extend(metric_names(t["expr"].as_str().unwrap()));
        }
    }
    assert!(queried.len() >= 10, "{queried:?}");
    for name in queried {
        let base = ["_bucket", "_sum", "_count"]
            .iter()
            .find_map(|s| name.strip_suffix(s))
            .unwrap_or(&name);
        assert!(
            all.contains(&format!("# TYPE {base} ")),
            "the dashboard queries {name}, which no service exports"
        );
    }
}

/// The `rci_*` identifiers in a PromQL expression.
fn metric_names(expr: &str) -> Vec<String> {
    let mut out = Vec::new();
    let b = expr.as_bytes();
    let mut i = 0;
    while let Some(k) = expr[i..].find("rci_") {
        let start = i + k;
        let mut end = start;
        while end < b.len() && (b[end].is_ascii_alphanumeric() || b[end] == b'_') {
            end += 1;
        }
        out.push(expr[start..end].to_string());
        i = end;
    }
    out
}
