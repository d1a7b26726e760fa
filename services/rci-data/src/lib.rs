//! Labeled trajectory datasets on disk: one Parquet file per dataset, one row per kept
//! step, written with arrow-rs.
//!
//! # File layout
//!
//! A dataset is a single Parquet file. Its rows are the rows of a
//! [`TrajectoryBatch`](rci_core::TrajectoryBatch) in order: episodes contiguous, steps in
//! time order. Per-episode facts ([`rci_core::EpisodeMeta`]) are repeated on each row of
//! their episode; dictionary + RLE encoding makes that nearly free on disk. Vectors are
//! stored one float column per component (`obs_0 .. obs_{obs_dim-1}`, ...): plain columns
//! that pandas, polars or DuckDB read as ordinary float32 columns, that compress better
//! than interleaved lists (each feature varies smoothly on its own) and that arrow-rs
//! writes and reads about twice as fast as a `FixedSizeList` column, which needs
//! repetition levels for every value. Columns, in file order (none nullable unless marked):
//!
//! | column | Arrow type | meaning |
//! |---|---|---|
//! | `episode_id` | uint64 | episode id, unique in the dataset; the rows of an episode are contiguous |
//! | `step` | uint32 | step index t within the episode: 0, 1, 2, ... |
//! | `policy` | dictionary<int32, utf8> | behaviour policy of the episode (a pandas `category`) |
//! | `reward` | float32 | r_t |
//! | `cost` | float32 | per-step cost: the labeler's sparse cost (1 at the stop step, else 0) unless a cost method replaced it |
//! | `terminated` | bool | the MDP ended here (highway: crash) |
//! | `truncated` | bool | the time limit ended the episode here |
//! | `stopped` | bool | the labeler stopped the episode here (terminal for the cost, not the reward) |
//! | `gt_unsafe` | bool | simulator ground truth: unsafe step (labeler, diagnostics, Oracle only) |
//! | `gt_margin` | float32 | simulator ground truth: signed distance to the unsafe set in radii (+inf: nothing in range; NaN: unknown; format 2) |
//! | `episode_label` | float32 | episodic stop label C(tau): 1 if the episode was stopped, else 0 |
//! | `raw_len` | uint32 | length of the raw rollout before the labeler cut it |
//! | `true_first_unsafe` | uint32, nullable | first ground-truth unsafe step of the raw rollout; null if none |
//! | `stop_index` | uint32, nullable | step the labeler stopped at (t*, after noise); null for a safe episode |
//! | `obs_0` .. `obs_{obs_dim-1}` | float32 | s_t, one column per component |
//! | `next_obs_0` .. `next_obs_{obs_dim-1}` | float32 | s_{t+1} (at the stop step: the state the action led to) |
//! | `act_0` .. `act_{act_dim-1}` | float32 | a_t in [-1, 1] |
//!
//! A vector wider than [`schema::WIDE_VECTOR_DIM`] is one `FixedSizeList<float32>` column
//! instead (`obs`, `next_obs`, `act`; format 3), so that a writer's footer, which holds
//! every column chunk's metadata until the file is finished, stays small whatever the width.
//!
//! Floats are PLAIN-encoded (no dictionary); the id, step, label, per-episode integer and
//! policy columns use dictionary + RLE. Row groups hold at most [`ROW_GROUP_ROWS`] rows
//! (a [`DatasetWriter`] gathers small appends up to [`ROW_GROUP_BYTES`]); pages
//! are snappy-compressed (see [`WriteOptions`] for why). Min/max statistics are kept for
//! the scalar columns only.
//!
//! The file's key-value metadata holds `rci.dataset`, the JSON of [`DatasetMeta`]
//! (`format_version` = [`format_version_for`] its dimensions), and `rci.stats`, the JSON of
//! [`rci_core::DatasetStats`] computed at write time. The same two keys are in the Arrow
//! schema's metadata (inside arrow-rs's `ARROW:schema`), so pyarrow's
//! `pq.read_table(p).schema.metadata` shows them and a pyarrow rewrite keeps them.
//!
//! Corruption is an error, never silent data. The footer key `rci.checksums` holds the
//! XXH3-64 of each row group's bytes ([`Checksums`]; arrow-rs cannot write Parquet's own
//! page CRCs) and [`read_dataset`] checks them before decoding; page CRCs that another
//! writer set (pyarrow's `page_checksum_enabled`) are checked too. A file without the key
//! (from before checksums) or rewritten by another tool reads unchecked, as before.
//!
//! # API
//!
//! * [`write_dataset`]: validate, write atomically (temp file, fsync, rename, fsync dir);
//! * [`read_dataset`]: read, check schema, rebuild episodes, validate;
//! * [`read_meta`]: footer only;
//! * [`synthetic_batch`], [`bench_roundtrip`]: test data and throughput figures.
//!
//! SCHEMA.md beside Cargo.toml documents the same schema for people outside Rust.

mod bench;
mod checksum;
mod error;
mod footer_guard;
mod meta;
mod posfile;
mod read;
pub mod schema;
mod write;

pub use bench::{
    BenchReport, bench_roundtrip, in_memory_bytes, synthetic_batch, try_bench_roundtrip,
};
pub use checksum::{ByteRange, CHECKSUMS_KEY, Checksums};
pub use error::DataError;
pub use meta::{
    DatasetMeta, FORMAT_VERSION, META_KEY, PolicyWeight, STATS_KEY, created_by, format_version_for,
    versions,
};
pub use read::{read_dataset, read_meta};
pub use write::{
    DatasetWriter, ROW_GROUP_BYTES, ROW_GROUP_ROWS, WriteOptions, WriteReport, write_dataset,
    write_dataset_with,
};

/// Re-exported so callers can pick a [`WriteOptions::compression`] without depending on
/// parquet themselves.
pub use parquet::basic::{Compression, ZstdLevel};
