//! One long-lived thread for the redistributor's libtorch work (fits and the learned
//! methods' costs). Why: libtorch and oneDNN keep per-thread state (scratchpads, caches)
//! that tokio's blocking pool would rebuild on every new thread it starts and lose when it
//! reaps one, so the service's memory depended on which threads had fitted (the chaos
//! soak: 177-217 MiB after the same jobs). On one thread that state is built once. Fits
//! queue behind each other; each runs on libtorch's own intra-op threads as before.

use std::sync::mpsc;

use tonic::Status;

type Job = Box<dyn FnOnce() + Send>;

#[derive(Debug, Clone)]
pub(crate) struct TorchThread {
    tx: mpsc::Sender<Job>,
}

impl TorchThread {
    pub(crate) fn start() -> std::io::Result<Self> {
        let (tx, rx) = mpsc::channel::<Job>();
        std::thread::Builder::new()
            .name("rci-torch".into())
            .spawn(move || {
                for job in rx {
                    job();
                }
            })?;
        Ok(Self { tx })
    }

    /// Run `f` on the thread and wait for its answer without blocking the runtime.
    pub(crate) async fn run<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, Status> {
        let (done, answer) = tokio::sync::oneshot::channel();
        let job: Job = Box::new(move || {
            // a caller that went away no longer wants the answer
            let _ = done.send(std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)));
        });
        self.tx
            .send(job)
            .map_err(|_| Status::internal("the libtorch thread has stopped"))?;
        match answer.await {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(_)) => Err(Status::internal("the libtorch work panicked")),
            Err(_) => Err(Status::internal("the libtorch thread dropped the work")),
        }
    }
}
