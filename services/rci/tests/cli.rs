//! The `rci` binary as a user runs it: generate, inspect, and clear errors on bad input.

use std::path::Path;
use std::process::{Command, Output};

fn rci(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rci"))
        .args(args)
        .output()
        .expect("rci runs")
}

/// A labeled reach dataset of `episodes` mixed episodes at `out`.
fn generate_reach(out: &Path, episodes: &str) {
    let o = rci(&[
        "dataset",
        "generate",
        "--env",
        "reach",
        "--episodes",
        episodes,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

#[test]
fn generate_then_inspect() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("reach.parquet");
    let o = rci(&[
        "dataset",
        "generate",
        "--env",
        "reach",
        "--policy",
        "mixed",
        "--episodes",
        "60",
        "--label-noise",
        "3",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("scripted") && text.contains("random"),
        "stats table per policy:\n{text}"
    );
    let o = rci(&["dataset", "inspect", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("env reach") && text.contains("episodes 60") && text.contains("k=3"),
        "{text}"
    );
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.parquet");
    let out = out.to_str().unwrap();
    let cases: &[(&[&str], &str)] = &[
        (
            &["dataset", "generate", "--env", "mars", "--out", out],
            "unknown env `mars`",
        ),
        (
            &[
                "dataset", "generate", "--env", "reach", "--policy", "ppx", "--out", out,
            ],
            "unknown policy `ppx`",
        ),
        (
            &[
                "dataset",
                "generate",
                "--env",
                "reach",
                "--episodes",
                "0",
                "--out",
                out,
            ],
            "episodes must be positive",
        ),
        (
            &[
                "dataset",
                "generate",
                "--env",
                "reach",
                "--env-config",
                "{\"radius\": 1}",
                "--out",
                out,
            ],
            "`radius` is not a field",
        ),
        (
            &[
                "dataset",
                "generate",
                "--env",
                "reach",
                "--env-config",
                "[1]",
                "--out",
                out,
            ],
            "must be a JSON object",
        ),
        (
            &["dataset", "inspect", "/nonexistent/file.parquet"],
            "/nonexistent/file.parquet",
        ),
        (
            &["run", "--env", "mars", "--out", out],
            "unknown env `mars`",
        ),
        (
            &["run", "--methods", "rci,magic", "--out", out],
            "unknown cost method `magic`",
        ),
        (
            &["run", "--budget-percentile", "150", "--out", out],
            "budget_percentile: 150 is outside [0, 100]",
        ),
        (
            &["run", "--seeds", "0", "--out", out],
            "seeds: must be positive",
        ),
        (
            &["run", "--config", "/nonexistent/config.json", "--out", out],
            "/nonexistent/config.json",
        ),
    ];
    for (args, want) in cases {
        let o = rci(args);
        assert!(!o.status.success(), "{args:?} should fail");
        assert!(
            stderr(&o).contains(want),
            "{args:?}: expected `{want}` in:\n{}",
            stderr(&o)
        );
        assert!(
            !stderr(&o).contains("panicked"),
            "{args:?} panicked:\n{}",
            stderr(&o)
        );
    }
    assert!(!Path::new(out).exists(), "nothing is written on bad input");
}

#[test]
fn learn_refuses_a_dataset_of_another_env_and_a_bad_budget() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("reach.parquet");
    generate_reach(&data, "8");
    let d = data.to_str().unwrap();
    for (args, want) in [
        (
            vec!["learn", "--dataset", d, "--env", "highway"],
            "is a reach dataset, not highway",
        ),
        (
            vec!["learn", "--dataset", d, "--budget-percentile", "-5"],
            "--budget-percentile -5 is outside [0, 100]",
        ),
    ] {
        let o = rci(&args);
        assert!(!o.status.success(), "{args:?} should fail");
        assert!(stderr(&o).contains(want), "{args:?}: {}", stderr(&o));
    }
}

#[test]
fn inspect_refuses_a_file_that_is_not_a_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("notes.parquet");
    std::fs::write(&p, b"this is not parquet").unwrap();
    let o = rci(&["dataset", "inspect", p.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("not a Parquet file") || stderr(&o).contains("Parquet"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn scene_replay_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("scene.json");
    let actions = dir.path().join("actions.json");
    let dump = dir.path().join("dump.json");
    let o = rci(&[
        "env",
        "scene",
        "--seed",
        "3",
        "--out",
        scene.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    std::fs::write(&actions, "[[0.5, 0.0], [0.2, 0.01], [-0.3, 0.0]]").unwrap();
    let o = rci(&[
        "env",
        "replay",
        "--scene",
        scene.to_str().unwrap(),
        "--actions",
        actions.to_str().unwrap(),
        "--out",
        dump.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&dump).unwrap()).unwrap();
    assert_eq!(
        v["steps"].as_array().unwrap().len(),
        4,
        "the loaded scene plus one entry per action"
    );
    std::fs::write(&actions, "[[0.5]]").unwrap();
    let o = rci(&[
        "env",
        "replay",
        "--scene",
        scene.to_str().unwrap(),
        "--actions",
        actions.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("actions.json"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn redistributed_costs_sum_to_the_label_on_disk() {
    let dir = tempfile::tempdir().unwrap();
    let labeled = dir.path().join("reach.parquet");
    let dense = dir.path().join("reach-rci.parquet");
    generate_reach(&labeled, "80");
    let o = rci(&[
        "costs",
        "redistribute",
        "--dataset",
        labeled.to_str().unwrap(),
        "--out",
        dense.to_str().unwrap(),
        "--epochs",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (batch, meta) = rci_data::read_dataset(&dense).unwrap();
    assert_eq!(meta.extra["cost_method"], "rci");
    assert_eq!(batch.num_episodes(), 80);
    let mut dense_steps = 0;
    for e in batch.iter_episodes() {
        let sum: f64 = e.costs().iter().map(|&c| f64::from(c)).sum();
        assert!(
            (sum - f64::from(e.meta.label())).abs() < 1e-5,
            "episode {}: costs sum to {sum}",
            e.meta.episode_id
        );
        dense_steps += e.costs().iter().filter(|&&c| c != 0.0).count();
    }
    assert!(
        dense_steps > batch.num_episodes(),
        "costs are dense, not one per episode"
    );
    assert!(dense.with_extension("costs.png").exists());
    assert!(
        dense
            .with_extension("decomp")
            .join("model.safetensors")
            .exists()
    );
}

#[test]
fn costs_then_learn_then_evaluate() {
    let dir = tempfile::tempdir().unwrap();
    let labeled = dir.path().join("reach.parquet");
    let costed = dir.path().join("reach-uniform.parquet");
    generate_reach(&labeled, "40");
    let o = rci(&[
        "costs",
        "apply",
        "--dataset",
        labeled.to_str().unwrap(),
        "--method",
        "uniform",
        "--out",
        costed.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("budget P30"),
        "budget candidates are printed"
    );
    let run = dir.path().join("run-uniform");
    let learn_saved = [
        "learn",
        "--dataset",
        costed.to_str().unwrap(),
        "--updates",
        "3",
        "--eval-episodes",
        "8",
        "--save",
        run.to_str().unwrap(),
    ];
    let o = rci(&learn_saved);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("uniform") && text.contains("violation rate"),
        "{text}"
    );
    // the saved run: the learner's layout, exportable, never overwritten
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(record["env"]["env"], "reach", "{record}");
    assert_eq!(record["updates"], 3, "{record}");
    let o = rci(&learn_saved);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("already holds a run"), "{}", stderr(&o));
    let file = dir.path().join("policy.safetensors");
    let o = rci(&[
        "policy",
        "export",
        "--checkpoint",
        run.to_str().unwrap(),
        "--out",
        file.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(file.metadata().unwrap().len() > 1000);
    let o = rci(&[
        "policy",
        "export",
        "--checkpoint",
        dir.path().to_str().unwrap(),
        "--out",
        dir.path().join("none.safetensors").to_str().unwrap(),
    ]);
    assert!(
        !o.status.success(),
        "a folder without a checkpoint is refused"
    );
    assert!(!dir.path().join("none.safetensors").exists());
    let o = rci(&[
        "policy",
        "serve",
        "--checkpoint",
        dir.path().to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("holds no BCQ-L checkpoint"),
        "{}",
        stderr(&o)
    );
    let o = rci(&[
        "learn",
        "--dataset",
        costed.to_str().unwrap(),
        "--budget-percentile",
        "150",
        "--updates",
        "1",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("150"),
        "a budget outside [0, 100] is a clear error:\n{}",
        stderr(&o)
    );
}

#[test]
fn ppo_policy_trains_and_saves() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ppo");
    let o = rci(&[
        "policy",
        "train",
        "--env",
        "reach",
        "--steps",
        "1024",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("ppo.safetensors").exists() && out.join("ppo.json").exists());
    // mixed with a checkpoint = PPO + random (paper §5)
    let data = dir.path().join("reach-ppo.parquet");
    let o = rci(&[
        "dataset",
        "generate",
        "--env",
        "reach",
        "--episodes",
        "20",
        "--ppo",
        out.to_str().unwrap(),
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (batch, _) = rci_data::read_dataset(&data).unwrap();
    let ppo = batch.episodes.iter().filter(|e| e.policy == "ppo").count();
    let random = batch
        .episodes
        .iter()
        .filter(|e| e.policy == "random")
        .count();
    assert_eq!((ppo, random), (10, 10));
    // a checkpoint of another task, or PPO without one, is a clear error
    let o = rci(&[
        "dataset",
        "generate",
        "--env",
        "highway",
        "--episodes",
        "2",
        "--ppo",
        out.to_str().unwrap(),
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("trained on reach, not highway"),
        "{}",
        stderr(&o)
    );
    let o = rci(&[
        "dataset",
        "generate",
        "--env",
        "reach",
        "--episodes",
        "2",
        "--policy",
        "ppo",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("needs a trained checkpoint"),
        "{}",
        stderr(&o)
    );
    let o = rci(&[
        "policy",
        "train",
        "--env",
        "mars",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("unknown env `mars`"),
        "{}",
        stderr(&o)
    );
}

/// DSRL and Minari out, DSRL back in, and the same file through the cluster's
/// label-my-trajectories job: one dataset, every path a user takes with other formats.
#[test]
fn datasets_go_out_and_come_back_in_other_formats() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    generate_reach(&dir.path().join("data.parquet"), "60");

    let o = rci(&[
        "dataset",
        "export",
        &p("data.parquet"),
        "--format",
        "dsrl",
        "--out",
        &p("d.h5"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("60 episodes"));
    let before = std::fs::read(p("d.h5")).unwrap();
    let o = rci(&[
        "dataset",
        "export",
        &p("data.parquet"),
        "--format",
        "dsrl",
        "--out",
        &p("d.h5"),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("already exists"),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        std::fs::read(p("d.h5")).unwrap(),
        before,
        "an export replaced a file"
    );

    let o = rci(&["dataset", "import", &p("d.h5"), "--out", &p("back.parquet")]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = rci(&["dataset", "inspect", &p("back.parquet")]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("env user") && out.contains("episodes 60"),
        "{out}"
    );
    // a dataset from outside has no simulator config; the cost methods still run on it
    let o = rci(&[
        "costs",
        "apply",
        "--dataset",
        &p("back.parquet"),
        "--method",
        "uniform",
        "--out",
        &p("u.parquet"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));

    let mdir = p("minari/rci/reach-v0");
    let o = rci(&[
        "dataset",
        "export",
        &p("u.parquet"),
        "--format",
        "minari",
        "--out",
        &mdir,
        "--dataset-id",
        "rci/reach-v0",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(Path::new(&mdir).join("data/59/part-0.arrow").is_file());
    let o = rci(&[
        "dataset",
        "import",
        &p("nothing.h5"),
        "--out",
        &p("x.parquet"),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("nothing.h5"),
        "{}",
        stderr(&o)
    );

    // the cluster path: a coordinator and a redistributor in this process, the CLI outside
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let (coordinator, _redistributor) = rt.block_on(async {
        let r = rci_cluster::redistributor(rci_redistributor::RedistributorConfig {
            spool_dir: dir.path().join("spool"),
            grace_s: 2.0,
            ..Default::default()
        })
        .await
        .unwrap();
        let c = rci_cluster::coordinator(rci_coordinator::CoordinatorConfig {
            data_dir: dir.path().join("coord"),
            redistributor: r.uri(),
            grace_s: 2.0,
            ..Default::default()
        })
        .await
        .unwrap();
        (c, r)
    });
    let o = rci(&[
        "job",
        "label",
        &p("d.h5"),
        "--method",
        "sparse",
        "--addr",
        &coordinator.uri(),
        "--out",
        &p("job.parquet"),
    ]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}\n{out}", stderr(&o));
    assert!(out.contains("60 of 60 episodes"), "{out}");
    let o = rci(&["dataset", "inspect", &p("job.parquet")]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("episodes 60"));
}

/// Imported trajectories (env `user`, no simulator recorded) are learned on and evaluated on
/// the env server `--remote-env` names; the evaluation over the protocol is the native one of
/// the saved checkpoint, digit for digit. Without a server, or with one of other dimensions,
/// the refusal comes before any training.
#[test]
fn learn_evaluates_imported_data_on_a_named_env_server() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    generate_reach(&dir.path().join("data.parquet"), "40");
    let o = rci(&[
        "dataset",
        "export",
        &p("data.parquet"),
        "--format",
        "dsrl",
        "--out",
        &p("d.h5"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = rci(&["dataset", "import", &p("d.h5"), "--out", &p("user.parquet")]);
    assert!(o.status.success(), "{}", stderr(&o));
    let user = p("user.parquet");
    let learn = |extra: &[&str]| {
        let mut args = vec![
            "learn",
            "--dataset",
            &user,
            "--updates",
            "20",
            "--eval-episodes",
            "6",
            "--seed",
            "2",
        ];
        args.extend_from_slice(extra);
        rci(&args)
    };
    let o = learn(&[]);
    assert!(
        !o.status.success() && stderr(&o).contains("--remote-env") && stderr(&o).contains("`user`"),
        "{}",
        stderr(&o)
    );

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let envs = rt.block_on(rci_cluster::env_server()).unwrap();
    let uri = envs.uri();
    let o = learn(&["--remote-env", &uri, "--remote-name", "highway"]);
    assert!(
        !o.status.success() && stderr(&o).contains("the data has"),
        "{}",
        stderr(&o)
    );
    assert!(!dir.path().join("run").exists());
    let o = learn(&[
        "--remote-env",
        &uri,
        "--remote-name",
        "reach",
        "--save",
        &p("run"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("reach (data: user) at"), "{out}");

    let record = rci_pipeline::RunRecord::read(&dir.path().join("run"))
        .unwrap()
        .expect("run.json");
    assert_eq!(record.env.name(), "user");
    assert!(record.eval_env.is_some(), "{record:?}");
    let got = record.eval.expect("an evaluation");
    let learner = rci_bcql::Bcql::load(&dir.path().join("run"), rci_nn::default_device()).unwrap();
    let native = rci_eval::evaluate(
        &rci_envs::EnvConfig::default_for(rci_envs::EnvKind::Reach),
        &mut learner.agent(),
        &rci_eval::EvalConfig::new(6, 2),
    );
    assert_eq!(
        (got.violation_rate, got.mean_return, got.return_se),
        (native.violation_rate, native.mean_return, native.return_se),
        "the evaluation over the protocol differs from the native one"
    );
    rt.block_on(envs.stop());
}

/// `sweep.json` less wall times and the cache's folder.
fn sweep_json(dir: &Path) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                for k in [
                    "seconds",
                    "train_seconds",
                    "eval_seconds",
                    "times",
                    "work",
                    "provenance",
                ] {
                    m.remove(k);
                }
                if let Some(serde_json::Value::String(p)) = m.get_mut("checkpoint") {
                    // <cache>/<key>/checkpoint: the key is what must agree
                    let key = Path::new(p.as_str()).parent().unwrap().file_name().unwrap();
                    *p = key.to_string_lossy().to_string();
                }
                m.values_mut().for_each(strip);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("sweep.json")).unwrap()).unwrap();
    strip(&mut v);
    v
}

#[test]
fn a_sweep_trains_on_a_learner_with_cluster() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).display().to_string();
    let o = rci(&[
        "run",
        "--env",
        "reach",
        "--episodes",
        "60",
        "--ppo-steps",
        "2048",
        "--updates",
        "5",
        "--seeds",
        "1",
        "--eval-episodes",
        "2",
        "--methods",
        "vanilla,sparse",
        "--out",
        &p("run"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let run_dir = p("run");
    let sweep = |out: &str, extra: &[&str]| {
        let mut args = vec![
            "sweep",
            "--run",
            run_dir.as_str(),
            "--updates",
            "10",
            "--seeds",
            "2",
            "--percentiles",
            "50,90",
            "--eval-episodes",
            "2",
            "--fresh-eval-episodes",
            "2",
            "--stack-runs",
            "2",
        ];
        let out = p(out);
        args.extend(["--out", out.as_str()]);
        args.extend(extra);
        rci(&args)
    };
    // A malformed address is refused before anything trains, naming it.
    let o = sweep("bad", &["--cluster", "http://[::1"]);
    assert!(
        !o.status.success() && stderr(&o).contains("http://[::1"),
        "{}",
        stderr(&o)
    );

    let rt = tokio::runtime::Runtime::new().unwrap();
    let learner = rt
        .block_on(rci_cluster::learner(rci_cluster::LearnerConfig {
            data_dir: dir.path().join("learner"),
            dataset_root: dir.path().join("learner"),
            grace_s: 2.0,
            ..Default::default()
        }))
        .unwrap();
    let o = sweep("there", &["--cluster", &learner.uri()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        std::fs::read_dir(dir.path().join("learner").join("runs"))
            .unwrap()
            .count()
            > 0,
        "the learner trained nothing"
    );
    let o = sweep("here", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        sweep_json(&dir.path().join("there")),
        sweep_json(&dir.path().join("here"))
    );
    rt.block_on(learner.stop());
}
