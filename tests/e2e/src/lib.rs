//! The test face of `rci-cluster`: short constructors with test settings (fast polls, short
//! grace periods, one rollout thread per actor) that panic on harness failures, so each test
//! reads as its scenario.

use std::path::PathBuf;
use std::time::Duration;

pub use rci_cluster::Server;
use rci_proto::v1;
use rci_proto::v1::coordinator_client::CoordinatorClient;
use rci_service::BulkPath;
use tonic::transport::Channel;

pub async fn redistributor(spool: PathBuf) -> Server {
    redistributor_with(spool, BulkPath::Grpc, "").await
}

/// A redistributor that also listens on the iceoryx2 channel `<shm_prefix>/0/shards`.
pub async fn redistributor_with(spool: PathBuf, bulk_path: BulkPath, shm_prefix: &str) -> Server {
    rci_cluster::redistributor(rci_redistributor::RedistributorConfig {
        spool_dir: spool,
        grace_s: 5.0,
        bulk_path,
        shm_prefix: shm_prefix.into(),
        ..Default::default()
    })
    .await
    .expect("redistributor")
}

pub async fn coordinator(data_dir: PathBuf, redistributor: &Server, lease_ttl_s: f64) -> Server {
    coordinator_with(data_dir, redistributor, lease_ttl_s, None).await
}

pub async fn coordinator_with(
    data_dir: PathBuf,
    redistributor: &Server,
    lease_ttl_s: f64,
    learner: Option<&Server>,
) -> Server {
    coordinator_from(rci_coordinator::CoordinatorConfig {
        learner: learner.map(Server::uri),
        lease_ttl_s,
        heartbeat_s: (lease_ttl_s / 4.0).min(1.0),
        shard_episodes: 16,
        ..coordinator_config(data_dir, redistributor)
    })
    .await
}

/// The tests' coordinator settings (fast polls, a short grace) around `data_dir`, with the
/// rest at the defaults, for a test that changes one more field.
pub fn coordinator_config(
    data_dir: PathBuf,
    redistributor: &Server,
) -> rci_coordinator::CoordinatorConfig {
    rci_coordinator::CoordinatorConfig {
        data_dir,
        redistributor: redistributor.uri(),
        poll_ms: 50,
        grace_s: 5.0,
        ..Default::default()
    }
}

pub async fn coordinator_from(cfg: rci_coordinator::CoordinatorConfig) -> Server {
    rci_cluster::coordinator(cfg).await.expect("coordinator")
}

pub async fn learner(data_dir: PathBuf, dataset_root: PathBuf) -> Server {
    rci_cluster::learner(rci_learner::LearnerConfig {
        data_dir,
        dataset_root,
        grace_s: 5.0,
        ..Default::default()
    })
    .await
    .expect("learner")
}

pub async fn actor(name: &str, coordinator: &Server, redistributor: &Server) -> Server {
    actor_with(name, coordinator, redistributor, BulkPath::Grpc, "").await
}

/// An actor uploading over `bulk_path` (`shm`: the channel under `shm_prefix`).
pub async fn actor_with(
    name: &str,
    coordinator: &Server,
    redistributor: &Server,
    bulk_path: BulkPath,
    shm_prefix: &str,
) -> Server {
    rci_cluster::actor(rci_actor::ActorConfig {
        coordinator: coordinator.uri(),
        redistributor: redistributor.uri(),
        name: name.into(),
        threads: 1,
        poll_ms: 50,
        grace_s: 5.0,
        bulk_path,
        shm_prefix: shm_prefix.into(),
        ..Default::default()
    })
    .await
    .expect("actor")
}

pub async fn channel(server: &Server) -> Channel {
    rci_cluster::channel(server).await.expect("connect")
}

pub async fn coordinator_client(server: &Server) -> CoordinatorClient<Channel> {
    rci_cluster::coordinator_client(server)
        .await
        .expect("coordinator client")
}

/// Follow WatchJob until the job is terminal (at most `timeout`); the last snapshot.
pub async fn wait_job(
    client: &mut CoordinatorClient<Channel>,
    job_id: &str,
    timeout: Duration,
) -> v1::Job {
    rci_cluster::wait_job(client, job_id, timeout)
        .await
        .unwrap_or_else(|e| panic!("{e}"))
}

/// A small generate spec: reach (fast), scripted + random.
pub fn reach_spec(episodes: u64, seed: u64, noise: u32) -> v1::GenerateSpec {
    v1::GenerateSpec {
        env: "reach".into(),
        episodes,
        seed,
        label_noise_k: noise,
        ..Default::default()
    }
}

/// Python env servers for the bring-your-own-env tests: `examples/python/env_server.py` from
/// the test venv that scripts/setup.sh makes (`RCI_PYTHON`).
pub mod python {
    use std::io::BufRead;
    use std::path::PathBuf;
    use std::process::{Child, Command, Stdio};

    pub fn root() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
    }

    /// Whether the test venv imports `modules`; otherwise skip, or fail under CI.
    pub fn have_python(modules: &str) -> bool {
        let py = std::env::var("RCI_PYTHON").unwrap_or_else(|_| "python3".into());
        let ok = Command::new(py)
            .args(["-c", &format!("import {modules}")])
            .output()
            .is_ok_and(|o| o.status.success());
        if !ok {
            let why = format!("the test venv cannot import {modules} (run scripts/setup.sh)");
            assert!(std::env::var_os("CI").is_none(), "{why}");
            eprintln!("SKIPPED: {why} (set CI=1 to make this a failure)");
        }
        ok
    }

    /// `examples/python/env_server.py` on a free port; killed on drop.
    #[derive(Debug)]
    pub struct PyServer {
        child: Child,
        pub addr: String,
    }

    impl Drop for PyServer {
        fn drop(&mut self) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }

    pub fn python_env_server(args: &[&str]) -> PyServer {
        let py = std::env::var("RCI_PYTHON").unwrap_or_else(|_| "python3".into());
        let mut child = Command::new(py)
            .arg(root().join("examples/python/env_server.py"))
            .args(["--listen", "127.0.0.1:0"])
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("starting env_server.py");
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let addr = line
            .split_whitespace()
            .nth(3)
            .unwrap_or_else(|| panic!("env_server.py did not say where it listens: {line:?}"))
            .to_string();
        PyServer { child, addr }
    }

    /// highway-v0 with continuous actions and the Kinematics observation rci's simulator
    /// reproduces (5 vehicles x 7 features). Lighter traffic and a coarser simulation than the
    /// default, whose 50 vehicles at 15 Hz take 0.39 s a step in highway-env here (0.06 s so).
    pub const HIGHWAY_V0: &str = r#"{"config": {"action": {"type": "ContinuousAction"},
      "observation": {"type": "Kinematics", "vehicles_count": 5,
        "features": ["presence", "x", "y", "vx", "vy", "cos_h", "sin_h"],
        "normalize": true, "absolute": false, "order": "sorted", "see_behind": false, "clip": true},
      "vehicles_count": 15, "simulation_frequency": 5, "duration": 20}}"#;
}

/// The label-memory scenario (tests/e2e/tests/label_memory*.rs, one test binary per width so
/// that each peak RSS is its own): a label request of about `target` bytes of trajectories
/// of one shape through a coordinator and a redistributor in this process.
pub mod label_memory {
    use rci_proto::v1::{self, label_response};

    use crate::{coordinator_client, coordinator_config, coordinator_from, redistributor};

    pub const ACT: usize = 4;

    pub fn status_kb(key: &str) -> u64 {
        let s = std::fs::read_to_string("/proc/self/status").unwrap();
        let line = s.lines().find(|l| l.starts_with(key)).unwrap();
        line.split_whitespace().nth(1).unwrap().parse().unwrap()
    }

    /// The shape of one scenario's trajectories.
    #[derive(Debug, Clone, Copy)]
    pub struct Shape {
        pub obs: usize,
        pub len: usize,
    }

    /// Trajectory `k`, made when the request stream asks for it (the client holds one at a time).
    fn trajectory(s: Shape, k: usize) -> v1::UserTrajectory {
        let x = |i: usize| ((i * 31 + k * 7) % 1000) as f32 * 1e-3;
        v1::UserTrajectory {
            observations: (0..s.len * s.obs).map(x).collect(),
            next_observations: Vec::new(),
            actions: (0..s.len * ACT).map(|i| x(i) - 0.5).collect(),
            rewards: (0..s.len).map(|t| 1.0 - t as f32 * 1e-3).collect(),
            first_unsafe: k.is_multiple_of(3).then_some((k % s.len) as u32),
            terminated: false,
        }
    }

    fn request(
        s: Shape,
        n: usize,
    ) -> impl tokio_stream::Stream<Item = v1::LabelRequest> + Send + 'static {
        use v1::label_request::Msg;
        let header = v1::LabelHeader {
            obs_dim: s.obs as u32,
            act_dim: ACT as u32,
            cost_method: "uniform".into(),
            seed: 1,
            ..Default::default()
        };
        let msgs = std::iter::once(Msg::Header(header))
            .chain((0..n).map(move |k| Msg::Trajectory(trajectory(s, k))))
            .chain(std::iter::once(Msg::End(rci_proto::stream_end::end(n))))
            .map(|m| v1::LabelRequest { msg: Some(m) });
        tokio_stream::iter(msgs)
    }

    /// Label `n` trajectories; (episodes and steps streamed back, the dataset's path). Each
    /// chunk is checked (return-equivalent costs) and dropped.
    async fn label(
        c: &mut v1::coordinator_client::CoordinatorClient<tonic::transport::Channel>,
        s: Shape,
        n: usize,
    ) -> (u64, u64, String) {
        let mut stream = c
            .label_trajectories(request(s, n))
            .await
            .unwrap()
            .into_inner();
        let (mut episodes, mut steps, mut path) = (0u64, 0u64, String::new());
        while let Some(m) = stream.message().await.unwrap() {
            match m.msg {
                Some(label_response::Msg::Chunk(ch)) => {
                    let b = rci_proto::chunk::chunks_to_batch([ch]).unwrap();
                    for ep in b.iter_episodes() {
                        assert_eq!(ep.meta.episode_id, episodes);
                        let sum: f64 = ep.costs().iter().map(|&x| f64::from(x)).sum();
                        assert!((sum - f64::from(ep.meta.label())).abs() < 1e-4);
                        episodes += 1;
                    }
                    steps += b.len() as u64;
                }
                Some(label_response::Msg::Summary(s)) => path = s.output_path,
                None => panic!("empty response"),
            }
        }
        (episodes, steps, path)
    }

    /// Label about `target` bytes of trajectories of `shape` with windows of `window` bytes and
    /// return the peak RSS growth over the baseline, after checking what was written.
    pub async fn scenario(shape: Shape, window: u64, target: usize) -> (u64, usize) {
        let dir = tempfile::tempdir().unwrap();
        let red = redistributor(dir.path().join("spool")).await;
        let coord = coordinator_from(rci_coordinator::CoordinatorConfig {
            label_window_bytes: window,
            ..coordinator_config(dir.path().join("coord"), &red)
        })
        .await;
        let mut c = coordinator_client(&coord).await;
        // a small request first: thread pools, connections and allocator arenas are then in the
        // baseline, not counted against the large one
        label(&mut c, shape, 8).await;

        let per: usize = {
            use prost::Message;
            (0..3)
                .map(|k| trajectory(shape, k).encoded_len())
                .sum::<usize>()
                / 3
        };
        let n = target.div_ceil(per);
        let sent = per * n;
        std::fs::write("/proc/self/clear_refs", "5").unwrap();
        let base = status_kb("VmRSS:") * 1024;
        let (episodes, steps, path) = label(&mut c, shape, n).await;
        let peak = status_kb("VmHWM:") * 1024;
        let grew = peak.saturating_sub(base);
        let batch_bytes = steps * rci_core::row_bytes(shape.obs, ACT) as u64;
        eprintln!(
            "label request at obs_dim {}: {n} trajectories of {} steps, {:.0} MiB sent, {:.0} MiB \
             as a batch; window {:.0} MiB; peak RSS grew by {:.0} MiB (base {:.0} MiB)",
            shape.obs,
            shape.len,
            sent as f64 / 1048576.0,
            batch_bytes as f64 / 1048576.0,
            window as f64 / 1048576.0,
            grew as f64 / 1048576.0,
            base as f64 / 1048576.0
        );
        assert_eq!(episodes, n as u64);
        let (meta, stats) = rci_data::read_meta(std::path::Path::new(&path)).unwrap();
        assert_eq!(meta.episodes, n as u64);
        assert_eq!(stats.unwrap().all.steps as u64, steps);
        coord.stop().await;
        red.stop().await;
        (grew, sent)
    }

    /// The bound a request's peak RSS growth must stay under: 32 windows, each at most the
    /// window plus the one trajectory that overshoots it (as a batch).
    pub fn bound(shape: Shape, window: u64) -> u64 {
        32 * (window + (shape.len * rci_core::row_bytes(shape.obs, ACT)) as u64)
    }

    /// Run the scenario and assert the bound (and that the request dwarfs it).
    pub async fn assert_bounded(shape: Shape, window: u64, target: usize) {
        if std::fs::write("/proc/self/clear_refs", "5").is_err() {
            eprintln!("SKIPPED: this kernel cannot reset the peak RSS (/proc/self/clear_refs)");
            return;
        }
        let bound = bound(shape, window);
        let (grew, sent) = scenario(shape, window, target).await;
        assert!(
            sent as u64 > bound + bound / 2,
            "the request must dwarf the bound: {sent} sent, bound {bound}"
        );
        assert!(
            grew < bound,
            "obs_dim {}: peak RSS grew by {grew} bytes, more than {bound} (32 windows of {window} \
             plus a trajectory)",
            shape.obs
        );
    }
}
