//! The one error type of this crate.

use std::path::PathBuf;

use rci_core::BatchError;

/// Everything that can go wrong writing or reading a dataset. Every variant names the file;
/// messages say what is wrong, without a trailing period.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("dataset file {} does not exist", path.display())]
    NotFound { path: PathBuf },

    #[error("{} is not a Parquet file ({reason})", path.display())]
    NotParquet { path: PathBuf, reason: String },

    #[error("{} is a truncated or corrupt Parquet file: {reason}", path.display())]
    Corrupt { path: PathBuf, reason: String },

    #[error("{} is a Parquet file but not an RCI dataset: it has no `rci.dataset` metadata key", path.display())]
    NotRciDataset { path: PathBuf },

    #[error("{}: metadata key `{key}` does not hold a valid value: {reason}", path.display())]
    BadMetadata {
        path: PathBuf,
        key: &'static str,
        reason: String,
    },

    #[error("{}: unsupported format_version {found} (this build reads versions {oldest} to {supported})", path.display())]
    UnsupportedVersion {
        path: PathBuf,
        found: u64,
        oldest: u32,
        supported: u32,
    },

    #[error("{}: schema mismatch: missing column `{column}`", path.display())]
    MissingColumn { path: PathBuf, column: String },

    #[error("{}: schema mismatch: column `{column}` has type {found}, expected {expected}", path.display())]
    ColumnType {
        path: PathBuf,
        column: String,
        expected: String,
        found: String,
    },

    #[error("{}: column `{column}` has a null value at row {row}", path.display())]
    NullValue {
        path: PathBuf,
        column: String,
        row: usize,
    },

    #[error("{}: episode {episode_id} is not contiguous: its rows reappear at row {row}", path.display())]
    NonContiguousEpisode {
        path: PathBuf,
        episode_id: u64,
        row: usize,
    },

    #[error("{}: episode id {episode_id} is used by more than one episode", path.display())]
    DuplicateEpisode { path: PathBuf, episode_id: u64 },

    #[error("{}: episode {episode_id}: per-episode column `{column}` changes within the episode at row {row}", path.display())]
    InconsistentEpisode {
        path: PathBuf,
        episode_id: u64,
        column: &'static str,
        row: usize,
    },

    #[error("{}: metadata disagrees with the data: {problem}", path.display())]
    MetaMismatch { path: PathBuf, problem: String },

    #[error("{}: invalid trajectory batch: {source}", path.display())]
    Invalid {
        path: PathBuf,
        #[source]
        source: BatchError,
    },

    #[error("I/O error on {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("Parquet error on {}: {source}", path.display())]
    Parquet {
        path: PathBuf,
        #[source]
        source: parquet::errors::ParquetError,
    },
}

impl DataError {
    /// The file the error is about.
    pub fn path(&self) -> &std::path::Path {
        match self {
            Self::NotFound { path }
            | Self::NotParquet { path, .. }
            | Self::Corrupt { path, .. }
            | Self::NotRciDataset { path }
            | Self::BadMetadata { path, .. }
            | Self::UnsupportedVersion { path, .. }
            | Self::MissingColumn { path, .. }
            | Self::ColumnType { path, .. }
            | Self::NullValue { path, .. }
            | Self::NonContiguousEpisode { path, .. }
            | Self::DuplicateEpisode { path, .. }
            | Self::InconsistentEpisode { path, .. }
            | Self::MetaMismatch { path, .. }
            | Self::Invalid { path, .. }
            | Self::Io { path, .. }
            | Self::Parquet { path, .. } => path,
        }
    }

    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}
