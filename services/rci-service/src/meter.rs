//! Throughput counters a service logs for dashboards: cumulative totals and the rate since
//! the previous line, as one JSON `throughput` event every few seconds while anything moved.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// The counters; every service bumps the ones it moves (the rest stay 0).
#[derive(Debug, Default)]
pub struct Meter {
    /// Environment steps rolled out (actors).
    pub env_steps: AtomicU64,
    /// Trajectories rolled out and labeled (actors) or stored (redistributor).
    pub trajectories: AtomicU64,
    /// Trajectories given dense costs (redistributor).
    pub redistributed: AtomicU64,
    /// Shards uploaded (actors) or stored (redistributor).
    pub shards: AtomicU64,
    /// Bulk payload bytes that crossed gRPC.
    pub grpc_bytes: AtomicU64,
    /// Bulk payload bytes that crossed iceoryx2 shared memory.
    pub shm_bytes: AtomicU64,
}

impl Meter {
    pub fn add(counter: &AtomicU64, n: u64) {
        counter.fetch_add(n, Ordering::Relaxed);
    }

    fn snapshot(&self) -> [u64; 6] {
        [
            &self.env_steps,
            &self.trajectories,
            &self.redistributed,
            &self.shards,
            &self.grpc_bytes,
            &self.shm_bytes,
        ]
        .map(|c| c.load(Ordering::Relaxed))
    }

    /// Log a `throughput` line every `every` in which some counter changed, until the
    /// returned guard is dropped (with the service's `serve` future, even when aborted).
    pub fn spawn_reporter(self: &Arc<Self>, every: Duration) -> Reporter {
        let meter = self.clone();
        Reporter(tokio::spawn(async move {
            let mut last = meter.snapshot();
            let mut at = Instant::now();
            loop {
                tokio::time::sleep(every).await;
                let now = meter.snapshot();
                if now == last {
                    continue;
                }
                let secs = at.elapsed().as_secs_f64().max(1e-9);
                let rate = |i: usize| (now[i] - last[i]) as f64 / secs;
                tracing::info!(
                    env_steps_total = now[0],
                    env_steps_per_s = rate(0),
                    trajectories_total = now[1],
                    trajectories_per_s = rate(1),
                    redistributed_total = now[2],
                    redistributed_per_s = rate(2),
                    shards_total = now[3],
                    grpc_bytes_total = now[4],
                    grpc_mb_per_s = rate(4) / 1e6,
                    shm_bytes_total = now[5],
                    shm_mb_per_s = rate(5) / 1e6,
                    "throughput"
                );
                last = now;
                at = Instant::now();
            }
        }))
    }
}

/// Stops the reporter task when dropped.
#[derive(Debug)]
pub struct Reporter(tokio::task::JoinHandle<()>);

impl Drop for Reporter {
    fn drop(&mut self) {
        self.0.abort();
    }
}
