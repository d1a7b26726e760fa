//! [`RedistributorConfig`]: the service's settings (TOML, environment, flags).

use std::path::PathBuf;

use rci_service::BulkPath;
use serde::Deserialize;

/// Settings of the service.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RedistributorConfig {
    /// Where uploaded shards are kept until their job is costed.
    pub spool_dir: PathBuf,
    /// Seconds in-flight requests may run on after a shutdown signal.
    pub grace_s: f64,
    /// `shm`: also receive shards through shared memory (actors on this host); gRPC uploads
    /// are accepted either way.
    pub bulk_path: BulkPath,
    /// First segment of the iceoryx2 service names; one per deployment on a host.
    pub shm_prefix: String,
    /// Seconds `PutShard` waits for a batch it announces to arrive over shared memory.
    pub shm_wait_s: f64,
    /// Inference with a fitted model is batched across requests (see [`batcher`]): flush at
    /// this many trajectories (1 = no batching across requests) ...
    pub batch_max_trajectories: usize,
    /// ... or this many milliseconds after a batch's first request, whichever comes first.
    pub batch_max_wait_ms: f64,
}

impl Default for RedistributorConfig {
    fn default() -> Self {
        Self {
            spool_dir: PathBuf::from("out/redistributor"),
            grace_s: 10.0,
            bulk_path: BulkPath::Grpc,
            shm_prefix: "rci".into(),
            shm_wait_s: 10.0,
            batch_max_trajectories: 1024,
            batch_max_wait_ms: 2.0,
        }
    }
}
