//! The shard spool on disk: one chunk file ([`rci_proto::chunk::write_chunk_file`]) per shard
//! under `<spool>/<job_id>/`, written atomically, read back whole, released with the job.

use std::path::{Path, PathBuf};

use rci_core::TrajectoryBatch;
use rci_proto::FieldError;
use rci_proto::chunk::Assembler;
use tonic::Status;

pub(crate) fn shard_path(spool: &Path, job_id: &str, shard_id: u32) -> PathBuf {
    spool.join(job_id).join(format!("shard-{shard_id:06}.pb"))
}

pub(crate) use rci_proto::chunk::{read_chunk_file as read_spool, write_chunk_file as write_spool};

/// Remove a job's spool directory; (shard files, bytes) it held. A missing one is nothing.
pub(crate) fn release(dir: &Path) -> std::io::Result<(u32, u64)> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok((0, 0)),
        Err(e) => return Err(e),
    };
    let (mut shards, mut bytes) = (0u32, 0u64);
    for entry in entries {
        let entry = entry?;
        bytes += entry.metadata()?.len();
        if entry.file_name().to_string_lossy().starts_with("shard-") {
            shards += 1;
        }
    }
    std::fs::remove_dir_all(dir)?;
    Ok((shards, bytes))
}

/// The job's spooled shards 0..shards as one batch, in shard (= episode-id) order. Missing
/// shards fail with [`rci_service::missing_shards_status`] (FAILED_PRECONDITION whose
/// details list them), so the coordinator can re-issue exactly those.
pub(crate) fn load_job(spool: &Path, job_id: &str, shards: u32) -> Result<TrajectoryBatch, Status> {
    if shards == 0 {
        return Err(Status::from(FieldError::new(
            "header.shards",
            "must be positive for a spooled job",
        )));
    }
    let missing: Vec<u32> = (0..shards)
        .filter(|&s| !shard_path(spool, job_id, s).exists())
        .collect();
    if !missing.is_empty() {
        return Err(rci_service::missing_shards_status(&missing));
    }
    let mut asm = Assembler::new();
    for s in 0..shards {
        let chunks = read_spool(&shard_path(spool, job_id, s))
            .map_err(|e| Status::internal(format!("reading shard {s}: {e}")))?;
        for c in chunks {
            asm.push(c)
                .map_err(|e| Status::internal(format!("spooled shard {s}: {e}")))?;
        }
    }
    asm.finish()
        .map_err(|e| Status::internal(e.to_string()))?
        .ok_or_else(|| Status::internal("no spooled data"))
}
