//! Writes that never leave a half-written export at the target path: everything goes to a
//! hidden sibling first, is fsynced, and is renamed into place. An existing target is never
//! replaced, so an export cannot destroy data already stored.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::InteropError;

/// A hidden sibling of `target` unique to this process and moment.
pub(crate) fn temp_sibling(target: &Path) -> PathBuf {
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "export".into());
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    target.with_file_name(format!(".{name}.tmp-{}-{nanos}", std::process::id()))
}

/// Refuse an empty or invalid batch and an existing target, and make sure the target's
/// directory exists: everything an export checks before it writes a byte.
pub(crate) fn prepare(
    batch: &rci_core::TrajectoryBatch,
    target: &Path,
) -> Result<(), InteropError> {
    if batch.is_empty() {
        return Err(InteropError::Empty {
            path: target.to_path_buf(),
        });
    }
    batch.validate().map_err(|e| InteropError::Invalid {
        path: target.to_path_buf(),
        reason: e.to_string(),
    })?;
    if target.exists() {
        return Err(InteropError::Exists {
            path: target.to_path_buf(),
        });
    }
    if let Some(dir) = parent(target) {
        fs::create_dir_all(dir).map_err(|e| InteropError::io(dir, e))?;
    }
    Ok(())
}

fn parent(p: &Path) -> Option<&Path> {
    p.parent().filter(|d| !d.as_os_str().is_empty())
}

/// Write `bytes` to a new file at `path` and fsync it.
pub(crate) fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), InteropError> {
    let mut f = fs::File::create(path).map_err(|e| InteropError::io(path, e))?;
    f.write_all(bytes).map_err(|e| InteropError::io(path, e))?;
    f.sync_all().map_err(|e| InteropError::io(path, e))
}

/// Rename `tmp` (a file or a directory) onto `target`, then fsync the directory so the
/// rename itself survives a crash. `tmp` is removed if the rename fails.
pub(crate) fn publish(tmp: &Path, target: &Path) -> Result<(), InteropError> {
    // Checked again: something may have appeared at the target since `prepare`.
    if target.exists() {
        discard(tmp);
        return Err(InteropError::Exists {
            path: target.to_path_buf(),
        });
    }
    if let Err(e) = fs::rename(tmp, target) {
        discard(tmp);
        return Err(InteropError::io(target, e));
    }
    let dir = parent(target).unwrap_or(Path::new("."));
    if let Ok(d) = fs::File::open(dir) {
        d.sync_all().map_err(|e| InteropError::io(dir, e))?;
    }
    Ok(())
}

/// Remove a temporary file or directory, ignoring errors (it is hidden and unused).
pub(crate) fn discard(tmp: &Path) {
    if tmp.is_dir() {
        let _ = fs::remove_dir_all(tmp);
    } else {
        let _ = fs::remove_file(tmp);
    }
}
