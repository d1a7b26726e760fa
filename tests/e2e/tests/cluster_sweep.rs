//! `rci sweep --cluster`: a sweep whose stacks train on learner services gives the sweep it
//! gives trained here (the same `sweep.json` but for wall times), writes the same cache, and
//! goes on when a learner is gone.

use std::path::Path;

use rci_costs::CostMethod;
use rci_envs::{EnvConfig, EnvKind};
use rci_learner_pool::LearnerPool;
use rci_pipeline::{PipelineConfig, Quiet, StoredDataset, SweepConfig, SweepResult};

const STEPS: usize = 30;

/// A small Reach run: a short horizon, small nets, a few updates.
fn small_reach() -> PipelineConfig {
    let mut c = PipelineConfig::default_for(EnvKind::Reach);
    let EnvConfig::Reach(r) = &mut c.env else {
        unreachable!()
    };
    r.max_steps = STEPS;
    c.bcql.episode_len = STEPS;
    c.ppo.total_timesteps = 2_048;
    c.ppo.policy_hidden = vec![32, 32];
    c.ppo.value_hidden = vec![32, 32];
    c.episodes = 80;
    c.methods = vec![CostMethod::Vanilla, CostMethod::Sparse, CostMethod::Uniform];
    c.bcql.updates = 40;
    c.bcql.vae_hidden = 32;
    c.bcql.critic_hidden = vec![32, 32];
    c.bcql.actor_hidden = vec![32, 32];
    c.bcql.batch_size = 32;
    c.bcql.log_every = 10;
    c.seeds = 1;
    c.eval_episodes = 4;
    c.curve_every = 0;
    c.parallel_runs = 1;
    c
}

/// The sweep as `sweep.json` holds it, less what differs between two machines doing the same
/// work: wall times, and the cache folder (each run's checkpoint is kept relative to it, so
/// equal paths mean equal cache keys).
fn comparable(r: &SweepResult, cache: &Path) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value, cache: &Path) {
        match v {
            serde_json::Value::Object(m) => {
                for k in ["seconds", "train_seconds", "eval_seconds", "times", "work"] {
                    m.remove(k);
                }
                if let Some(serde_json::Value::String(p)) = m.get_mut("checkpoint") {
                    *p = Path::new(p.as_str())
                        .strip_prefix(cache)
                        .expect("every checkpoint is in the cache")
                        .display()
                        .to_string();
                }
                m.values_mut().for_each(|x| strip(x, cache));
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(|x| strip(x, cache)),
            _ => {}
        }
    }
    let mut v = serde_json::to_value(r).unwrap();
    strip(&mut v, cache);
    v
}

/// Two learners on this process's loopback, each with its own data dir and no dataset root
/// of the sweep's (the pool sends the datasets).
fn two_learners(rt: &tokio::runtime::Runtime, dir: &Path) -> Vec<rci_cluster::Server> {
    let empty = dir.join("no-datasets");
    std::fs::create_dir_all(&empty).unwrap();
    rt.block_on(async {
        vec![
            rci_e2e::learner(dir.join("learner-1"), empty.clone()).await,
            rci_e2e::learner(dir.join("learner-2"), empty.clone()).await,
        ]
    })
}

/// `cfg`'s run in `dir/run`, and its cost datasets, one per method.
fn cost_datasets(cfg: &PipelineConfig, dir: &Path) -> Vec<StoredDataset> {
    let run = dir.join("run");
    rci_pipeline::run(cfg, &run, &Quiet).unwrap();
    cfg.methods
        .iter()
        .map(|m| StoredDataset::read(&run.join(format!("costs-{m}.parquet"))).unwrap())
        .collect()
}

fn stop(rt: &tokio::runtime::Runtime, learners: Vec<rci_cluster::Server>) {
    rt.block_on(async {
        for l in learners {
            l.stop().await;
        }
    });
}

#[test]
fn a_sweep_on_two_learners_is_the_sweep_trained_here_and_shares_its_cache() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_reach();
    let datasets = cost_datasets(&cfg, dir.path());
    // Vanilla once and Sparse, Uniform at two budgets, two seeds: 10 runs in two stacks of 5
    // that mix datasets (one stack per learner, so the stacks are the ones trained here).
    let sc = SweepConfig {
        seeds: 2,
        eval_episodes: 4,
        fresh_eval_episodes: 3,
        stack_runs: 5,
        ..SweepConfig::for_run(&cfg, vec![50.0, 95.0], 3, 0.1)
    };
    let here_cache = dir.path().join("here");
    let here = rci_pipeline::sweep(&sc, &datasets, &here_cache, &Quiet).unwrap();
    assert_eq!(
        here.distinct_runs,
        2 * sc.stack_runs,
        "the test needs two full stacks"
    );

    let rt = tokio::runtime::Runtime::new().unwrap();
    let learners = two_learners(&rt, dir.path());
    let addrs: Vec<String> = learners.iter().map(|s| s.uri()).collect();
    let pool = LearnerPool::new(&addrs, &rci_service::Security::default()).unwrap();
    let there_cache = dir.path().join("there");
    let there = rci_pipeline::sweep_on(&sc, &datasets, &there_cache, &Quiet, Some(&pool)).unwrap();
    assert_eq!(there.cached_runs, 0);
    assert_eq!(
        comparable(&there, &there_cache),
        comparable(&here, &here_cache),
        "the sweep on two learners differs from the one trained here"
    );
    // Both learners trained (a stack each at once), each run in its own folder there.
    for l in ["learner-1", "learner-2"] {
        let runs = std::fs::read_dir(dir.path().join(l).join("runs"))
            .unwrap()
            .count();
        assert!(runs > 0, "{l} trained nothing");
    }

    // Mixed: half the budgets trained here, then the whole sweep on (fresh) learners into the
    // same cache trains only the other half, as the same two steps here do. (Fresh learners:
    // a learner answers a run it trained before from its own record, and that run was
    // stacked with other runs, so it would equal this one only to float rounding.)
    stop(&rt, learners);
    let learners = two_learners(&rt, &dir.path().join("fresh"));
    let addrs: Vec<String> = learners.iter().map(|s| s.uri()).collect();
    let pool = LearnerPool::new(&addrs, &rci_service::Security::default()).unwrap();
    // (Stacks of 2, so the half left makes as many stacks as learners and is not split
    // further: see the next part.)
    let whole = SweepConfig {
        stack_runs: 2,
        ..sc.clone()
    };
    let half = SweepConfig {
        percentiles: vec![50.0],
        ..whole.clone()
    };
    let steps_here = dir.path().join("steps-here");
    rci_pipeline::sweep(&half, &datasets, &steps_here, &Quiet).unwrap();
    let whole_here = rci_pipeline::sweep(&whole, &datasets, &steps_here, &Quiet).unwrap();
    let mixed = dir.path().join("mixed");
    let first = rci_pipeline::sweep(&half, &datasets, &mixed, &Quiet).unwrap();
    let rest = rci_pipeline::sweep_on(&whole, &datasets, &mixed, &Quiet, Some(&pool)).unwrap();
    assert!(first.distinct_runs > 0 && rest.distinct_runs > first.distinct_runs);
    assert_eq!(
        rest.cached_runs, first.distinct_runs,
        "the half trained here was not trained again"
    );
    assert_eq!(
        comparable(&rest, &mixed),
        comparable(&whole_here, &steps_here)
    );
    // Stacks too few for the learners are split evenly: one stack of every run here is two
    // stacks on two learners, the same runs to float rounding (the stacked test's 1e-4).
    let wide = SweepConfig {
        stack_runs: 64,
        ..sc.clone()
    };
    let one_stack =
        rci_pipeline::sweep(&wide, &datasets, &dir.path().join("one-stack"), &Quiet).unwrap();
    let split_learners = two_learners(&rt, &dir.path().join("split"));
    let addrs: Vec<String> = split_learners.iter().map(|s| s.uri()).collect();
    let split_pool = LearnerPool::new(&addrs, &rci_service::Security::default()).unwrap();
    let split = rci_pipeline::sweep_on(
        &wide,
        &datasets,
        &dir.path().join("split-cache"),
        &Quiet,
        Some(&split_pool),
    )
    .unwrap();
    let n = one_stack.distinct_runs;
    for (pa, pb) in one_stack.points.iter().zip(&split.points) {
        assert_eq!((pa.method, pa.percentile), (pb.method, pb.percentile));
        for (a, b) in pa.runs.iter().zip(&pb.runs) {
            assert_eq!(a.stacked_with, n);
            assert!(b.stacked_with == n / 2 || b.stacked_with == n.div_ceil(2));
            assert_eq!((a.seed, a.d, a.q_thres), (b.seed, b.d, b.q_thres));
            let tol = 1e-4 * a.final_lambda.abs().max(1e-6);
            assert!(
                (a.final_lambda - b.final_lambda).abs() <= tol,
                "{} s{}: lambda {} in one stack, {} split",
                a.method,
                a.seed,
                a.final_lambda,
                b.final_lambda
            );
        }
    }
    stop(&rt, split_learners);

    // And a rerun anywhere trains nothing.
    let again = rci_pipeline::sweep(&sc, &datasets, &there_cache, &Quiet).unwrap();
    assert_eq!(again.cached_runs, again.distinct_runs);
    stop(&rt, learners);
}

#[test]
fn a_sweep_goes_on_when_a_learner_is_gone() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = PipelineConfig {
        methods: vec![CostMethod::Vanilla, CostMethod::Sparse],
        ..small_reach()
    };
    let datasets = cost_datasets(&cfg, dir.path());
    let sc = SweepConfig {
        seeds: 2,
        eval_episodes: 4,
        fresh_eval_episodes: 3,
        stack_runs: 2,
        ..SweepConfig::for_run(&cfg, vec![95.0], 3, 0.1)
    };
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut learners = two_learners(&rt, dir.path());
    // The first learner is killed before the sweep: every stack sent to it fails, and goes to
    // the other one.
    let gone = learners.remove(0);
    let addrs = vec![gone.uri(), learners[0].uri()];
    rt.block_on(gone.kill());
    let pool = LearnerPool::new(&addrs, &rci_service::Security::default()).unwrap();
    let there = rci_pipeline::sweep_on(
        &sc,
        &datasets,
        &dir.path().join("there"),
        &Quiet,
        Some(&pool),
    )
    .unwrap();
    let here = rci_pipeline::sweep(&sc, &datasets, &dir.path().join("here"), &Quiet).unwrap();
    assert_eq!(
        comparable(&there, &dir.path().join("there")),
        comparable(&here, &dir.path().join("here"))
    );

    // A learner that refuses the request (a batch of 0) fails the sweep at once, naming the
    // learner, instead of trying again.
    let bad = SweepConfig {
        bcql: rci_bcql::BcqlConfig {
            batch_size: 0,
            ..sc.bcql.clone()
        },
        ..sc.clone()
    };
    let t = std::time::Instant::now();
    let e = rci_pipeline::sweep_on(
        &bad,
        &datasets,
        &dir.path().join("bad"),
        &Quiet,
        Some(&pool),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains(&learners[0].uri()) && e.contains("batch_size"),
        "{e}"
    );
    assert!(!e.contains("tries failed"), "{e}");
    assert!(t.elapsed().as_secs_f64() < 60.0, "it retried: {e}");
    stop(&rt, learners);
}

#[test]
fn a_learner_keeps_only_datasets_it_can_train_on() {
    use rci_proto::v1::{self, learner_client::LearnerClient};
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let learners = two_learners(&rt, dir.path());
    let datasets = cost_datasets(
        &PipelineConfig {
            methods: vec![CostMethod::Sparse],
            ..small_reach()
        },
        dir.path(),
    );
    let good = std::fs::read(&datasets[0].path).unwrap();
    rt.block_on(async {
        let mut c = LearnerClient::new(rci_e2e::channel(&learners[0]).await);
        let put = |bytes: Vec<u8>| {
            let chunks: Vec<v1::DatasetChunk> = bytes
                .chunks(1 << 20)
                .map(|b| v1::DatasetChunk { data: b.to_vec() })
                .collect();
            tokio_stream::iter(chunks)
        };
        // bytes that are no dataset: refused, naming the field, and nothing kept
        let e = c
            .put_dataset(put(b"not a parquet file".to_vec()))
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");
        assert!(e.message().starts_with("data"), "{}", e.message());
        let kept = dir.path().join("learner-1").join("datasets");
        assert_eq!(std::fs::read_dir(&kept).unwrap().count(), 0);
        // a dataset: kept under the hash of its bytes, once however often it is sent
        let a = c.put_dataset(put(good.clone())).await.unwrap().into_inner();
        let b = c.put_dataset(put(good.clone())).await.unwrap().into_inner();
        assert_eq!(a.dataset_path, b.dataset_path);
        assert_eq!(a.bytes, good.len() as u64);
        assert_eq!(std::fs::read(&a.dataset_path).unwrap(), good);
        assert_eq!(std::fs::read_dir(&kept).unwrap().count(), 1);
        // and a path outside the dataset root and the sent datasets is still refused
        let e = c
            .train(v1::TrainRequest {
                dataset_path: datasets[0].path.display().to_string(),
                spec: Some(v1::TrainSpec {
                    updates: 2,
                    ..Default::default()
                }),
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");
        assert!(
            e.message().contains("outside the dataset root"),
            "{}",
            e.message()
        );
        // the sent one trains
        let r = c
            .train(v1::TrainRequest {
                dataset_path: a.dataset_path.clone(),
                spec: Some(v1::TrainSpec {
                    updates: 2,
                    ..Default::default()
                }),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.updates, 2);
    });
    stop(&rt, learners);
}
