//! The service graph in one process: the redistributor, the coordinator, the learner, any
//! number of actors and the reference env server, each the real `serve` function of its service crate on a 127.0.0.1
//! port, talking real gRPC (and, when configured, real iceoryx2 shared memory). The e2e
//! tests and `rci bench` build clusters from it; the services themselves know nothing of it.
//!
//! Each server stops when [`Server::stop`] fires its shutdown future, or is dropped mid-flight
//! by [`Server::kill`], as a killed process would be.

use std::net::SocketAddr;
use std::time::Duration;

use rci_proto::v1;
use rci_proto::v1::coordinator_client::CoordinatorClient;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::transport::Channel;

pub use rci_actor::ActorConfig;
pub use rci_coordinator::CoordinatorConfig;
pub use rci_learner::LearnerConfig;
pub use rci_redistributor::RedistributorConfig;

#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    #[error("binding a loopback port: {0}")]
    Bind(#[from] std::io::Error),
    #[error("connecting to {0}: {1}")]
    Connect(String, tonic::transport::Error),
    #[error("job {0}: {1}")]
    Watch(String, tonic::Status),
    #[error("job {0} not finished within {1:?}")]
    Timeout(String, Duration),
}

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

    /// Send the shutdown signal and wait (at most 20 s) for `serve` to return.
    pub async fn stop(mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        let _ = tokio::time::timeout(Duration::from_secs(20), &mut self.task).await;
    }
}

async fn spawn<F, Fut, E>(serve: F) -> Result<Server, ClusterError>
where
    F: FnOnce(TcpListener, oneshot::Receiver<()>) -> Fut,
    Fut: std::future::Future<Output = Result<(), E>> + Send + 'static,
    E: std::fmt::Display,
{
    let listener = TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let (tx, rx) = oneshot::channel();
    let fut = serve(listener, rx);
    let task = tokio::spawn(async move {
        if let Err(e) = fut.await {
            // A harness whose server died must not look like a slow one.
            panic!("server on {addr} failed: {e}");
        }
    });
    Ok(Server {
        addr,
        stop: Some(tx),
        task,
    })
}

async fn signal(rx: oneshot::Receiver<()>) {
    let _ = rx.await;
}

pub async fn redistributor(cfg: RedistributorConfig) -> Result<Server, ClusterError> {
    spawn(|l, rx| rci_redistributor::serve(l, cfg, signal(rx))).await
}

/// The coordinator; `cfg.redistributor` (and `cfg.learner`) must already name running servers.
pub async fn coordinator(cfg: CoordinatorConfig) -> Result<Server, ClusterError> {
    spawn(|l, rx| rci_coordinator::serve(l, cfg, signal(rx))).await
}

pub async fn learner(cfg: LearnerConfig) -> Result<Server, ClusterError> {
    spawn(|l, rx| rci_learner::serve(l, cfg, signal(rx))).await
}

pub async fn actor(cfg: ActorConfig) -> Result<Server, ClusterError> {
    spawn(|l, rx| rci_actor::serve(l, cfg, signal(rx))).await
}

/// rci's own simulators over `rci.v1.Environment`, the reference server a job's
/// `remote_env` can name.
pub async fn env_server() -> Result<Server, ClusterError> {
    spawn(|l, rx| rci_env_rpc::serve(l, signal(rx))).await
}

pub async fn channel(server: &Server) -> Result<Channel, ClusterError> {
    Channel::from_shared(server.uri())
        .expect("a socket address makes a valid URI")
        .connect()
        .await
        .map_err(|e| ClusterError::Connect(server.uri(), e))
}

pub async fn coordinator_client(
    server: &Server,
) -> Result<CoordinatorClient<Channel>, ClusterError> {
    Ok(CoordinatorClient::new(channel(server).await?)
        .max_decoding_message_size(rci_proto::MAX_MESSAGE_BYTES))
}

/// Follow `WatchJob` until the job is terminal (at most `timeout`); the last snapshot.
pub async fn wait_job(
    client: &mut CoordinatorClient<Channel>,
    job_id: &str,
    timeout: Duration,
) -> Result<v1::Job, ClusterError> {
    let err = |e| ClusterError::Watch(job_id.to_string(), e);
    let watch = async {
        let mut stream = client
            .watch_job(v1::GetJobRequest {
                job_id: job_id.into(),
            })
            .await
            .map_err(err)?
            .into_inner();
        let mut last = None;
        while let Some(j) = stream.message().await.map_err(err)? {
            last = Some(j);
        }
        last.ok_or_else(|| err(tonic::Status::unknown("the watch ended without a snapshot")))
    };
    tokio::time::timeout(timeout, watch)
        .await
        .map_err(|_| ClusterError::Timeout(job_id.to_string(), timeout))?
}
