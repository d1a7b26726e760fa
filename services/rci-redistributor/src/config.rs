//! [`RedistributorConfig`]: the service's settings (TOML, environment, flags).

use std::path::PathBuf;

use rci_service::BulkPath;

rci_service::service_config! {
    /// Settings of the service.
    pub struct RedistributorConfig, flags RedistributorFlags {
        /// Where uploaded shards are kept until their job is costed.
        spool_dir: PathBuf = PathBuf::from("out/redistributor"),
        /// Seconds in-flight requests may run on after a shutdown signal.
        grace_s: f64 = 10.0,
        /// Address of the Prometheus `/metrics` endpoint (e.g. 0.0.0.0:9464); unset = off.
        metrics_listen: Option<String> = None,
        /// `shm`: also receive shards through shared memory (actors on this host); gRPC uploads
        /// are accepted either way.
        bulk_path: BulkPath = BulkPath::Grpc,
        /// First segment of the iceoryx2 service names; one per deployment on a host.
        shm_prefix: String = "rci".into(),
        /// Seconds `PutShard` waits for a batch it announces to arrive over shared memory.
        shm_wait_s: f64 = 10.0,
        /// Inference with a fitted model is batched across requests (see [`batcher`]): flush at
        /// this many trajectories (1 = no batching across requests) ...
        batch_max_trajectories: usize = 1024,
        /// ... or this many milliseconds after a batch's first request, whichever comes first.
        batch_max_wait_ms: f64 = 2.0,
    }
}
