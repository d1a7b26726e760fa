//! The docker-compose cluster (deploy/docker-compose.yml) end to end: a job submitted over
//! gRPC to the containerized coordinator finishes with every episode exactly once and the
//! embedded path's exact dataset, even though one actor container is killed mid-job; and a
//! job during which every service's process is SIGKILLed in turn (a crash, healed by the
//! restart policy alone) still succeeds, trained and exact.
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

/// The services whose /metrics compose publishes on 127.0.0.1, with the variable that
/// names each host port (deploy/docker-compose.yml).
const METRICS: [(&str, &str); 5] = [
    ("coordinator", "RCI_METRICS_PORT_COORDINATOR"),
    ("redistributor", "RCI_METRICS_PORT_REDISTRIBUTOR"),
    ("learner", "RCI_METRICS_PORT_LEARNER"),
    ("actor-1", "RCI_METRICS_PORT_ACTOR_1"),
    ("actor-2", "RCI_METRICS_PORT_ACTOR_2"),
];

/// `docker-compose -p project -f deploy/docker-compose.yml args...` with the published
/// ports set (the coordinator's, the learner's policy service's, every /metrics).
fn compose(p: &Project, args: &[&str]) -> std::process::Output {
    let mut cmd = Command::new("docker-compose");
    cmd.current_dir(repo().join("deploy"))
        .env("RCI_PORT", p.port.to_string())
        .env("RCI_POLICY_PORT", p.policy_port.to_string());
    for ((_, var), port) in METRICS.iter().zip(p.metrics_ports) {
        cmd.env(var, port.to_string());
    }
    cmd.args(["-p", &p.name, "-f", "docker-compose.yml"])
        .args(args)
        .output()
        .expect("docker-compose runs")
}

/// Tears the project down when the test ends, passed or not.
struct Project {
    name: String,
    port: u16,
    policy_port: u16,
    metrics_ports: [u16; 5],
}

impl Drop for Project {
    fn drop(&mut self) {
        let _ = compose(self, &["down", "-v", "--timeout", "5"]);
    }
}

/// A plain HTTP GET of `/metrics` on the host's published port: what a Prometheus on the
/// host scrapes.
fn scrape(port: u16) -> std::io::Result<String> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port))?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")?;
    let mut out = String::new();
    s.read_to_string(&mut out)?;
    Ok(out)
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A compose project `<prefix><pid>` brought up from the `rci:local` image (torn down when
/// dropped); `None`, saying so, where no Docker engine runs.
fn up(prefix: &str) -> Option<Project> {
    if !docker_runs() {
        eprintln!("SKIPPED: no Docker engine answers `docker info`; the compose test needs one");
        return None;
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
        name: format!("{prefix}{}", std::process::id()),
        port: free_port(),
        policy_port: free_port(),
        metrics_ports: std::array::from_fn(|_| free_port()),
    };
    let up = compose(&project, &["up", "-d"]);
    assert!(
        up.status.success(),
        "compose up: {}",
        String::from_utf8_lossy(&up.stderr)
    );
    Some(project)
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
    let Some(project) = up("rcie2e") else {
        return;
    };
    let deadline = Instant::now() + Duration::from_secs(300);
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

    // Every live service's /metrics answers on its published host port (actor-1 was just
    // killed), so a Prometheus on the host scrapes the cluster without container addresses.
    for ((service, _), port) in METRICS.iter().zip(project.metrics_ports) {
        if *service == "actor-1" {
            continue;
        }
        let page = scrape(port).unwrap_or_else(|e| panic!("{service} /metrics on {port}: {e}"));
        assert!(
            page.starts_with("HTTP/1.1 200") && page.contains("\nrci_"),
            "{service} /metrics on {port}: {}",
            &page[..page.len().min(300)]
        );
    }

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
    let cfg = rci_env_rpc::spec::generate_config(&spec, "generate").unwrap();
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
    let done = wait_job(&mut c, &job.job_id, Duration::from_secs(300)).await;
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

/// SIGKILL the service process inside `container` from the host, as a crash would (not
/// `docker kill`, which is a manual stop that the restart policy ignores).
fn crash(container: &str, binary: &str) {
    let top = Command::new("docker")
        .args(["top", container, "-eo", "pid,comm"])
        .output()
        .unwrap();
    assert!(
        top.status.success(),
        "docker top {container}: {}",
        String::from_utf8_lossy(&top.stderr)
    );
    let text = String::from_utf8_lossy(&top.stdout);
    // comm is cut to 15 characters by the kernel
    let name: String = binary.chars().take(15).collect();
    let pid = text
        .lines()
        .find_map(|l| {
            let mut f = l.split_whitespace();
            let pid = f.next()?;
            (f.next()? == name).then(|| pid.to_string())
        })
        .unwrap_or_else(|| panic!("no {binary} process in {container}:\n{text}"));
    let k = Command::new("kill").args(["-9", &pid]).output().unwrap();
    assert!(
        k.status.success(),
        "kill -9 {pid}: {}",
        String::from_utf8_lossy(&k.stderr)
    );
}

/// Everything `container` has logged, across its restarts.
fn docker_logs(container: &str) -> String {
    let o = Command::new("docker")
        .args(["logs", container])
        .output()
        .unwrap();
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The highest update a learner's `bcql progress` log lines report (0 before any).
fn learner_update(container: &str) -> u64 {
    docker_logs(container)
        .lines()
        .filter(|l| l.contains("bcql progress"))
        .filter_map(|l| {
            let rest = &l[l.find("\"update\":")? + "\"update\":".len()..];
            let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
            digits.parse().ok()
        })
        .max()
        .unwrap_or(0)
}

/// The job now, reconnecting while the coordinator is down (it may be the one that crashed).
async fn job_now(port: u16, job_id: &str, deadline: Instant) -> v1::Job {
    loop {
        let mut c = connect(port, deadline).await;
        if let Ok(r) = c
            .get_job(v1::GetJobRequest {
                job_id: job_id.into(),
            })
            .await
        {
            return r.into_inner();
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
}

/// The last log lines of every service of the crash test's project, for a failure message.
fn recent_logs() -> String {
    let project = format!("rcicrash{}", std::process::id());
    recent_logs_of(&|s| format!("{project}_{s}_1"))
}

/// Wait until `cond` holds for the job (or it is terminal, which fails the test).
async fn wait_until(
    port: u16,
    job_id: &str,
    deadline: Instant,
    what: &str,
    cond: impl Fn(&v1::Job) -> bool,
) {
    loop {
        let j = job_now(port, job_id, deadline).await;
        if cond(&j) {
            return;
        }
        assert!(
            !matches!(
                j.state(),
                JobState::Succeeded | JobState::Failed | JobState::Cancelled
            ),
            "the job ended before {what}: {j:?}\n{}",
            recent_logs()
        );
        assert!(
            Instant::now() < deadline,
            "never reached {what}: {j:?}\n{}",
            recent_logs()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Every service crashes once mid-job (SIGKILL of its process, no person restarting
/// anything): the restart policy brings each back and the job still ends SUCCEEDED with
/// every episode exactly once, trained on the learner that crashed during training.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compose_cluster_heals_from_a_crash_of_every_service() {
    let Some(project) = up("rcicrash") else {
        return;
    };
    // CI machines have run this test at half this machine's speed: the deadline is generous
    let deadline = Instant::now() + Duration::from_secs(600);
    let mut c = connect(project.port, deadline).await;
    let spec = reach_spec(3072, 33, 0);
    let job = c
        .submit_job(v1::SubmitJobRequest {
            generate: Some(spec.clone()),
            cost_method: "sparse".into(),
            shard_episodes: 64,
            train: Some(v1::TrainSpec {
                budget_percentile: 30.0,
                preset: "quick".into(),
                updates: 1000,
                eval_episodes: 10,
                seed: 1,
                learner: String::new(),
                eval_env: None,
                bcql_config_json: String::new(),
                budget: None,
                dataset_path: String::new(),
            }),
            ..Default::default()
        })
        .await
        .expect("submit")
        .into_inner();
    let id = job.job_id.clone();
    let ctr = |s: &str| format!("{}_{s}_1", project.name);
    let port = project.port;

    // when each kill happened and what the job had done then, for the report printed at
    // the end (`--nocapture` shows it)
    let t0 = Instant::now();
    let mut kills: Vec<(String, f64, v1::Job)> = Vec::new();
    let mut kill = async |service: &str, binary: &str| {
        let j = job_now(port, &id, deadline).await;
        crash(&ctr(service), binary);
        kills.push((service.to_string(), t0.elapsed().as_secs_f64(), j));
    };
    wait_until(port, &id, deadline, "a first shard", |j| j.shards_done >= 1).await;
    kill("actor-1", "rci-actor").await;
    wait_until(port, &id, deadline, "8 shards", |j| j.shards_done >= 8).await;
    kill("redistributor", "rci-redistributor").await;
    wait_until(port, &id, deadline, "16 shards", |j| j.shards_done >= 16).await;
    kill("coordinator", "rci-coordinator").await;
    wait_until(port, &id, deadline, "24 shards", |j| j.shards_done >= 24).await;
    kill("actor-2", "rci-actor").await;
    wait_until(port, &id, deadline, "the train stage", |j| {
        j.stage == "train"
    })
    .await;
    // the learner dies once it has saved a checkpoint (every 250 updates), so the retried
    // Train must resume from it
    while learner_update(&ctr("learner")) < 300 {
        assert!(
            Instant::now() < deadline,
            "the learner never reached update 300\n{}",
            recent_logs()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    kill("learner", "rci-learner").await;

    let done = loop {
        let j = job_now(port, &id, deadline).await;
        if matches!(
            j.state(),
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        ) {
            break j;
        }
        assert!(
            Instant::now() < deadline,
            "the job never ended: {j:?}\n{}",
            recent_logs()
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    let end = t0.elapsed().as_secs_f64();
    for (service, at, j) in &kills {
        println!(
            "killed {service} at {at:.1} s (stage {}, {} of {} shards): the job ended {:.1} s later",
            j.stage,
            j.shards_done,
            j.shards_total,
            end - at
        );
    }
    println!("job {:?} at {end:.1} s", done.state());
    assert_eq!(done.state(), JobState::Succeeded, "{done:?}");
    assert_eq!(done.episodes_done, 3072);
    assert!(done.train.is_some(), "no training result: {done:?}");
    assert!(
        docker_logs(&ctr("learner")).contains("resuming from a checkpoint"),
        "the restarted learner did not resume the run"
    );

    // the restarted learner serves the run's policy on its published port
    let run_id = done.train.as_ref().unwrap().run_id.clone();
    let mut policy = rci_proto::v1::policy_client::PolicyClient::connect(format!(
        "http://127.0.0.1:{}",
        project.policy_port
    ))
    .await
    .expect("the learner's policy port answers");
    let info = policy
        .describe(v1::DescribeRequest {
            run_id: run_id.clone(),
        })
        .await
        .expect("Describe the trained run")
        .into_inner();
    assert_eq!(info.updates, 1000, "{info:?}");
    assert!(info.env_json.contains("reach"), "{info:?}");
    let rows = 3;
    let acted = policy
        .act(v1::ActRequest {
            run_id,
            observations: vec![0.1; rows * info.obs_dim as usize],
            rows: rows as u32,
            deterministic: true,
        })
        .await
        .expect("Act on the trained run")
        .into_inner();
    assert_eq!(acted.actions.len(), rows * info.act_dim as usize);
    assert!(
        acted
            .actions
            .iter()
            .all(|a| a.is_finite() && a.abs() <= info.max_action as f32)
    );

    let dir = tempfile::tempdir().unwrap();
    let local = dir.path().join("dataset.parquet");
    let cp = Command::new("docker")
        .args([
            "cp",
            &format!("{}:{}", ctr("coordinator"), done.output_path),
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
        (0..3072).collect::<Vec<_>>(),
        "every episode exactly once"
    );
    let cfg = rci_env_rpc::spec::generate_config(&spec, "generate").unwrap();
    assert!(
        got == rci_rollout::generate(&cfg, &|_| {}).unwrap(),
        "the dataset differs from the embedded one"
    );

    // every service restarted by itself, and all are running again
    for s in [
        "coordinator",
        "redistributor",
        "learner",
        "actor-1",
        "actor-2",
    ] {
        let out = Command::new("docker")
            .args([
                "inspect",
                "-f",
                "{{.RestartCount}} {{.State.Running}}",
                &ctr(s),
            ])
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).trim().to_string();
        let (restarts, running) = text.split_once(' ').unwrap();
        assert!(
            restarts.parse::<u32>().unwrap() >= 1 && running == "true",
            "{s}: restarts/running = {text}"
        );
        println!("{s}: restarted {restarts} time(s), running");
    }
}

// ---------------------------------------------------------------------------------------
// The chaos soak (`make soak`; ignored by default): mixed jobs from several clients while a
// random service process is SIGKILLed every 20-40 s.

/// A number from the environment, or `default`.
fn knob(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum SoakKind {
    Generate,
    Label,
    Train,
}

/// What one soak job ended as.
#[derive(Debug)]
struct SoakOutcome {
    n: usize,
    kind: SoakKind,
    method: &'static str,
    /// SUCCEEDED, or FAILED / CANCELLED with the reason.
    state: JobState,
    reason: String,
    /// Episodes a succeeded dataset must hold, each once.
    episodes: u64,
    output_path: String,
    trained: bool,
    seconds: f64,
}

/// The synthetic user trajectories of soak label job `n` (obs 8, act 2, 20-59 steps, one in
/// three stopped).
fn soak_trajectories(n: usize, count: usize) -> Vec<v1::UserTrajectory> {
    (0..count)
        .map(|k| {
            let len = 20 + (k * 7 + n) % 40;
            v1::UserTrajectory {
                observations: (0..len * 8)
                    .map(|i| ((i * (k + 1) + n) % 101) as f32 * 0.01)
                    .collect(),
                next_observations: Vec::new(),
                actions: (0..len * 2)
                    .map(|i| ((i + k) % 7) as f32 / 7.0 - 0.5)
                    .collect(),
                rewards: (0..len).map(|t| 1.0 - t as f32 * 0.01).collect(),
                first_unsafe: k.is_multiple_of(3).then_some((len / 2) as u32),
                terminated: k.is_multiple_of(4),
            }
        })
        .collect()
}

/// Submit (idempotently, by request id) until the coordinator answers, then follow the job
/// until it is terminal, reconnecting across crashes.
async fn soak_job(port: u16, req: v1::SubmitJobRequest, deadline: Instant) -> v1::Job {
    let job = loop {
        let mut c = connect(port, deadline).await;
        match c.submit_job(req.clone()).await {
            Ok(j) => break j.into_inner(),
            Err(e) if e.code() == tonic::Code::InvalidArgument => panic!("refused: {e:?}"),
            Err(_) => tokio::time::sleep(Duration::from_millis(500)).await,
        }
    };
    loop {
        let j = job_now(port, &job.job_id, deadline).await;
        if matches!(
            j.state(),
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        ) {
            return j;
        }
        assert!(Instant::now() < deadline, "job never ended: {j:?}");
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

/// One label request, retried whole (a fresh stream) while the cluster is crashing; a
/// refusal by field ends it. The summary, or the last error.
async fn soak_label(
    port: u16,
    header: v1::LabelHeader,
    ts: Vec<v1::UserTrajectory>,
    deadline: Instant,
) -> Result<v1::LabelSummary, String> {
    let mut last = String::new();
    for _ in 0..10 {
        let mut c = connect(port, deadline).await;
        let msgs = rci_proto::stream_end::label_messages(header.clone(), ts.clone());
        let answer = async {
            let mut s = c
                .label_trajectories(tokio_stream::iter(msgs))
                .await?
                .into_inner();
            let mut summary = None;
            while let Some(m) = s.message().await? {
                if let Some(v1::label_response::Msg::Summary(x)) = m.msg {
                    summary = Some(x);
                }
            }
            Ok::<_, tonic::Status>(summary)
        };
        match answer.await {
            Ok(Some(s)) => return Ok(s),
            Ok(None) => last = "the answer ended without a summary".into(),
            Err(e) if e.code() == tonic::Code::InvalidArgument => return Err(e.to_string()),
            Err(e) => last = format!("{:?}: {}", e.code(), e.message()),
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
    }
    Err(format!("10 attempts failed; the last: {last}"))
}

/// The service process's resident memory in KiB (`docker top`), if it is running.
fn rss_kib(container: &str, binary: &str) -> Option<u64> {
    let top = Command::new("docker")
        .args(["top", container, "-eo", "pid,rss,comm"])
        .output()
        .ok()?;
    let name: String = binary.chars().take(15).collect();
    String::from_utf8_lossy(&top.stdout).lines().find_map(|l| {
        let f: Vec<&str> = l.split_whitespace().collect();
        (f.len() == 3 && f[2] == name).then(|| f[1].parse().ok())?
    })
}

/// Files under `dir` (recursively) and their total bytes; paths relative to `dir`.
fn files_under(dir: &Path) -> Vec<(String, u64)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            match e.metadata() {
                Ok(m) if m.is_dir() => stack.push(p),
                Ok(m) => out.push((p.strip_prefix(dir).unwrap().display().to_string(), m.len())),
                Err(_) => {}
            }
        }
    }
    out.sort();
    out
}

fn docker_field(args: &[&str]) -> String {
    let o = Command::new("docker").args(args).output().unwrap();
    assert!(
        o.status.success(),
        "docker {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).trim().to_string()
}

const SOAK_SERVICES: [(&str, &str); 5] = [
    ("coordinator", "rci-coordinator"),
    ("redistributor", "rci-redistributor"),
    ("learner", "rci-learner"),
    ("actor-1", "rci-actor"),
    ("actor-2", "rci-actor"),
];

/// The chaos soak: `RCI_SOAK_JOBS` (20) mixed jobs — generate, label (the streaming
/// LabelTrajectories), generate-and-train — from `RCI_SOAK_CLIENTS` (5) clients, started
/// evenly over `RCI_SOAK_SECONDS` (600) while a random service process is SIGKILLed every
/// 20-40 s (a seeded draw, `RCI_SOAK_SEED`). At the end: every job SUCCEEDED, or FAILED with
/// a reason; every succeeded dataset holds each of its episodes exactly once; no shard is
/// left in the redistributor's spool, /dev/shm holds no more than after the warm-up, and
/// each service's resident memory after the warm-up's three jobs run once more is within
/// 10% of its level after the warm-up (a service that was restarted is measured in its new
/// process). Loopback only; prints its figures.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[ignore = "the chaos soak takes 10+ minutes: make soak"]
async fn compose_cluster_soak_loses_nothing() {
    let Some(project) = up("rcisoak") else {
        return;
    };
    let (seconds, jobs, clients) = (
        knob("RCI_SOAK_SECONDS", 600),
        knob("RCI_SOAK_JOBS", 20) as usize,
        knob("RCI_SOAK_CLIENTS", 5).max(1) as usize,
    );
    let mut rng = knob("RCI_SOAK_SEED", 7) | 1;
    let mut draw = move |n: u64| {
        // xorshift64: the same kill schedule for the same seed
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng % n
    };
    let deadline = Instant::now() + Duration::from_secs(seconds + 900);
    let port = project.port;
    let name = project.name.clone();
    let ctr = move |s: &str| format!("{name}_{s}_1");
    let mount = |volume: &str| {
        PathBuf::from(docker_field(&[
            "volume",
            "inspect",
            "-f",
            "{{.Mountpoint}}",
            &format!("{}_{volume}", project.name),
        ]))
    };
    let (jobs_dir, spool_dir) = (mount("jobs"), mount("spool").join("spool"));
    // the checks read docker's volumes and the shared /dev/shm from the host
    if std::fs::read_dir(&jobs_dir).is_err() {
        eprintln!(
            "SKIPPED: the soak reads docker's volumes on the host ({}), which needs root",
            jobs_dir.display()
        );
        return;
    }
    let shm_dir = PathBuf::from("/var/lib/docker/containers")
        .join(docker_field(&[
            "inspect",
            "-f",
            "{{.Id}}",
            &ctr("namespaces"),
        ]))
        .join("mounts/shm");
    let tag = std::process::id();
    // `pass` 0: soak job n; 1, 2, ...: warm-up or cool-down rounds of the same job with other
    // seeds (other episode lengths, as new jobs have) under their own request ids
    let request = move |n: usize, pass: u64| -> (SoakKind, &'static str, v1::SubmitJobRequest) {
        let kind = [SoakKind::Generate, SoakKind::Label, SoakKind::Train][n % 3];
        // the warm-up and cool-down jobs (n >= jobs) cost with RCI, the path that takes the
        // redistributor's memory to its steady state (libtorch's caches and arenas)
        let method = match (n >= jobs, kind) {
            (true, SoakKind::Label) => "uniform",
            (true, _) => "rci",
            (false, _) => ["sparse", "uniform", "rci", "uniform"][n % 4],
        };
        // the warm-up and cool-down run the largest of the soak's jobs: a fit's memory grows
        // with its data, so the steady state is the largest job's
        let episodes = if n >= jobs {
            384
        } else {
            192 + 64 * (n as u64 % 4)
        };
        let req = v1::SubmitJobRequest {
            generate: Some(reach_spec(
                episodes,
                100 + n as u64 + 1000 * pass,
                (n % 2) as u32,
            )),
            cost_method: method.into(),
            shard_episodes: 32,
            request_id: format!("soak-{tag}-{n}-{pass}"),
            train: (kind == SoakKind::Train).then(|| v1::TrainSpec {
                budget_percentile: 30.0,
                preset: "quick".into(),
                updates: 300,
                eval_episodes: 10,
                seed: n as u64,
                ..Default::default()
            }),
            ..Default::default()
        };
        (kind, method, req)
    };
    let run = move |n: usize, pass: u64| async move {
        let t = Instant::now();
        let (kind, method, req) = request(n, pass);
        if kind == SoakKind::Label {
            let count = 48;
            let header = v1::LabelHeader {
                obs_dim: 8,
                act_dim: 2,
                cost_method: if method == "rci" { "uniform" } else { method }.into(),
                seed: n as u64,
                ..Default::default()
            };
            let method = if method == "rci" { "uniform" } else { method };
            let got = soak_label(port, header, soak_trajectories(n, count), deadline).await;
            let (state, reason, output_path) = match got {
                Ok(s) => (JobState::Succeeded, String::new(), s.output_path),
                Err(e) => (JobState::Failed, e, String::new()),
            };
            return SoakOutcome {
                n,
                kind,
                method,
                state,
                reason,
                episodes: count as u64,
                output_path,
                trained: false,
                seconds: t.elapsed().as_secs_f64(),
            };
        }
        let episodes = req.generate.as_ref().unwrap().episodes;
        let j = soak_job(port, req, deadline).await;
        SoakOutcome {
            n,
            kind,
            method,
            state: j.state(),
            reason: j.error.clone(),
            episodes,
            output_path: j.output_path.clone(),
            trained: j.train.as_ref().is_some_and(|t| t.eval.is_some()),
            seconds: t.elapsed().as_secs_f64(),
        }
    };

    // Warm-up, no kills: rounds of one job of each kind (learned costs on the redistributor,
    // training on the learner) until every service's memory is at its steady state (no
    // service moved more than 3% in a round; at most 8 rounds), the levels the end is
    // compared with. libtorch's caches and arenas fill over the first few fits (the
    // redistributor: 117 MiB fresh, 170 after one fit, about 200 after three and flat after).
    let t0 = Instant::now();
    let rss_all = || -> Vec<Option<u64>> {
        SOAK_SERVICES
            .iter()
            .map(|(s, b)| rss_kib(&ctr(s), b))
            .collect()
    };
    let mut rss0: Vec<Option<u64>> = Vec::new();
    for pass in 1..=8u64 {
        for n in [jobs, jobs + 1, jobs + 2] {
            let o = run(n, pass).await;
            assert_eq!(
                o.state,
                JobState::Succeeded,
                "warm-up {o:?}\n{}",
                recent_logs_of(&ctr)
            );
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
        let now = rss_all();
        println!(
            "warm-up round {pass}: RSS MiB {}",
            now.iter()
                .map(|v| v.map_or("-".into(), |k| (k / 1024).to_string()))
                .collect::<Vec<_>>()
                .join(" ")
        );
        let steady = !rss0.is_empty()
            && now.iter().zip(&rss0).all(|(a, b)| match (a, b) {
                (Some(a), Some(b)) => a.abs_diff(*b) * 100 <= 3 * b,
                _ => false,
            });
        rss0 = now;
        if steady {
            break;
        }
    }
    let shm0 = files_under(&shm_dir);
    println!(
        "warm-up done in {:.0} s; /dev/shm: {} files, {} bytes",
        t0.elapsed().as_secs_f64(),
        shm0.len(),
        shm0.iter().map(|f| f.1).sum::<u64>()
    );

    // The clients: job n starts at n * seconds / jobs, on client n % clients.
    let start = Instant::now();
    let mut handles = Vec::new();
    for c in 0..clients {
        let mine: Vec<usize> = (0..jobs).filter(|n| n % clients == c).collect();
        handles.push(tokio::spawn(async move {
            let mut out = Vec::new();
            for n in mine {
                let at = start + Duration::from_secs_f64(n as f64 * seconds as f64 / jobs as f64);
                tokio::time::sleep_until(at.into()).await;
                out.push(run(n, 0).await);
            }
            out
        }));
    }
    // The chaos: a random service's process every 20-40 s for `seconds`.
    let mut kills: Vec<(f64, &str)> = Vec::new();
    loop {
        let wait = 20 + draw(21);
        if start.elapsed().as_secs() + wait > seconds {
            break;
        }
        tokio::time::sleep(Duration::from_secs(wait)).await;
        let (service, binary) = SOAK_SERVICES[draw(SOAK_SERVICES.len() as u64) as usize];
        // every service's RSS just before the kill: the memory over the soak, in MiB
        let now: Vec<String> = SOAK_SERVICES
            .iter()
            .map(|(s, b)| rss_kib(&ctr(s), b).map_or("-".into(), |k| format!("{}", k / 1024)))
            .collect();
        if rss_kib(&ctr(service), binary).is_some() {
            crash(&ctr(service), binary);
            kills.push((start.elapsed().as_secs_f64(), service));
            println!(
                "{:6.1} s  killed {service:13}  RSS MiB before (coordinator redistributor \
                 learner actor-1 actor-2): {}",
                start.elapsed().as_secs_f64(),
                now.join(" ")
            );
        }
    }
    let mut outcomes = Vec::new();
    for h in handles {
        outcomes.extend(h.await.expect("a client panicked"));
    }
    outcomes.sort_by_key(|o| o.n);
    let soak_s = start.elapsed().as_secs_f64();
    // One more round of the warm-up's jobs, so that the memory at the end is measured after
    // the same work as the memory it is compared with (a service restarted by a kill starts
    // afresh, and is measured after that round).
    for n in [jobs, jobs + 1, jobs + 2] {
        let o = run(n, 100).await;
        assert_eq!(
            o.state,
            JobState::Succeeded,
            "cool-down {o:?}\n{}",
            recent_logs_of(&ctr)
        );
    }
    // settle: retries, restarts and cleanups finish
    tokio::time::sleep(Duration::from_secs(15)).await;

    // Every job terminal with a reason if it failed; every succeeded dataset exact.
    let mut problems = Vec::new();
    println!("\n  job  kind      method   state      seconds  episodes  note");
    for o in &outcomes {
        let mut note = o.reason.clone();
        if o.state == JobState::Succeeded {
            let path = jobs_dir.join(o.output_path.trim_start_matches("/data/"));
            match rci_data::read_dataset(&path) {
                Ok((b, _)) => {
                    let mut ids: Vec<u64> = b.episodes.iter().map(|e| e.episode_id).collect();
                    ids.sort_unstable();
                    let want: Vec<u64> = (0..o.episodes).collect();
                    if ids != want {
                        problems.push(format!(
                            "job {}: {} episodes, want each of 0..{} once",
                            o.n,
                            ids.len(),
                            o.episodes
                        ));
                    }
                    note = format!("{} episodes each once", ids.len());
                }
                Err(e) => problems.push(format!("job {}: {}: {e}", o.n, path.display())),
            }
            if o.kind == SoakKind::Train && !o.trained {
                problems.push(format!("job {}: succeeded without an evaluated run", o.n));
            }
        } else if o.reason.trim().is_empty() {
            problems.push(format!("job {}: {:?} without a reason", o.n, o.state));
        }
        println!(
            "  {:3}  {:8}  {:7}  {:9}  {:7.1}  {:8}  {note}",
            o.n,
            format!("{:?}", o.kind),
            o.method,
            format!("{:?}", o.state),
            o.seconds,
            o.episodes
        );
    }
    let succeeded = outcomes
        .iter()
        .filter(|o| o.state == JobState::Succeeded)
        .count();
    println!(
        "\n{} jobs in {soak_s:.0} s, {succeeded} succeeded, {} failed; {} kills: {}",
        outcomes.len(),
        outcomes.len() - succeeded,
        kills.len(),
        kills
            .iter()
            .map(|(t, s)| format!("{s}@{t:.0}s"))
            .collect::<Vec<_>>()
            .join(" ")
    );

    // Nothing left behind: no shard in the spool (the `released/` tombstones are markers
    // of a few bytes), /dev/shm no fuller than after the warm-up.
    let spool = files_under(&spool_dir);
    let (tombstones, shards): (Vec<_>, Vec<_>) =
        spool.iter().partition(|(p, _)| p.starts_with("released/"));
    println!(
        "spool: {} shard files ({} bytes), {} tombstones",
        shards.len(),
        shards.iter().map(|f| f.1).sum::<u64>(),
        tombstones.len()
    );
    if !shards.is_empty() {
        problems.push(format!("spool holds {shards:?}"));
    }
    let shm = files_under(&shm_dir);
    let (b0, b1) = (
        shm0.iter().map(|f| f.1).sum::<u64>(),
        shm.iter().map(|f| f.1).sum::<u64>(),
    );
    println!(
        "/dev/shm: {} files, {b1} bytes (after the warm-up: {}, {b0})",
        shm.len(),
        shm0.len()
    );
    if b1 > b0 + b0 / 10 + (1 << 20) {
        problems.push(format!(
            "/dev/shm grew from {b0} to {b1} bytes: {:?}",
            shm.iter().filter(|f| !shm0.contains(f)).collect::<Vec<_>>()
        ));
    }
    // Memory back where it was.
    println!("\n  service        RSS after warm-up   after the same jobs at the end   restarts");
    for ((service, binary), before) in SOAK_SERVICES.iter().zip(&rss0) {
        let after = rss_kib(&ctr(service), binary);
        let restarts = docker_field(&["inspect", "-f", "{{.RestartCount}}", &ctr(service)]);
        println!(
            "  {service:13}  {:>10} KiB  {:>10} KiB  {restarts}",
            before.map_or("-".into(), |v| v.to_string()),
            after.map_or("-".into(), |v| v.to_string()),
        );
        match (before, after) {
            (Some(b), Some(a)) if a * 10 > b * 11 => problems.push(format!(
                "{service}: {a} KiB at the end, {b} KiB after the warm-up (+{:.0}%)",
                100.0 * (a as f64 / *b as f64 - 1.0)
            )),
            (_, None) => problems.push(format!("{service} is not running at the end")),
            _ => {}
        }
    }
    assert!(
        problems.is_empty(),
        "the soak found:\n{}\n{}",
        problems.join("\n"),
        recent_logs_of(&ctr)
    );
}

/// The last log lines of every service of a project, for a failure message.
fn recent_logs_of(ctr: &dyn Fn(&str) -> String) -> String {
    let mut out = String::new();
    for (s, _) in SOAK_SERVICES {
        if let Ok(o) = Command::new("docker")
            .args(["logs", "--tail", "20", &ctr(s)])
            .output()
        {
            out.push_str(&format!(
                "--- {s}\n{}{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            ));
        }
    }
    out
}
