//! The shard spool on disk: one length-delimited protobuf file per shard under
//! `<spool>/<job_id>/`, written atomically, read back whole, released with the job.

use std::path::{Path, PathBuf};

use prost::Message;
use rci_core::TrajectoryBatch;
use rci_proto::FieldError;
use rci_proto::chunk::Assembler;
use rci_proto::v1;
use tonic::Status;

pub(crate) fn shard_path(spool: &Path, job_id: &str, shard_id: u32) -> PathBuf {
    spool.join(job_id).join(format!("shard-{shard_id:06}.pb"))
}

/// Write the chunks length-delimited to a temp file, fsync, rename: a spool file is
/// complete or absent.
pub(crate) fn write_spool(path: &Path, chunks: &[v1::TrajectoryChunk]) -> std::io::Result<u64> {
    use std::io::Write;
    let dir = path.parent().expect("spool files live in a job dir");
    std::fs::create_dir_all(dir)?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("shard"),
        std::process::id()
    ));
    let mut buf = Vec::new();
    for c in chunks {
        c.encode_length_delimited(&mut buf)
            .expect("a Vec grows as needed");
    }
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(&buf)?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)?;
    Ok(buf.len() as u64)
}

pub(crate) fn read_spool(path: &Path) -> std::io::Result<Vec<v1::TrajectoryChunk>> {
    let data = std::fs::read(path)?;
    let mut rest = &data[..];
    let mut out = Vec::new();
    while !rest.is_empty() {
        let c = v1::TrajectoryChunk::decode_length_delimited(&mut rest)
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))?;
        out.push(c);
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
