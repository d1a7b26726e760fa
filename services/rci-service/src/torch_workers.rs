//! A fixed set of long-lived threads for a service's libtorch work (fits, trainings,
//! evaluations). Why: libtorch and oneDNN keep per-thread state (scratchpads, primitive
//! caches) that tokio's blocking pool would rebuild on every new thread it starts and lose
//! when it reaps one, so a service's memory depended on which threads had done the work
//! (the chaos soak: the redistributor at 177-217 MiB and the learner at 230-343 MiB after
//! the same jobs). On threads that live as long as the service that state is built once per
//! thread. Work beyond the number of threads queues; each job still runs on libtorch's own
//! intra-op threads.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, mpsc};

use tonic::Status;

/// A job computes and returns how to hand its answer over; the thread hands it over only after
/// it is back on the idle stack, so a caller that submits its next job on the answer finds
/// the same thread free.
type Job = Box<dyn FnOnce() -> Deliver + Send>;
type Deliver = Box<dyn FnOnce() + Send>;

/// Who is free and what waits. A job goes to the thread that became idle last, so work that
/// comes one job at a time always runs on the same thread and only real concurrency warms a
/// second one (with a shared queue any idle thread took the next job, and sequential jobs
/// built libtorch's state on every thread in turn).
#[derive(Default)]
struct Board {
    /// Idle threads, the most recently idle last.
    idle: Vec<usize>,
    /// Jobs that came while every thread was busy, oldest first.
    waiting: VecDeque<Job>,
}

#[derive(Clone)]
pub struct TorchWorkers {
    board: Arc<Mutex<Board>>,
    inboxes: Arc<Vec<mpsc::Sender<Job>>>,
}

impl std::fmt::Debug for TorchWorkers {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TorchWorkers")
            .field("threads", &self.inboxes.len())
            .finish()
    }
}

impl TorchWorkers {
    /// Start `threads` (at least one) threads named `<name>-<i>`.
    pub fn start(name: &str, threads: usize) -> std::io::Result<Self> {
        let threads = threads.max(1);
        // thread 0 on top: the first job goes to `<name>-0`
        let board = Arc::new(Mutex::new(Board {
            idle: (0..threads).rev().collect(),
            waiting: VecDeque::new(),
        }));
        let mut inboxes = Vec::with_capacity(threads);
        for i in 0..threads {
            let (tx, rx) = mpsc::channel::<Job>();
            inboxes.push(tx);
            let board = board.clone();
            std::thread::Builder::new()
                .name(format!("{name}-{i}"))
                .spawn(move || {
                    // every sender dropped: the service is gone
                    while let Ok(mut job) = rx.recv() {
                        loop {
                            let deliver = job();
                            let next = {
                                let mut b = board.lock().unwrap_or_else(|e| e.into_inner());
                                let next = b.waiting.pop_front();
                                if next.is_none() {
                                    b.idle.push(i);
                                }
                                next
                            };
                            deliver();
                            match next {
                                Some(n) => job = n,
                                None => break,
                            }
                        }
                    }
                })?;
        }
        Ok(Self {
            board,
            inboxes: Arc::new(inboxes),
        })
    }

    fn submit(&self, job: Job) -> Result<(), Status> {
        let mut b = self.board.lock().unwrap_or_else(|e| e.into_inner());
        match b.idle.pop() {
            Some(i) => self.inboxes[i]
                .send(job)
                .map_err(|_| Status::internal("the libtorch threads have stopped")),
            None => {
                b.waiting.push_back(job);
                Ok(())
            }
        }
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
            Box::new(move || {
                let _ = done.send(out);
            })
        });
        self.submit(job)?;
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
    async fn jobs_one_at_a_time_all_run_on_the_first_thread() {
        let workers = TorchWorkers::start("t", 4).unwrap();
        for _ in 0..20 {
            let n = workers
                .run(|| std::thread::current().name().unwrap().to_string())
                .await
                .unwrap();
            assert_eq!(n, "t-0");
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn more_jobs_than_threads_wait_and_all_run() {
        let workers = TorchWorkers::start("t", 2).unwrap();
        let mut set = tokio::task::JoinSet::new();
        for i in 0..16u64 {
            let w = workers.clone();
            set.spawn(async move {
                let sq = w
                    .run(move || {
                        std::thread::sleep(std::time::Duration::from_millis(2));
                        i * i
                    })
                    .await
                    .unwrap();
                (i, sq)
            });
        }
        let mut out: Vec<(u64, u64)> = set.join_all().await;
        out.sort();
        let out: Vec<u64> = out.into_iter().map(|(_, sq)| sq).collect();
        assert_eq!(out, (0..16u64).map(|i| i * i).collect::<Vec<_>>());
    }

    #[tokio::test]
    async fn a_panic_is_an_internal_error_and_the_thread_lives_on() {
        let workers = TorchWorkers::start("t", 1).unwrap();
        let e = workers.run(|| panic!("boom")).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::Internal);
        assert_eq!(workers.run(|| 7).await.unwrap(), 7);
    }
}
