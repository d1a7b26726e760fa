//! Labeled trajectory datasets on disk: one Parquet file per dataset, one row per kept
//! step, written with arrow-rs.
//!
//! # File layout
//!
//! A dataset is a single Parquet file. Its rows are the rows of a
//! [`TrajectoryBatch`](rci_core::TrajectoryBatch) in order: episodes contiguous, steps in
//! time order. Per-episode facts ([`rci_core::EpisodeMeta`]) are repeated on each row of
//! their episode; dictionary + RLE encoding makes that nearly free on disk. Columns
//! (all non-nullable unless marked):
//!
//! | column | Arrow type | meaning |
//! |---|---|---|
//! | `episode_id` | uint64 | episode id, unique in the dataset; rows of an episode are contiguous |
//! | `step` | uint32 | step index t within the episode: 0, 1, 2, ... |
//! | `observation` | fixed_size_list<float32, obs_dim> | s_t |
//! | `next_observation` | fixed_size_list<float32, obs_dim> | s_{t+1} (for the stop step: the state the action led to) |
//! | `action` | fixed_size_list<float32, act_dim> | a_t in [-1, 1] |
//! | `reward` | float32 | r_t |
//! | `cost` | float32 | per-step cost: the labeler's sparse cost, 1 at the stop step, else 0 |
//! | `terminated` | bool | the MDP ended here (highway: crash) |
//! | `truncated` | bool | the time limit ended the episode here |
//! | `stopped` | bool | the labeler stopped the episode here (terminal for the cost only) |
//! | `gt_unsafe` | bool | simulator ground truth: unsafe step (diagnostics / Oracle only) |
//! | `policy` | dictionary<int32, utf8> | behaviour policy of the episode |
//! | `episode_label` | float32 | episodic stop label C(tau): 1 if stopped, else 0 |
//! | `raw_len` | uint32 | length of the raw rollout before the labeler cut it |
//! | `true_first_unsafe` | uint32, nullable | first ground-truth unsafe step of the raw rollout; null if none |
//! | `stop_index` | uint32, nullable | the step the labeler stopped at (t*, after noise); null for a safe episode |
//!
//! Floats and vectors are PLAIN-encoded (no dictionary); the integer, label and policy
//! columns use dictionary + RLE. Row groups hold [`ROW_GROUP_ROWS`] rows, pages are
//! zstd-compressed (level 1).
//!
//! The file's key-value metadata holds `rci.dataset`, the JSON of [`DatasetMeta`]
//! (`format_version` = [`FORMAT_VERSION`]), and `rci.stats`, the JSON of
//! [`rci_core::DatasetStats`] computed at write time. arrow-rs also stores its
//! `ARROW:schema`, so pyarrow gets the exact Arrow types back.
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
mod error;
mod meta;
mod posfile;
mod read;
pub mod schema;
mod write;

pub use bench::{BenchReport, bench_roundtrip, in_memory_bytes, synthetic_batch, try_bench_roundtrip};
pub use error::DataError;
pub use meta::{DatasetMeta, FORMAT_VERSION, META_KEY, PolicyWeight, STATS_KEY, created_by, versions};
pub use read::{read_dataset, read_meta};
pub use write::{ROW_GROUP_ROWS, WriteOptions, WriteReport, write_dataset, write_dataset_with};

/// Re-exported so callers can pick a [`WriteOptions::compression`] without depending on
/// parquet themselves.
pub use parquet::basic::{Compression, ZstdLevel};
