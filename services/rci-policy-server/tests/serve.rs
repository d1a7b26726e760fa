//! The Policy service over a real socket: actions equal the library's, merged calls equal
//! lone ones bit for bit, merging happens, and bad requests are refused naming the field.

mod common;

use std::time::Duration;

use rci_bcql::EvalLatent;
use rci_policy_server::{BatchOptions, PolicyStore};
use rci_proto::v1::policy_client::PolicyClient;
use rci_proto::v1::{ActRequest, DescribeRequest};
use tonic::Code;
use tonic::transport::Channel;

async fn start(
    store: PolicyStore,
    batch: BatchOptions,
) -> (PolicyClient<Channel>, std::sync::Arc<rci_service::Metrics>) {
    let metrics = rci_service::Metrics::new("policy");
    let svc = rci_policy_server::service(store, batch, &metrics).unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(
        rci_service::server()
            .add_service(svc)
            .serve_with_incoming(rci_service::incoming(listener)),
    );
    let client = PolicyClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    (client, metrics)
}

fn act(run: &str, obs: Vec<f32>, rows: u32, deterministic: bool) -> ActRequest {
    ActRequest {
        run_id: run.into(),
        observations: obs,
        rows,
        deterministic,
    }
}

/// The value of the Prometheus sample `name` (any labels) in `text`.
fn sample(text: &str, name: &str) -> f64 {
    text.lines()
        .filter(|l| {
            l.strip_prefix(name)
                .is_some_and(|r| r.starts_with(['{', ' ']))
        })
        .find_map(|l| l.rsplit(' ').next().and_then(|v| v.parse().ok()))
        .unwrap_or_else(|| panic!("no sample {name} in\n{text}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn served_actions_are_the_agents_and_merged_calls_equal_lone_ones() {
    let root = tempfile::tempdir().unwrap();
    let (s, a) = (6, 2);
    let l = common::trained_run(
        &root.path().join("run-a"),
        s,
        a,
        1,
        serde_json::json!({"env": "reach"}),
    );
    // a second policy of other dimensions: groups never mix runs
    common::trained_run(&root.path().join("run-b"), 4, 3, 2, serde_json::json!(null));
    let batch = BatchOptions {
        max_rows: 1024,
        max_wait: Duration::from_millis(20),
    };
    let (client, metrics) = start(PolicyStore::runs(root.path(), Some("run.json")), batch).await;

    let n = 64;
    let obs = common::states(n, s);
    let mut want = vec![0f32; n * a];
    l.agent().act_with(EvalLatent::Zero, &obs, n, &mut want);

    // one call of 64 rows
    let r = client
        .clone()
        .act(act("run-a", obs.clone(), n as u32, true))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.rows, r.act_dim), (n as u32, a as u32));
    assert_eq!(
        r.actions, want,
        "served actions are BcqlAgent::act_with(Zero)'s"
    );

    // 64 concurrent calls of one row, and calls for the other run among them
    let mut calls = Vec::new();
    for i in 0..n {
        let mut c = client.clone();
        let row = obs[i * s..(i + 1) * s].to_vec();
        calls.push(tokio::spawn(async move {
            c.act(act("run-a", row, 1, true))
                .await
                .unwrap()
                .into_inner()
        }));
        if i % 8 == 0 {
            let mut c = client.clone();
            calls.push(tokio::spawn(async move {
                c.act(act("run-b", common::states(1, 4), 1, true))
                    .await
                    .unwrap()
                    .into_inner()
            }));
        }
    }
    let mut got = Vec::new();
    for c in calls {
        let r = c.await.unwrap();
        if r.act_dim == a as u32 {
            got.extend(r.actions);
        } else {
            assert_eq!(r.actions.len(), 3);
        }
    }
    assert_eq!(
        got, want,
        "a row's deterministic action does not depend on its batch"
    );
    let text = metrics.render();
    let flushes = sample(&text, "rci_policy_flush_requests_count");
    let merged = sample(&text, "rci_policy_flush_requests_sum");
    assert_eq!(merged, (1 + n + n / 8) as f64, "every call answered once");
    assert!(
        flushes < (1 + n) as f64 / 2.0,
        "concurrent calls were merged: {flushes} flushes"
    );

    // sampled calls: in the box, and the same state gets different latents
    let r = client
        .clone()
        .act(act(
            "run-a",
            [obs[..s].to_vec(), obs[..s].to_vec()].concat(),
            2,
            false,
        ))
        .await
        .unwrap()
        .into_inner();
    assert!(r.actions.iter().all(|x| x.abs() <= 1.0));
    assert_ne!(
        r.actions[..a],
        r.actions[a..],
        "sampled latents differ per row"
    );

    let info = client
        .clone()
        .describe(DescribeRequest {
            run_id: "run-a".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (info.obs_dim, info.act_dim, info.updates),
        (s as u32, a as u32, 10)
    );
    assert_eq!(info.env_json, r#"{"env":"reach"}"#);
    assert_eq!(info.final_lambda, l.lambda());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_are_refused_naming_the_field_and_unfinished_runs_are_not_served() {
    let root = tempfile::tempdir().unwrap();
    common::trained_run(&root.path().join("run-a"), 3, 2, 1, serde_json::json!(null));
    // a checkpoint without the learner's finished marker
    common::trained_run(
        &root.path().join("run-partial"),
        3,
        2,
        2,
        serde_json::json!(null),
    );
    std::fs::remove_file(root.path().join("run-partial/run.json")).unwrap();
    let (client, _) = start(
        PolicyStore::runs(root.path(), Some("run.json")),
        BatchOptions::default(),
    )
    .await;
    let cases: Vec<(ActRequest, Code, &str)> = vec![
        (
            act("run-a", vec![0.0; 3], 0, true),
            Code::InvalidArgument,
            "rows",
        ),
        (
            act("run-a", vec![0.0; 3 * 4097], 4097, true),
            Code::InvalidArgument,
            "rows",
        ),
        (
            act("run-a", vec![0.0; 5], 2, true),
            Code::InvalidArgument,
            "observations",
        ),
        (
            act("run-a", vec![0.0; 4], 2, true),
            Code::InvalidArgument,
            "rows * obs_dim",
        ),
        (
            act("run-a", vec![0.0, f32::NAN, 0.0], 1, true),
            Code::InvalidArgument,
            "observations[1]",
        ),
        (
            act("", vec![0.0; 3], 1, true),
            Code::InvalidArgument,
            "run_id",
        ),
        (
            act("../run-a", vec![0.0; 3], 1, true),
            Code::InvalidArgument,
            "run_id",
        ),
        (
            act("run-zzz", vec![0.0; 3], 1, true),
            Code::NotFound,
            "run-zzz",
        ),
        (
            act("run-partial", vec![0.0; 3], 1, true),
            Code::NotFound,
            "run-partial",
        ),
    ];
    for (req, code, names) in cases {
        let e = client.clone().act(req.clone()).await.expect_err("refused");
        assert_eq!(e.code(), code, "{req:?}: {e:?}");
        assert!(
            e.message().contains(names),
            "{req:?}: `{}` should name {names}",
            e.message()
        );
    }
    // the service still answers
    client
        .clone()
        .act(act("run-a", vec![0.0; 3], 1, true))
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_single_checkpoint_server_answers_an_empty_run_id() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("my_run");
    let l = common::trained_run(&dir, 3, 2, 1, serde_json::json!(null));
    let (client, _) = start(PolicyStore::single(&dir).unwrap(), BatchOptions::default()).await;
    let obs = common::states(2, 3);
    let mut want = vec![0f32; 4];
    l.agent().act_with(EvalLatent::Zero, &obs, 2, &mut want);
    let r = client
        .clone()
        .act(act("", obs, 2, true))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.actions, want);
    assert!(
        PolicyStore::single(root.path()).is_err(),
        "a folder without a checkpoint is refused"
    );
}
