//! A fixed set of long-lived threads for a service's libtorch work (fits, trainings,
//! evaluations). Why: libtorch and oneDNN keep per-thread state (scratchpads, primitive
//! caches) that tokio's blocking pool would rebuild on every new thread it starts and lose
//! when it reaps one, so a service's memory depended on which threads had done the work
//! (the chaos soak: the redistributor at 177-217 MiB and the learner at 230-343 MiB after
//! the same jobs). On threads that live as long as the service that state is built once per
//! thread. Work beyond the number of threads queues; each job still runs on libtorch's own
//! intra-op threads.

use std::sync::{Arc, Mutex, mpsc};

use tonic::Status;

type Job = Box<dyn FnOnce() + Send>;

#[derive(Debug, Clone)]
pub struct TorchWorkers {
    tx: mpsc::Sender<Job>,
    threads: usize,
}

impl TorchWorkers {
    /// Start `threads` (at least one) threads named `<name>-<i>`.
    pub fn start(name: &str, threads: usize) -> std::io::Result<Self> {
        let threads = threads.max(1);
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        for i in 0..threads {
            let rx = rx.clone();
            std::thread::Builder::new()
                .name(format!("{name}-{i}"))
                .spawn(move || {
                    loop {
                        // the lock is held only while waiting for the next job, never while
                        // running one
                        let job = match rx.lock().unwrap_or_else(|e| e.into_inner()).recv() {
                            Ok(job) => job,
                            Err(_) => return, // every sender dropped: the service is gone
                        };
                        job();
                    }
                })?;
        }
        Ok(Self { tx, threads })
    }

    /// How many jobs run at once.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Run `f` on one of the threads, in the caller's tracing span, and wait for its answer
    /// without blocking the runtime. A job whose caller went away still runs to its end (a
    /// training keeps its result for the next identical request).
    pub async fn run<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, Status> {
        let (done, answer) = tokio::sync::oneshot::channel();
        let span = tracing::Span::current();
        let job: Job = Box::new(move || {
            let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| span.in_scope(f)));
            let _ = done.send(out);
        });
        self.tx
            .send(job)
            .map_err(|_| Status::internal("the libtorch threads have stopped"))?;
        match answer.await {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(_)) => Err(Status::internal("the libtorch work panicked")),
            Err(_) => Err(Status::internal("the libtorch thread dropped the work")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;
    use std::sync::Barrier;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn jobs_run_concurrently_on_the_same_few_threads() {
        let workers = TorchWorkers::start("t", 2).unwrap();
        // two jobs must be running at once to pass the barrier: 2 threads, not 1
        let barrier = Arc::new(Barrier::new(2));
        let (a, b) = (barrier.clone(), barrier);
        let name = || std::thread::current().name().unwrap().to_string();
        let (x, y) = tokio::join!(
            workers.run(move || {
                a.wait();
                name()
            }),
            workers.run(move || {
                b.wait();
                name()
            })
        );
        let first: HashSet<String> = [x.unwrap(), y.unwrap()].into();
        assert_eq!(first.len(), 2);
        // later jobs reuse those threads: no new thread is ever started
        for _ in 0..20 {
            let n = workers.run(name).await.unwrap();
            assert!(first.contains(&n), "{n} is a new thread");
        }
    }

    #[tokio::test]
    async fn a_panic_is_an_internal_error_and_the_thread_lives_on() {
        let workers = TorchWorkers::start("t", 1).unwrap();
        let e = workers.run(|| panic!("boom")).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::Internal);
        assert_eq!(workers.run(|| 7).await.unwrap(), 7);
    }
}
