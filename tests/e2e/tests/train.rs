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
        learner: String::new(),
        eval_env: None,
        bcql_config_json: String::new(),
        budget: None,
        dataset_path: String::new(),
    }
}

/// A redistributor, a learner whose dataset root is `dir`, a coordinator that trains on it and
/// one actor, in that order.
async fn training_cluster(dir: &std::path::Path) -> [Server; 4] {
    let red = redistributor(dir.join("spool")).await;
    let lrn = learner(dir.join("learner"), dir.to_path_buf()).await;
    let coord = coordinator_with(dir.join("coord"), &red, 30.0, Some(&lrn)).await;
    let act = actor("a", &coord, &red).await;
    [red, lrn, coord, act]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_job_trains_and_evaluates_on_the_learner() {
    let dir = tempfile::tempdir().unwrap();
    let [red, lrn, coord, act] = training_cluster(dir.path()).await;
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
        // what only a client calling the learner itself may set
        (
            v1::TrainSpec {
                budget: Some(0.5),
                ..train_spec(30.0)
            },
            "train.budget",
        ),
        (
            v1::TrainSpec {
                preset: String::new(),
                bcql_config_json: "{}".into(),
                ..train_spec(30.0)
            },
            "train.bcql_config_json",
        ),
        (
            v1::TrainSpec {
                dataset_path: "/elsewhere.parquet".into(),
                ..train_spec(30.0)
            },
            "train.dataset_path",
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
    let cfg = rci_env_rpc::spec::generate_config(&reach_spec(48, 3, 0), "resume").unwrap();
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

/// The partial checkpoint folder of `run_id` under the learner data dir `data`, once the
/// run has saved its first checkpoint there.
async fn first_checkpoint(data: &std::path::Path, run_id: &str) -> std::path::PathBuf {
    let partial = data.join("runs").join(run_id).join("partial");
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while !partial.join("state.json").exists() {
        assert!(
            std::time::Instant::now() < deadline,
            "no checkpoint appeared"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    partial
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
    let partial = first_checkpoint(&root.join("cut"), &want.run_id).await;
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

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-4 * a.abs().max(b.abs()).max(1e-6)
}

/// TrainMany trains its specs as one stacked model and answers what Train answers for each
/// (same run ids and budgets, lambda within 1e-4); it shares Train's runs (cache, resume) and
/// refuses a stack of unequal configurations by field.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn train_many_answers_what_train_answers_for_each_spec() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let dataset = reach_dataset(&root);
    let spec = |q: f64, seed: u64| v1::TrainSpec {
        updates: 120,
        eval_episodes: 4,
        seed,
        ..train_spec(q)
    };
    // two budgets, two seeds, and one spec named twice
    let specs = vec![spec(30.0, 1), spec(50.0, 1), spec(30.0, 2), spec(30.0, 1)];

    let alone = learner_every(root.join("alone"), root.clone()).await;
    let mut l = LearnerClient::new(channel(&alone).await);
    let mut want = Vec::new();
    for s in &specs {
        let r = v1::TrainRequest {
            dataset_path: dataset.clone(),
            spec: Some(s.clone()),
        };
        want.push(l.train(r).await.unwrap().into_inner());
    }
    alone.stop().await;

    let many = |specs: Vec<v1::TrainSpec>| v1::TrainManyRequest {
        dataset_path: dataset.clone(),
        specs,
    };
    let stacked = learner_every(root.join("stacked"), root.clone()).await;
    let mut l = LearnerClient::new(channel(&stacked).await);
    for (req, field) in [
        (many(vec![]), "specs"),
        (
            many(vec![
                spec(30.0, 1),
                v1::TrainSpec {
                    updates: 60,
                    ..spec(30.0, 2)
                },
            ]),
            "specs[1].updates",
        ),
        (
            many(vec![spec(30.0, 1), spec(130.0, 2)]),
            "specs[1].budget_percentile",
        ),
    ] {
        let e = l.train_many(req).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(e.message().starts_with(field), "{field}: {}", e.message());
    }
    let got = l
        .train_many(many(specs.clone()))
        .await
        .unwrap()
        .into_inner()
        .runs;
    assert_eq!(got.len(), specs.len());
    for (g, w) in got.iter().zip(&want) {
        assert_eq!(
            (&g.run_id, g.budget.to_bits(), g.updates),
            (&w.run_id, w.budget.to_bits(), w.updates)
        );
        assert!(
            close(g.lambda, w.lambda),
            "lambda {} vs {}",
            g.lambda,
            w.lambda
        );
        assert_eq!(g.eval.as_ref().map(|e| e.episodes), Some(4));
    }
    assert_eq!(got[0], got[3], "a spec named twice is one run");
    assert_ne!(got[0].run_id, got[1].run_id);
    // Train of one of the specs is the finished stacked run, answered without training
    let t = std::time::Instant::now();
    let one = l
        .train(v1::TrainRequest {
            dataset_path: dataset.clone(),
            spec: Some(specs[2].clone()),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(one, got[2]);
    assert!(t.elapsed() < Duration::from_secs(5), "it trained again");
    stacked.stop().await;

    // stopped once a checkpoint exists, resumed by a new learner: the same answers
    let first = learner_every(root.join("cut"), root.clone()).await;
    let mut l = LearnerClient::new(channel(&first).await);
    let call = tokio::spawn({
        let req = many(specs.clone());
        async move { l.train_many(req).await }
    });
    first_checkpoint(&root.join("cut"), &want[1].run_id).await;
    first.stop().await;
    let stopped = call.await.unwrap().unwrap_err();
    assert_eq!(stopped.code(), Code::Unavailable, "{stopped:?}");
    let second = learner_every(root.join("cut"), root.clone()).await;
    let mut l = LearnerClient::new(channel(&second).await);
    let resumed = l.train_many(many(specs)).await.unwrap().into_inner().runs;
    assert_eq!(
        resumed, got,
        "the resumed stack ends where the whole one does"
    );
    second.stop().await;
}

/// A coordinator that crashes while its job trains on the learner comes back to a learner
/// still training that run (ABORTED, "already training"): it waits for that training rather
/// than spending the job's attempts (it used to fail the job within a second), and the job
/// ends with the training's result. Found by the compose crash test.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_coordinator_restarted_during_training_waits_for_it() {
    let dir = tempfile::tempdir().unwrap();
    let [red, lrn, coord, act] = training_cluster(dir.path()).await;
    let mut c = coordinator_client(&coord).await;
    let job = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(reach_spec(64, 5, 0)),
            cost_method: "uniform".into(),
            train: Some(v1::TrainSpec {
                updates: 400,
                ..train_spec(30.0)
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let deadline = std::time::Instant::now() + Duration::from_secs(300);
    loop {
        let j = c
            .get_job(v1::GetJobRequest {
                job_id: job.job_id.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        if j.stage == "train" {
            break;
        }
        assert!(
            j.state() == JobState::Running || j.state() == JobState::Queued,
            "{j:?}"
        );
        assert!(std::time::Instant::now() < deadline, "never trained: {j:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // the Train call is on its way; the coordinator dies under it
    tokio::time::sleep(Duration::from_millis(300)).await;
    act.stop().await;
    coord.kill().await;
    let dataset = dir
        .path()
        .join("coord/jobs")
        .join(&job.job_id)
        .join("dataset.parquet");
    let written = std::fs::metadata(&dataset)
        .and_then(|m| m.modified())
        .expect("the dataset is written before the train stage");
    let again = coordinator_with(dir.path().join("coord"), &red, 30.0, Some(&lrn)).await;
    let mut c = coordinator_client(&again).await;
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(300)).await;
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
    assert!(done.train.is_some(), "{done:?}");
    // the retry trained on the dataset already written: not costed and written again
    assert_eq!(
        std::fs::metadata(&dataset).unwrap().modified().unwrap(),
        written,
        "the retried job rewrote its dataset"
    );
    again.stop().await;
    lrn.stop().await;
    red.stop().await;
}

/// A job with `train_many` trains its specs on the learner as one stack (TrainMany) and
/// reports one run per spec, in order; each is the run a Train of its spec names (the
/// learner answers it from its cache). Submission checks the stack by field.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_job_trains_several_budgets_and_seeds_as_one_stack() {
    let dir = tempfile::tempdir().unwrap();
    let [red, lrn, coord, act] = training_cluster(dir.path()).await;
    let mut c = coordinator_client(&coord).await;
    let spec = |q: f64, seed: u64| v1::TrainSpec {
        seed,
        ..train_spec(q)
    };

    for (train, many, field) in [
        (Some(spec(30.0, 1)), vec![spec(30.0, 1)], "train_many"),
        (
            None,
            vec![
                spec(30.0, 1),
                v1::TrainSpec {
                    updates: 21,
                    ..spec(50.0, 1)
                },
            ],
            "train_many[1].updates",
        ),
        (
            None,
            vec![spec(30.0, 1), spec(150.0, 1)],
            "train_many[1].budget_percentile",
        ),
        (None, vec![spec(30.0, 1); 65], "train_many"),
    ] {
        let e = c
            .submit_job(v1::SubmitJobRequest {
                generate: Some(reach_spec(32, 2, 0)),
                cost_method: "uniform".into(),
                train,
                train_many: many,
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(e.message().starts_with(field), "{field}: {}", e.message());
    }

    let specs = vec![spec(30.0, 1), spec(50.0, 1), spec(30.0, 2)];
    let job = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(reach_spec(32, 2, 0)),
            cost_method: "uniform".into(),
            train_many: specs.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(180)).await;
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
    assert!(done.train.is_none(), "{done:?}");
    assert_eq!(done.train_many.len(), specs.len(), "{done:?}");
    let ids: std::collections::BTreeSet<_> = done.train_many.iter().map(|t| &t.run_id).collect();
    assert_eq!(ids.len(), specs.len(), "three distinct runs: {done:?}");
    for t in &done.train_many {
        assert_eq!(t.updates, 20);
        assert_eq!(t.eval.as_ref().map(|e| e.episodes), Some(4));
    }

    // each is the run Train names for its spec: answered from the learner's cache, equal
    let mut l = LearnerClient::new(channel(&lrn).await);
    for (s, want) in specs.iter().zip(&done.train_many) {
        let t = std::time::Instant::now();
        let got = l
            .train(v1::TrainRequest {
                dataset_path: done.output_path.clone(),
                spec: Some(s.clone()),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(&got, want);
        assert!(t.elapsed() < Duration::from_secs(5), "it trained again");
    }
    for s in [act, coord, lrn, red] {
        s.stop().await;
    }
}

/// The learner trains OSRL's behaviour-cloning baselines as runs like BCQ-L's: named by the
/// spec (the learner is part of the run id), cached, evaluated again, their checkpoint
/// fetched; an unknown learner is refused by field, and so is a BC spec in TrainMany.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_learner_trains_bc_baselines_as_runs() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let dataset = reach_dataset(&root);
    let lrn = learner_every(root.join("learner"), root.clone()).await;
    let mut l = LearnerClient::new(channel(&lrn).await);
    let bc = |learner: &str| v1::TrainRequest {
        dataset_path: dataset.clone(),
        spec: Some(v1::TrainSpec {
            updates: 50,
            learner: learner.into(),
            ..train_spec(30.0)
        }),
    };
    let all = l.train(bc("bc-all")).await.unwrap().into_inner();
    let safe = l.train(bc("bc-safe")).await.unwrap().into_inner();
    let bcql = l.train(bc("")).await.unwrap().into_inner();
    assert_eq!(l.train(bc("bcql")).await.unwrap().into_inner(), bcql);
    let ids = [&all.run_id, &safe.run_id, &bcql.run_id];
    assert!(
        ids[0] != ids[1] && ids[1] != ids[2] && ids[0] != ids[2],
        "{ids:?}"
    );
    for r in [&all, &safe] {
        assert_eq!(r.updates, 50);
        assert_eq!((r.budget, r.lambda), (0.0, 0.0));
        let e = r.eval.as_ref().expect("an evaluation");
        assert_eq!(e.episodes, 4);
        assert!((0.0..=1.0).contains(&e.violation_rate));
    }
    // cached: the same answer without training
    assert_eq!(l.train(bc("bc-all")).await.unwrap().into_inner(), all);
    let data = root.join("learner").join("runs").join(&all.run_id);
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("run.json")).unwrap()).unwrap();
    assert_eq!(record["baseline"], "bc-all");
    let again = l
        .evaluate(v1::EvaluateRequest {
            run_id: safe.run_id.clone(),
            episodes: 3,
            seed: 2,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again.episodes, 3);
    let mut files = std::collections::BTreeSet::new();
    let mut stream = l
        .get_checkpoint(v1::GetCheckpointRequest {
            run_id: all.run_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    while let Some(ch) = stream.message().await.unwrap() {
        files.insert(ch.file);
    }
    assert!(
        files.contains("model.safetensors") && files.contains("run.json"),
        "{files:?}"
    );

    let e = l.train(bc("bc-best")).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("spec.learner"), "{}", e.message());
    assert!(e.message().contains("bc-safe"), "{}", e.message());
    let e = l
        .train_many(v1::TrainManyRequest {
            dataset_path: dataset.clone(),
            specs: vec![train_spec(30.0), bc("bc-all").spec.unwrap()],
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message().starts_with("specs[1].learner"),
        "{}",
        e.message()
    );
    lrn.stop().await;
}
