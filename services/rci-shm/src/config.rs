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
///
/// A full `/dev/shm` is usually what a crashed process left there, so on a failed probe
/// this removes the stale resources of dead iceoryx2 nodes and the probe files of dead
/// processes, and probes once more: a restarted service heals the host instead of failing
/// at start for as long as the leftovers stay.
pub fn shm_available() -> Result<(), String> {
    let dir = std::path::Path::new("/dev/shm");
    if !dir.is_dir() {
        return Err("/dev/shm does not exist".into());
    }
    let Err(first) = probe(dir) else {
        return Ok(());
    };
    let probes = remove_dead_probes(dir, &|pid| {
        std::path::Path::new(&format!("/proc/{pid}")).exists()
    });
    let nodes = crate::cleanup_dead_nodes().map_or(0, |r| r.cleaned.len());
    if probes + nodes == 0 {
        return Err(first);
    }
    tracing::warn!(
        error = %first,
        dead_nodes = nodes,
        stale_probes = probes,
        "/dev/shm probe failed; removed what crashed processes left and probing again"
    );
    probe(dir).map_err(|e| {
        format!("{e} (after removing {nodes} dead iceoryx2 nodes' resources and {probes} stale probe files)")
    })
}

const PROBE_PREFIX: &str = "rci-shm-probe-";

/// Write and remove one small file. The file is removed whatever the write did: on a full
/// tmpfs the create succeeds and the write fails, which once left an empty probe behind per
/// failed start.
fn probe(dir: &std::path::Path) -> Result<(), String> {
    let path = dir.join(format!("{PROBE_PREFIX}{}", std::process::id()));
    let written = std::fs::write(&path, b"x");
    let _ = std::fs::remove_file(&path);
    written.map_err(|e| format!("{} is not writable: {e}", dir.display()))
}

/// Remove the probe files in `dir` whose process `alive` says is gone; how many.
fn remove_dead_probes(dir: &std::path::Path, alive: &dyn Fn(u32) -> bool) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .filter_map(Result::ok)
        .filter(|e| {
            e.file_name()
                .to_str()
                .and_then(|n| n.strip_prefix(PROBE_PREFIX))
                .and_then(|pid| pid.parse::<u32>().ok())
                .is_some_and(|pid| !alive(pid))
        })
        .filter(|e| std::fs::remove_file(e.path()).is_ok())
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn probes_of_dead_processes_are_removed_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        for name in [
            "rci-shm-probe-10",
            "rci-shm-probe-11",
            "rci-shm-probe-x",
            "other-10",
        ] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        // 11 is alive
        assert_eq!(remove_dead_probes(dir.path(), &|pid| pid == 11), 1);
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        assert_eq!(left, ["other-10", "rci-shm-probe-11", "rci-shm-probe-x"]);
    }

    #[test]
    fn a_probe_leaves_no_file_behind() {
        let dir = tempfile::tempdir().unwrap();
        probe(dir.path()).unwrap();
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        let missing = dir.path().join("gone");
        let e = probe(&missing).unwrap_err();
        assert!(e.contains("is not writable"), "{e}");
    }
}
