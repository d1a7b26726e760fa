//! The docker-compose cluster (deploy/docker-compose.yml) end to end: a job submitted over
//! gRPC to the containerized coordinator finishes with every episode exactly once and the
//! embedded path's exact dataset, even though one actor container is killed mid-job.
//!
//! Needs a running Docker engine and the `rci:local` image (`make test` builds it with
//! deploy/build-image.sh when Docker runs). Without an engine the test says so and passes.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use rci_e2e::{reach_spec, wait_job};
use rci_proto::v1::coordinator_client::CoordinatorClient;
use rci_proto::v1::{self, JobState};
use tonic::transport::Channel;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn docker_runs() -> bool {
    Command::new("docker")
        .args(["info", "--format", "{{.ServerVersion}}"])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// `docker-compose -p project -f deploy/docker-compose.yml args...` with the port set.
fn compose(project: &str, port: u16, args: &[&str]) -> std::process::Output {
    Command::new("docker-compose")
        .current_dir(repo().join("deploy"))
        .env("RCI_PORT", port.to_string())
        .args(["-p", project, "-f", "docker-compose.yml"])
        .args(args)
        .output()
        .expect("docker-compose runs")
}

/// Tears the project down when the test ends, passed or not.
struct Project {
    name: String,
    port: u16,
}

impl Drop for Project {
    fn drop(&mut self) {
        let _ = compose(&self.name, self.port, &["down", "-v", "--timeout", "5"]);
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

async fn connect(port: u16, deadline: Instant) -> CoordinatorClient<Channel> {
    let uri = format!("http://127.0.0.1:{port}");
    loop {
        if let Ok(ch) = Channel::from_shared(uri.clone()).unwrap().connect().await {
            let mut h = tonic_health::pb::health_client::HealthClient::new(ch.clone());
            if h.check(tonic_health::pb::HealthCheckRequest::default())
                .await
                .is_ok()
            {
                return CoordinatorClient::new(ch);
            }
        }
        assert!(
            Instant::now() < deadline,
            "coordinator never became healthy"
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compose_cluster_finishes_a_job_despite_a_killed_actor() {
    if !docker_runs() {
        eprintln!("SKIPPED: no Docker engine answers `docker info`; the compose test needs one");
        return;
    }
    let image = std::env::var("RCI_IMAGE").unwrap_or_else(|_| "rci:local".into());
    let inspect = Command::new("docker")
        .args(["image", "inspect", &image])
        .output()
        .unwrap();
    assert!(
        inspect.status.success(),
        "image {image} is missing: build it with `bash deploy/build-image.sh` (make test does)"
    );
    let project = Project {
        name: format!("rcie2e{}", std::process::id()),
        port: free_port(),
    };
    let up = compose(&project.name, project.port, &["up", "-d"]);
    assert!(
        up.status.success(),
        "compose up: {}",
        String::from_utf8_lossy(&up.stderr)
    );
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut c = connect(project.port, deadline).await;

    // Enough shards that the job is still running when the actor dies.
    let spec = reach_spec(4096, 21, 2);
    let job = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(spec.clone()),
            cost_method: "sparse".into(),
            shard_episodes: 64,
            ..Default::default()
        })
        .await
        .expect("submit")
        .into_inner();
    // Wait until some but not all shards are done, then kill actor-1 without warning.
    loop {
        let j = c
            .get_job(v1::GetJobRequest {
                job_id: job.job_id.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        if j.shards_done > 0 {
            assert!(
                j.shards_done < j.shards_total,
                "the job finished before an actor could be killed: {j:?}"
            );
            break;
        }
        assert!(Instant::now() < deadline, "no shard finished: {j:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let container = format!("{}_actor-1_1", project.name);
    let kill = Command::new("docker")
        .args(["kill", &container])
        .output()
        .unwrap();
    assert!(
        kill.status.success(),
        "docker kill {container}: {}",
        String::from_utf8_lossy(&kill.stderr)
    );

    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(300)).await;
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
    assert_eq!(done.episodes_done, 4096);

    // The shards went through shared memory across containers, and the logs say so.
    let logs = |service: &str| {
        let out = Command::new("docker")
            .args(["logs", &format!("{}_{service}_1", project.name)])
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let actor = logs("actor-2");
    assert!(
        actor
            .lines()
            .any(|l| l.contains("shard uploaded") && l.contains(r#""bulk_path":"shm""#)),
        "actor-2 uploaded no shard over shared memory:\n{}",
        actor.lines().rev().take(20).collect::<Vec<_>>().join("\n")
    );
    let red = logs("redistributor");
    assert!(
        red.lines()
            .any(|l| l.contains("shard stored") && l.contains(r#""bulk_path":"shm""#)),
        "the redistributor stored no shard from shared memory"
    );

    // The dataset, copied out of the coordinator's volume: every episode exactly once, and
    // exactly what the embedded path makes of the same spec.
    let dir = tempfile::tempdir().unwrap();
    let local = dir.path().join("dataset.parquet");
    let cp = Command::new("docker")
        .args([
            "cp",
            &format!("{}_coordinator_1:{}", project.name, done.output_path),
            local.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        cp.status.success(),
        "docker cp: {}",
        String::from_utf8_lossy(&cp.stderr)
    );
    let (got, _) = rci_data::read_dataset(&local).unwrap();
    let ids: Vec<u64> = got.episodes.iter().map(|e| e.episode_id).collect();
    assert_eq!(
        ids,
        (0..4096).collect::<Vec<_>>(),
        "every episode exactly once"
    );
    let cfg = rci_service::spec::generate_config(&spec, "generate").unwrap();
    let want = rci_rollout::generate(&cfg, &|_| {}).unwrap();
    assert!(
        got == want,
        "the cluster's dataset differs from the embedded one"
    );

    // The killed actor comes back and is the only one left: its next job crosses shared
    // memory again, after its dead iceoryx2 node was cleaned up and the channel reopened.
    let docker = |args: &[&str]| {
        let out = Command::new("docker").args(args).output().unwrap();
        assert!(
            out.status.success(),
            "docker {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let actor2 = format!("{}_actor-2_1", project.name);
    docker(&["stop", "--time", "5", &actor2]);
    let before = logs("actor-1").lines().count();
    docker(&["start", &container]);
    let spec = reach_spec(256, 5, 0);
    let job = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(spec),
            cost_method: "uniform".into(),
            shard_episodes: 64,
            ..Default::default()
        })
        .await
        .expect("submit")
        .into_inner();
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(120)).await;
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
    let restarted = logs("actor-1");
    let fresh: Vec<&str> = restarted.lines().skip(before).collect();
    assert!(
        fresh
            .iter()
            .any(|l| l.contains("shard uploaded") && l.contains(r#""bulk_path":"shm""#)),
        "the restarted actor-1 uploaded nothing over shared memory:\n{}",
        fresh
            .iter()
            .rev()
            .take(20)
            .copied()
            .collect::<Vec<_>>()
            .join("\n")
    );
}
