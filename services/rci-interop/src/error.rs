//! The one error type of this crate.

use std::path::PathBuf;

/// What can go wrong exporting or importing. Every variant names the file; messages say
/// what is wrong, without a trailing period.
#[derive(Debug, thiserror::Error)]
pub enum InteropError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{} already exists: refusing to overwrite it (remove it or choose another path)", path.display())]
    Exists { path: PathBuf },

    #[error("{}: HDF5: {reason}", path.display())]
    Hdf5 { path: PathBuf, reason: String },

    #[error("{}: Arrow: {reason}", path.display())]
    Arrow { path: PathBuf, reason: String },

    #[error("{}: key `{key}` is missing (a DSRL file has observations, next_observations, actions, rewards, costs, terminals and timeouts)", path.display())]
    MissingKey { path: PathBuf, key: &'static str },

    #[error("{}: key `{key}` {problem}", path.display())]
    BadKey {
        path: PathBuf,
        key: &'static str,
        problem: String,
    },

    #[error("{}: the dataset is empty: there is nothing to export", path.display())]
    Empty { path: PathBuf },

    #[error("{}: {reason}", path.display())]
    Invalid { path: PathBuf, reason: String },
}

impl InteropError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn hdf5(path: &std::path::Path, e: impl std::fmt::Display) -> Self {
        Self::Hdf5 {
            path: path.to_path_buf(),
            reason: e.to_string(),
        }
    }

    pub(crate) fn arrow(path: &std::path::Path, e: impl std::fmt::Display) -> Self {
        Self::Arrow {
            path: path.to_path_buf(),
            reason: e.to_string(),
        }
    }
}
