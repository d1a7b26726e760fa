//! The redistributor's Fit keeps a decomposition model; Redistribute with its id applies it
//! without refitting, equal to the library's `ReturnDecomposer` on the same batch.

use rci_e2e::*;
use rci_proto::chunk::Assembler;
use rci_proto::v1;
use rci_proto::v1::redistributor_client::RedistributorClient;
use tonic::Code;

fn msgs(
    header: v1::RedistributeHeader,
    batch: &rci_core::TrajectoryBatch,
) -> impl tokio_stream::Stream<Item = v1::RedistributeRequest> + Send + 'static {
    let v = rci_proto::stream_end::redistribute_messages(header, rci_proto::batch_to_chunks(batch));
    tokio_stream::iter(v)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fitted_model_is_kept_and_applied() {
    let dir = tempfile::tempdir().unwrap();
    let spool = dir.path().join("spool");
    let red = redistributor(spool.clone()).await;
    let mut r = RedistributorClient::new(channel(&red).await);
    let cfg = rci_env_rpc::spec::generate_config(&reach_spec(24, 3, 0), "g").unwrap();
    let batch = rci_rollout::generate(&cfg, &|_| {}).unwrap();
    let tiny = r#"{"decomp": {"hidden": 8, "epochs": 2, "batch_size": 8}}"#;
    let header = |model_id: &str| v1::RedistributeHeader {
        cost_method: if model_id.is_empty() { "rci" } else { "" }.into(),
        cost_config_json: tiny.into(),
        seed: 5,
        model_id: model_id.into(),
        ..Default::default()
    };

    let fitted = r.fit(msgs(header(""), &batch)).await.unwrap().into_inner();
    assert_eq!(fitted.episodes, 24);
    assert!(fitted.max_return_error < 1e-4, "{fitted:?}");

    let mut stream = r
        .redistribute(msgs(header(&fitted.model_id), &batch))
        .await
        .unwrap()
        .into_inner();
    let mut asm = Assembler::new();
    while let Some(c) = stream.message().await.unwrap() {
        asm.push(c).unwrap();
    }
    let costed = asm.finish().unwrap().unwrap();
    let model =
        rci_decomp::ReturnDecomposer::load(spool.join("models").join(&fitted.model_id)).unwrap();
    let want = model.redistribute(&batch).unwrap().costs;
    assert_eq!(
        costed.costs, want,
        "the service applies the kept model as the library does"
    );
    for ep in costed.iter_episodes() {
        let sum: f64 = ep.costs().iter().map(|&c| f64::from(c)).sum();
        assert!((sum - f64::from(ep.meta.label())).abs() < 1e-5);
    }

    // Unknown or malformed model ids, and a method a model cannot give.
    for (id, method, code, field) in [
        ("model-nope", "", Code::NotFound, "header.model_id"),
        ("../../etc", "", Code::InvalidArgument, "header.model_id"),
        (
            fitted.model_id.as_str(),
            "uniform",
            Code::InvalidArgument,
            "header.cost_method",
        ),
    ] {
        let mut h = header(id);
        h.cost_method = method.into();
        let e = r.redistribute(msgs(h, &batch)).await.unwrap_err();
        assert_eq!(e.code(), code, "{id}: {e:?}");
        assert!(e.message().starts_with(field), "{field}: {}", e.message());
    }
    // The same episode id twice: costs come back by id, so the request is refused whole.
    let mut twice = batch.clone();
    twice.episodes[1].episode_id = twice.episodes[0].episode_id;
    let mut h = header("");
    h.cost_method = "sparse".into();
    let e = r.redistribute(msgs(h, &twice)).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(
        e.message().starts_with("chunk") && e.message().contains("repeats episode id"),
        "{}",
        e.message()
    );
    let mut bad = header("");
    bad.cost_config_json = r#"{"decomp": {"hidden": 0}}"#.into();
    let e = r.fit(msgs(bad, &batch)).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message().starts_with("header.cost_config_json"),
        "{}",
        e.message()
    );
    red.stop().await;
}

/// Concurrent requests applying one model are merged by the redistributor's batcher; each
/// still gets exactly its own trajectories' costs (equal to the model alone, up to float
/// rounding of a different minibatch), return-equivalent, and a malformed request among them
/// fails on its own without failing the others.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_requests_share_inference_batches_and_keep_their_own_costs() {
    let dir = tempfile::tempdir().unwrap();
    let spool = dir.path().join("spool");
    let red = rci_cluster::redistributor(rci_redistributor::RedistributorConfig {
        spool_dir: spool.clone(),
        grace_s: 1.0,
        // Long enough that the concurrent requests below land in one batch.
        batch_max_wait_ms: 50.0,
        ..Default::default()
    })
    .await
    .unwrap();
    let mut r = RedistributorClient::new(channel(&red).await);
    let spec = reach_spec(24, 4, 0);
    let cfg = rci_env_rpc::spec::generate_config(&spec, "g").unwrap();
    let batch = rci_rollout::generate(&cfg, &|_| {}).unwrap();
    let header = |model_id: &str| v1::RedistributeHeader {
        cost_method: "rci".into(),
        cost_config_json: r#"{"decomp": {"hidden": 8, "epochs": 2, "batch_size": 8}}"#.into(),
        seed: 1,
        model_id: model_id.into(),
        ..Default::default()
    };
    let model_id = r
        .fit(msgs(header(""), &batch))
        .await
        .unwrap()
        .into_inner()
        .model_id;
    let model = rci_decomp::ReturnDecomposer::load(spool.join("models").join(&model_id)).unwrap();

    let mut tasks = Vec::new();
    for i in 0..24u64 {
        let mut one_cfg = cfg.clone();
        one_cfg.shard = Some(i..i + 1);
        let mut one = rci_rollout::generate(&one_cfg, &|_| {}).unwrap();
        if i == 7 {
            // The model was fitted on reach's dimensions; this request has one more.
            one = rci_wire::testing::synthetic_batch(one.obs_dim + 1, one.act_dim, 1, 5, 9);
        }
        let (mut r, h) = (r.clone(), header(&model_id));
        tasks.push(tokio::spawn(async move {
            let got = match r.redistribute(msgs(h, &one)).await {
                Ok(s) => {
                    let mut s = s.into_inner();
                    let mut asm = Assembler::new();
                    loop {
                        match s.message().await {
                            Ok(Some(c)) => asm.push(c).unwrap(),
                            Ok(None) => break Ok(asm.finish().unwrap().unwrap()),
                            Err(e) => break Err(e),
                        }
                    }
                }
                Err(e) => Err(e),
            };
            (i, one, got)
        }));
    }
    for t in tasks {
        let (i, sent, got) = t.await.unwrap();
        if i == 7 {
            let e = got.expect_err("a batch of the wrong width must be refused");
            assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
            continue;
        }
        let got = got.unwrap_or_else(|e| panic!("request {i}: {e:?}"));
        let want = model.redistribute(&sent).unwrap().costs;
        assert_eq!(got.len(), sent.len());
        for (a, b) in got.costs.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5, "request {i}: {a} vs {b}");
        }
        let sum: f64 = got.costs.iter().map(|&c| f64::from(c)).sum();
        let label = f64::from(got.episode(0).meta.label());
        assert!((sum - label).abs() < 1e-5, "request {i}: {sum} vs {label}");
    }
    red.stop().await;
}
