//! Generate, label, cost, then train BCQ-Lagrangian on the learner and evaluate it: one job.

use std::time::Duration;

use rci_e2e::*;
use rci_proto::v1::learner_client::LearnerClient;
use rci_proto::v1::{self, JobState};
use tonic::Code;

fn train_spec(q: f64) -> v1::TrainSpec {
    v1::TrainSpec {
        budget_percentile: q,
        preset: "quick".into(),
        updates: 20,
        eval_episodes: 4,
        seed: 1,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_job_trains_and_evaluates_on_the_learner() {
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let lrn = learner(dir.path().join("learner"), dir.path().to_path_buf()).await;
    let coord = coordinator_with(dir.path().join("coord"), &red, 30.0, Some(&lrn)).await;
    let act = actor("a", &coord, &red).await;
    let mut c = coordinator_client(&coord).await;

    // Bad training specs are refused at submission, naming the field.
    for (spec, field) in [
        (train_spec(101.0), "train.budget_percentile"),
        (train_spec(-0.5), "train.budget_percentile"),
        (train_spec(f64::NAN), "train.budget_percentile"),
        (
            v1::TrainSpec {
                preset: "huge".into(),
                ..train_spec(30.0)
            },
            "train.preset",
        ),
        (
            v1::TrainSpec {
                updates: u64::MAX,
                ..train_spec(30.0)
            },
            "train.updates",
        ),
    ] {
        let e = c
            .submit_job(v1::SubmitJobRequest {
                generate: Some(reach_spec(32, 2, 0)),
                cost_method: "uniform".into(),
                train: Some(spec),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(e.message().starts_with(field), "{field}: {}", e.message());
    }

    let job = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(reach_spec(32, 2, 0)),
            cost_method: "uniform".into(),
            train: Some(train_spec(30.0)),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(120)).await;
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
    let t = done.train.expect("a training report");
    assert_eq!(t.updates, 20);
    assert!(t.budget.is_finite() && t.budget >= 0.0);
    let eval = t.eval.expect("an evaluation");
    assert_eq!(eval.episodes, 4);
    assert!((0.0..=1.0).contains(&eval.violation_rate));

    // The run can be evaluated again and its checkpoint fetched.
    let mut l = LearnerClient::new(channel(&lrn).await);
    let again = l
        .evaluate(v1::EvaluateRequest {
            run_id: t.run_id.clone(),
            episodes: 2,
            seed: 9,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again.episodes, 2);
    let mut files = std::collections::BTreeSet::new();
    let mut stream = l
        .get_checkpoint(v1::GetCheckpointRequest {
            run_id: t.run_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    while let Some(ch) = stream.message().await.unwrap() {
        assert!(ch.data.len() <= 1024 * 1024);
        files.insert(ch.file);
    }
    assert!(
        files.contains("model.safetensors") && files.contains("run.json"),
        "{files:?}"
    );

    // The learner refuses bad requests by field, too.
    let outside = l
        .train(v1::TrainRequest {
            dataset_path: "/etc/hostname".into(),
            spec: Some(train_spec(30.0)),
        })
        .await
        .unwrap_err();
    assert_eq!(outside.code(), Code::InvalidArgument);
    assert!(
        outside.message().starts_with("dataset_path"),
        "{}",
        outside.message()
    );
    let e = l
        .evaluate(v1::EvaluateRequest {
            run_id: "../x".into(),
            episodes: 1,
            seed: 0,
        })
        .await
        .unwrap_err();
    assert!(e.message().starts_with("run_id"), "{}", e.message());

    for s in [act, coord, lrn, red] {
        s.stop().await;
    }
}

/// A labeled Safe-reach dataset under `root` (sparse costs: the labeler's own).
fn reach_dataset(root: &std::path::Path) -> String {
    let cfg = rci_service::spec::generate_config(&reach_spec(48, 3, 0), "resume").unwrap();
    let batch = rci_rollout::generate(&cfg, &|_| {}).unwrap();
    let meta = rci_data::DatasetMeta::new(
        cfg.env.kind().name(),
        serde_json::to_value(&cfg.env).unwrap(),
        cfg.labeler,
        cfg.seed,
        &batch,
    );
    let path = root.join("resume.parquet");
    rci_data::write_dataset(&path, &batch, &meta).unwrap();
    path.display().to_string()
}

async fn learner_every(data_dir: std::path::PathBuf, root: std::path::PathBuf) -> Server {
    rci_cluster::learner(rci_learner::LearnerConfig {
        data_dir,
        dataset_root: root,
        grace_s: 20.0,
        checkpoint_every: 10,
        ..Default::default()
    })
    .await
    .expect("learner")
}

/// A shutdown mid-training checkpoints and answers UNAVAILABLE; the same request on a new
/// learner over the same folder resumes and ends exactly where an uninterrupted run ends; a
/// finished run is answered again without training.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stopped_training_resumes_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let dataset = reach_dataset(&root);
    let request = v1::TrainRequest {
        dataset_path: dataset,
        spec: Some(v1::TrainSpec {
            updates: 400,
            eval_episodes: 8,
            ..train_spec(30.0)
        }),
    };

    // uninterrupted, in its own folder
    let whole = learner_every(root.join("whole"), root.clone()).await;
    let mut l = LearnerClient::new(channel(&whole).await);
    let want = l.train(request.clone()).await.unwrap().into_inner();
    whole.stop().await;

    // stopped once it has a checkpoint, then resumed by a new learner on the same folder
    let first = learner_every(root.join("cut"), root.clone()).await;
    let mut l = LearnerClient::new(channel(&first).await);
    let call = tokio::spawn({
        let request = request.clone();
        async move { l.train(request).await }
    });
    let partial = root
        .join("cut")
        .join("runs")
        .join(&want.run_id)
        .join("partial");
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while !partial.join("state.json").exists() {
        assert!(
            std::time::Instant::now() < deadline,
            "no checkpoint appeared"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    first.stop().await;
    let stopped = call.await.unwrap().unwrap_err();
    assert_eq!(stopped.code(), Code::Unavailable, "{stopped:?}");
    assert!(
        stopped.message().contains("resumes"),
        "{}",
        stopped.message()
    );
    assert!(
        partial.join("state.json").exists(),
        "the checkpoint is kept"
    );

    let second = learner_every(root.join("cut"), root.clone()).await;
    let mut l = LearnerClient::new(channel(&second).await);
    let got = l.train(request.clone()).await.unwrap().into_inner();
    assert_eq!(
        got, want,
        "the resumed run ends where the uninterrupted one does"
    );
    assert!(
        !partial.exists(),
        "a finished run keeps no partial checkpoint"
    );
    // finished: answered from run.json, the same
    let t = std::time::Instant::now();
    assert_eq!(l.train(request).await.unwrap().into_inner(), want);
    assert!(t.elapsed() < Duration::from_secs(5), "it trained again");
    second.stop().await;
}
