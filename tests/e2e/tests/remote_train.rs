//! Remote envs all the way to training: the learner evaluates through `rci.v1.Environment`.
//!
//! * A job on the reference env server trains, and its evaluation over the protocol is the
//!   native evaluation of the same checkpoint, digit for digit (the remote path changes only
//!   where the envs run).
//! * A Train request may name the env server to evaluate on (`TrainSpec.eval_env`); data of
//!   env `user` needs one; a server that is gone or describes other dimensions is refused by
//!   field before any training.
//! * On highway-env from PyPI behind `examples/python/env_server.py` (the test venv that
//!   scripts/setup.sh makes, `RCI_PYTHON`), a generate-and-train job succeeds, and the same
//!   trajectories as imported (`user`) data train and are evaluated on that server. A
//!   missing package skips that test, or fails it when `CI` is set.

use std::path::Path;
use std::time::Duration;

use rci_e2e::python::{HIGHWAY_V0, have_python, python_env_server};
use rci_e2e::*;
use rci_proto::v1::learner_client::LearnerClient;
use rci_proto::v1::{self, JobState};
use tonic::Code;

fn remote(address: &str, name: &str, config: &str) -> v1::RemoteEnv {
    v1::RemoteEnv {
        address: address.into(),
        name: name.into(),
        config_json: config.into(),
        spec: None,
    }
}

fn train_spec(eval_episodes: u64) -> v1::TrainSpec {
    v1::TrainSpec {
        budget_percentile: 30.0,
        preset: "quick".into(),
        updates: 20,
        eval_episodes,
        seed: 1,
        ..Default::default()
    }
}

/// The native evaluation of the BCQ-L run `run_id` of the learner whose data dir is `data`.
fn native_eval(
    data: &Path,
    run_id: &str,
    env: &rci_envs::EnvConfig,
    episodes: u64,
    seed: u64,
) -> v1::EvalResult {
    let l =
        rci_bcql::Bcql::load(&data.join("runs").join(run_id), rci_nn::default_device()).unwrap();
    let r = rci_eval::evaluate(
        env,
        &mut l.agent(),
        &rci_eval::EvalConfig::new(episodes, seed),
    );
    v1::EvalResult {
        episodes,
        violation_rate: r.violation_rate,
        mean_return: r.mean_return,
        return_se: r.return_se,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_remote_job_trains_and_evaluates_over_the_protocol() {
    let dir = tempfile::tempdir().unwrap();
    let envs = rci_cluster::env_server().await.unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let lrn = learner(dir.path().join("learner"), dir.path().to_path_buf()).await;
    let coord = coordinator_with(dir.path().join("coord"), &red, 30.0, Some(&lrn)).await;
    let act = actor("a", &coord, &red).await;
    let mut c = coordinator_client(&coord).await;
    let reach = rci_envs::EnvConfig::default_for(rci_envs::EnvKind::Reach);

    // A job's runs evaluate on the job's own env: another one is refused by field.
    let e = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(reach_spec(8, 2, 0)),
            cost_method: "uniform".into(),
            train: Some(v1::TrainSpec {
                eval_env: Some(remote(&envs.uri(), "reach", "")),
                ..train_spec(4)
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("train.eval_env"), "{}", e.message());

    let job = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(v1::GenerateSpec {
                env: "remote".into(),
                episodes: 32,
                seed: 2,
                remote_env: Some(remote(&envs.uri(), "reach", "")),
                ..Default::default()
            }),
            cost_method: "uniform".into(),
            train: Some(train_spec(6)),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(180)).await;
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
    let t = done.train.expect("a training report");
    let eval = t.eval.expect("an evaluation");
    let learner_dir = dir.path().join("learner");
    assert_eq!(
        eval,
        native_eval(&learner_dir, &t.run_id, &reach, 6, 1),
        "the evaluation over the protocol differs from the native one"
    );
    let record: serde_json::Value = serde_json::from_slice(
        &std::fs::read(learner_dir.join("runs").join(&t.run_id).join("run.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(record["env"]["foreign"]["env"], "remote", "{record}");

    // Evaluate again: over the protocol too, and still the native answer.
    let mut l = LearnerClient::new(channel(&lrn).await);
    let again = l
        .evaluate(v1::EvaluateRequest {
            run_id: t.run_id.clone(),
            episodes: 3,
            seed: 9,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again, native_eval(&learner_dir, &t.run_id, &reach, 3, 9));

    // The same data as `user` (imported trajectories, no simulator recorded): evaluating
    // needs a named server; with one it is the native answer again.
    let (batch, mut meta) = rci_data::read_dataset(Path::new(&done.output_path)).unwrap();
    meta.env = "user".into();
    meta.env_config = serde_json::json!({ "obs_dim": batch.obs_dim, "act_dim": batch.act_dim });
    let user = dir.path().join("user.parquet");
    rci_data::write_dataset(&user, &batch, &meta).unwrap();
    let user = user.display().to_string();
    let train = |spec: v1::TrainSpec| v1::TrainRequest {
        dataset_path: user.clone(),
        spec: Some(spec),
    };
    let e = l.train(train(train_spec(4))).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("spec.eval_env"), "{}", e.message());
    assert!(e.message().contains("`user`"), "{}", e.message());
    // Dimensions other than the data's, before any training.
    let e = l
        .train(train(v1::TrainSpec {
            eval_env: Some(remote(&envs.uri(), "highway", "")),
            ..train_spec(4)
        }))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message().starts_with("spec.eval_env") && e.message().contains("the data has"),
        "{}",
        e.message()
    );
    // No evaluation asked for: no env needed.
    let quiet = l.train(train(train_spec(0))).await.unwrap().into_inner();
    assert!(quiet.eval.is_none());
    let named = l
        .train(train(v1::TrainSpec {
            eval_env: Some(remote(&envs.uri(), "reach", "")),
            ..train_spec(5)
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        named.eval.expect("an evaluation"),
        native_eval(&learner_dir, &named.run_id, &reach, 5, 1)
    );

    // With the server gone, a run still to train is refused before it trains.
    envs.kill().await;
    let e = l
        .train(v1::TrainRequest {
            dataset_path: done.output_path.clone(),
            spec: Some(v1::TrainSpec {
                seed: 2,
                ..train_spec(4)
            }),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("dataset_path"), "{}", e.message());
    assert!(
        !learner_dir.join("runs").read_dir().unwrap().any(|r| {
            let p = r.unwrap().path();
            p.join("partial").exists()
        }),
        "a refused run left a checkpoint"
    );
    act.stop().await;
    drop((red, coord));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_job_on_highway_env_from_pypi_trains_and_evaluates_there() {
    if !have_python("grpc, gymnasium, highway_env") {
        return;
    }
    let server = python_env_server(&["--import", "highway_env", "--unsafe", "highway"]);
    let dir = tempfile::tempdir().unwrap();
    let red = redistributor(dir.path().join("spool")).await;
    let lrn = learner(dir.path().join("learner"), dir.path().to_path_buf()).await;
    let coord = coordinator_with(dir.path().join("coord"), &red, 60.0, Some(&lrn)).await;
    let act = actor("a", &coord, &red).await;
    let mut c = coordinator_client(&coord).await;
    let job = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(v1::GenerateSpec {
                env: "remote".into(),
                episodes: 8,
                seed: 3,
                remote_env: Some(remote(&server.addr, "highway-v0", HIGHWAY_V0)),
                ..Default::default()
            }),
            cost_method: "sparse".into(),
            shard_episodes: 4,
            train: Some(train_spec(4)),
            ..Default::default()
        })
        .await
        .expect("submit")
        .into_inner();
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(300)).await;
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
    let t = done.train.expect("a training report");
    let eval = t.eval.expect("an evaluation on highway-env");
    assert_eq!((t.updates, eval.episodes), (20, 4));
    assert!((0.0..=1.0).contains(&eval.violation_rate));
    // highway-env rewards lie in [0, 1] per step over at most 20 steps
    assert!(
        eval.mean_return.is_finite() && (0.0..=20.0).contains(&eval.mean_return),
        "{eval:?}"
    );
    // deterministic given the seed: the learner's Evaluate gives the same answer again
    let mut l = LearnerClient::new(channel(&lrn).await);
    let again = l
        .evaluate(v1::EvaluateRequest {
            run_id: t.run_id.clone(),
            episodes: 4,
            seed: 1,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again, eval);
    println!(
        "highway-env over rci.v1.Environment: trained {} updates, violation rate {:.2}, return {:.2} ± {:.2}",
        t.updates, eval.violation_rate, eval.mean_return, eval.return_se
    );
    // The same trajectories as imported data (env `user`, as `rci dataset import` writes a
    // DSRL file): trained on the learner and evaluated on the user's highway-env server.
    let (batch, mut meta) = rci_data::read_dataset(Path::new(&done.output_path)).unwrap();
    meta.env = "user".into();
    meta.env_config = serde_json::json!({ "obs_dim": batch.obs_dim, "act_dim": batch.act_dim });
    let user = dir.path().join("imported.parquet");
    rci_data::write_dataset(&user, &batch, &meta).unwrap();
    let imported = l
        .train(v1::TrainRequest {
            dataset_path: user.display().to_string(),
            spec: Some(v1::TrainSpec {
                eval_env: Some(remote(&server.addr, "highway-v0", HIGHWAY_V0)),
                ..train_spec(4)
            }),
        })
        .await
        .expect("user data trains and is evaluated on the named server")
        .into_inner();
    let e = imported.eval.expect("an evaluation on highway-env");
    assert_eq!(e.episodes, 4);
    assert!(
        e.mean_return.is_finite() && (0.0..=20.0).contains(&e.mean_return),
        "{e:?}"
    );
    act.stop().await;
    drop((red, coord));
}
