//! A local cluster for tests: the redistributor, the coordinator and any number of actors,
//! each the real `serve` function of its service crate on 127.0.0.1 port 0, talking real
//! gRPC. Each server stops when its shutdown sender fires or is dropped.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use rci_proto::v1;
use rci_proto::v1::coordinator_client::CoordinatorClient;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::transport::Channel;

/// One running server.
#[derive(Debug)]
pub struct Server {
    pub addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<()>,
}

impl Server {
    pub fn uri(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Drop the server mid-flight, as a killed process would: no shutdown, no goodbye.
    pub async fn kill(self) {
        self.task.abort();
        let _ = self.task.await;
    }

    /// Send the shutdown signal and wait for `serve` to return.
    pub async fn stop(mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        let _ = tokio::time::timeout(Duration::from_secs(20), &mut self.task).await;
    }
}

async fn spawn<F, Fut, E>(serve: F) -> Server
where
    F: FnOnce(TcpListener, oneshot::Receiver<()>) -> Fut,
    Fut: std::future::Future<Output = Result<(), E>> + Send + 'static,
    E: std::fmt::Display,
{
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind port 0");
    let addr = listener.local_addr().expect("local addr");
    let (tx, rx) = oneshot::channel();
    let fut = serve(listener, rx);
    let task = tokio::spawn(async move {
        if let Err(e) = fut.await {
            panic!("server on {addr} failed: {e}");
        }
    });
    Server {
        addr,
        stop: Some(tx),
        task,
    }
}

async fn signal(rx: oneshot::Receiver<()>) {
    let _ = rx.await;
}

pub async fn redistributor(spool: PathBuf) -> Server {
    let cfg = rci_redistributor::RedistributorConfig {
        spool_dir: spool,
        grace_s: 5.0,
    };
    spawn(|l, rx| rci_redistributor::serve(l, cfg, signal(rx))).await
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
    let cfg = rci_coordinator::CoordinatorConfig {
        data_dir,
        redistributor: redistributor.uri(),
        learner: learner.map(Server::uri),
        lease_ttl_s,
        heartbeat_s: (lease_ttl_s / 4.0).min(1.0),
        shard_episodes: 16,
        poll_ms: 50,
        grace_s: 5.0,
        ..Default::default()
    };
    spawn(|l, rx| rci_coordinator::serve(l, cfg, signal(rx))).await
}

pub async fn learner(data_dir: PathBuf, dataset_root: PathBuf) -> Server {
    let cfg = rci_learner::LearnerConfig {
        data_dir,
        dataset_root,
        grace_s: 5.0,
    };
    spawn(|l, rx| rci_learner::serve(l, cfg, signal(rx))).await
}

pub async fn actor(name: &str, coordinator: &Server, redistributor: &Server) -> Server {
    let cfg = rci_actor::ActorConfig {
        coordinator: coordinator.uri(),
        redistributor: redistributor.uri(),
        name: name.into(),
        threads: 1,
        poll_ms: 50,
        grace_s: 5.0,
        ..Default::default()
    };
    spawn(|l, rx| rci_actor::serve(l, cfg, signal(rx))).await
}

pub async fn channel(server: &Server) -> Channel {
    Channel::from_shared(server.uri())
        .expect("uri")
        .connect()
        .await
        .expect("connect")
}

pub async fn coordinator_client(server: &Server) -> CoordinatorClient<Channel> {
    CoordinatorClient::new(channel(server).await)
}

/// Follow WatchJob until the job is terminal (at most `timeout`); the last snapshot.
pub async fn wait_job(
    client: &mut CoordinatorClient<Channel>,
    job_id: &str,
    timeout: Duration,
) -> v1::Job {
    let watch = async {
        let mut stream = client
            .watch_job(v1::GetJobRequest {
                job_id: job_id.into(),
            })
            .await
            .expect("watch")
            .into_inner();
        let mut last = None;
        while let Some(j) = stream.message().await.expect("watch stream") {
            last = Some(j);
        }
        last.expect("at least one snapshot")
    };
    tokio::time::timeout(timeout, watch)
        .await
        .unwrap_or_else(|_| panic!("job {job_id} not finished within {timeout:?}"))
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
