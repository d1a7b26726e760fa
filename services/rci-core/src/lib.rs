//! RCI domain core. Depends on neither tch nor tokio nor any I/O format.
//!
//! * [`batch`]: [`TrajectoryBatch`], the columnar set of labeled trajectories every other
//!   crate passes around (one row per kept step, episodes contiguous).
//! * [`columns`]: the batch's per-step columns described once ([`STEP_COLUMNS`]), for the
//!   formats that carry a batch.
//! * [`labeler`]: stop feedback (first unsafe index t*, truncation) and its noise model.
//! * [`stats`]: dataset statistics (unsafe share, t* distribution, returns).
//! * [`seed`]: how per-episode seeds derive from a run seed, so a dataset is a pure function
//!   of (config, seed, episode ids) whatever the number of workers.

pub mod batch;
pub mod columns;
pub mod labeler;
pub mod seed;
pub mod stats;

pub use batch::{
    BatchError, Episode, EpisodeMeta, RawEpisode, STEP_COLUMNS, TrajectoryBatch, row_bytes,
};
pub use columns::{ColumnRef, ColumnSpec, ColumnType, Width};
pub use labeler::{Label, LabelNoise, StopLabeler};
pub use stats::{DatasetStats, StatsBuilder};
