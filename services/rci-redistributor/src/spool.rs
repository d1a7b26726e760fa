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

/// Names under the spool root that are not job directories.
pub(crate) const MODELS: &str = "models";
pub(crate) const RELEASED: &str = "released";

/// The marker that a job was released (finished, failed or cancelled): a shard an actor was
/// still uploading when the job ended lands after the release, finds it and is deleted, so
/// a cancel leaves nothing behind. Written before the job's directory is removed.
pub(crate) fn tombstone(spool: &Path, job_id: &str) -> PathBuf {
    spool.join(RELEASED).join(job_id)
}

pub(crate) fn write_tombstone(spool: &Path, job_id: &str) -> std::io::Result<()> {
    let path = tombstone(spool, job_id);
    std::fs::create_dir_all(path.parent().expect("under the spool"))?;
    std::fs::write(path, b"")
}

/// Tombstones are kept this long: no lease outlives it, so no late shard can still come.
const TOMBSTONE_KEEP: std::time::Duration = std::time::Duration::from_secs(7 * 24 * 3600);

/// What a start-up sweep removed.
#[derive(Debug, Default, PartialEq, Eq)]
pub(crate) struct Swept {
    /// Job directories of released jobs (a crash between the tombstone and the removal, or
    /// a shard that landed after it).
    pub orphan_jobs: u32,
    /// Half-written shard files (`.<name>.tmp-<pid>`: a crash mid-write).
    pub partial_files: u32,
    pub bytes: u64,
    /// Tombstones older than [`TOMBSTONE_KEEP`].
    pub expired_tombstones: u32,
}

/// Remove what a crash or a late shard left in the spool; runs once at start-up.
pub(crate) fn sweep(spool: &Path) -> std::io::Result<Swept> {
    let mut out = Swept::default();
    let released = spool.join(RELEASED);
    if let Ok(entries) = std::fs::read_dir(&released) {
        for e in entries {
            let e = e?;
            let job = e.file_name();
            let dir = spool.join(&job);
            if dir.is_dir() {
                let (_, bytes) = release(&dir)?;
                out.orphan_jobs += 1;
                out.bytes += bytes;
            }
            let old = e
                .metadata()?
                .modified()
                .ok()
                .and_then(|m| m.elapsed().ok())
                .is_some_and(|age| age > TOMBSTONE_KEEP);
            if old {
                std::fs::remove_file(e.path())?;
                out.expired_tombstones += 1;
            }
        }
    }
    for e in std::fs::read_dir(spool)? {
        let e = e?;
        let name = e.file_name();
        if !e.file_type()?.is_dir() || name == RELEASED {
            continue;
        }
        for f in std::fs::read_dir(e.path())? {
            let f = f?;
            let name = f.file_name();
            let name = name.to_string_lossy();
            if name.starts_with('.') && name.contains(".tmp-") {
                out.bytes += f.metadata()?.len();
                std::fs::remove_file(f.path())?;
                out.partial_files += 1;
            }
        }
    }
    Ok(out)
}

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

/// An error unless every one of the job's shards 0..shards is spooled: missing shards fail
/// with [`rci_service::missing_shards_status`] (FAILED_PRECONDITION whose details list
/// them), so the coordinator can re-issue exactly those.
pub(crate) fn check_shards(spool: &Path, job_id: &str, shards: u32) -> Result<(), Status> {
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
    Ok(())
}

/// Spooled shard `s` of a job as a batch (`None`: it holds no episode).
pub(crate) fn load_shard(
    spool: &Path,
    job_id: &str,
    s: u32,
) -> Result<Option<TrajectoryBatch>, Status> {
    let chunks = read_spool(&shard_path(spool, job_id, s))
        .map_err(|e| Status::internal(format!("reading shard {s}: {e}")))?;
    let mut asm = Assembler::new();
    for c in chunks {
        asm.push(c)
            .map_err(|e| Status::internal(format!("spooled shard {s}: {e}")))?;
    }
    asm.finish()
        .map_err(|e| Status::internal(format!("spooled shard {s}: {e}")))
}

/// The job's spooled shards 0..shards as one batch, in shard (= episode-id) order (see
/// [`check_shards`] for missing ones).
pub(crate) fn load_job(spool: &Path, job_id: &str, shards: u32) -> Result<TrajectoryBatch, Status> {
    check_shards(spool, job_id, shards)?;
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
