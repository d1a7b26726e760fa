//! Channel configuration and service naming.

use iceoryx2::prelude::ServiceName;

use crate::ShmError;

/// Which bulk stream to join and how deep its queue is. Both sides must use equal settings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelConfig {
    /// First segment of every service name; separates deployments (or test runs) on one host.
    pub prefix: String,
    /// The job whose batches travel here; 0 for a service-wide channel that carries every
    /// job (the services use one per hop, and headers carry the job).
    pub job_id: u64,
    /// The hop, e.g. `trajectories` (actor to redistributor) or `dense` (to the learner).
    pub stage: String,
    /// Samples a subscriber holds before a publisher's `send` waits for it (backpressure:
    /// nothing is overwritten or dropped).
    pub queue_depth: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// First guess of the largest payload in bytes; a publisher's segment grows by powers of
    /// two when a batch is larger.
    pub initial_payload_bytes: usize,
}

impl ChannelConfig {
    pub fn new(job_id: u64, stage: &str) -> Self {
        Self {
            prefix: "rci".into(),
            job_id,
            stage: stage.into(),
            queue_depth: 4,
            max_publishers: 16,
            max_subscribers: 4,
            initial_payload_bytes: 1 << 20,
        }
    }

    /// A service-wide channel for `stage` (job 0): `<prefix>/0/<stage>`.
    pub fn shared(stage: &str) -> Self {
        Self::new(0, stage)
    }

    pub fn with_prefix(mut self, prefix: &str) -> Self {
        self.prefix = prefix.into();
        self
    }

    /// `<prefix>/<job>/<stage>`: the publish-subscribe service.
    pub fn data_service(&self) -> String {
        format!("{}/{}/{}", self.prefix, self.job_id, self.stage)
    }

    /// `<prefix>/<job>/<stage>/ready`: the event service a publisher signals after each send.
    pub fn event_service(&self) -> String {
        format!("{}/ready", self.data_service())
    }

    pub(crate) fn check(&self) -> Result<(), ShmError> {
        let bad = |m: String| Err(ShmError::Config(m));
        for (what, s) in [("prefix", &self.prefix), ("stage", &self.stage)] {
            if s.is_empty() || s.starts_with('/') || s.ends_with('/') {
                return bad(format!(
                    "{what} {s:?} must be non-empty, without outer slashes"
                ));
            }
        }
        if self.queue_depth == 0 || self.max_publishers == 0 || self.max_subscribers == 0 {
            return bad("queue_depth, max_publishers and max_subscribers must be positive".into());
        }
        Ok(())
    }

    pub(crate) fn service_name(name: &str) -> Result<ServiceName, ShmError> {
        ServiceName::new(name)
            .map_err(|e| ShmError::Config(format!("service name {name:?}: {e:?}")))
    }
}

/// Whether shared memory can be used here: `/dev/shm` must exist and be writable (it is
/// missing or read-only in some containers). Returns why not.
pub fn shm_available() -> Result<(), String> {
    let dir = std::path::Path::new("/dev/shm");
    if !dir.is_dir() {
        return Err("/dev/shm does not exist".into());
    }
    let probe = dir.join(format!("rci-shm-probe-{}", std::process::id()));
    std::fs::write(&probe, b"x").map_err(|e| format!("/dev/shm is not writable: {e}"))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}
