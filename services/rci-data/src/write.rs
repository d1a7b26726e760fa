//! Atomic dataset writer.

use std::collections::HashMap;
use std::fs::{self, File, OpenOptions};
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use arrow_array::{
    ArrayRef, BooleanArray, DictionaryArray, FixedSizeListArray, Float32Array, Int32Array,
    StringArray, UInt32Array, UInt64Array,
};
use arrow_buffer::{BooleanBuffer, NullBuffer, ScalarBuffer};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_writer::{ArrowColumnChunk, ArrowColumnWriter, compute_leaves};
use parquet::basic::Compression;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;
use rci_core::{ColumnRef, ColumnSpec, TrajectoryBatch};

use crate::checksum::{ALGORITHM, CHECKSUMS_KEY, Checksums, Hashing};
use crate::error::DataError;
use crate::meta::{DatasetMeta, META_KEY, STATS_KEY, format_version_for};
use crate::schema::{self, arrow_schema};

/// Rows per Parquet row group (and per Arrow record batch written).
pub const ROW_GROUP_ROWS: usize = 64 * 1024;
/// Bytes of steps a [`DatasetWriter`] gathers into one row group ([`WriteOptions::row_group_bytes`]).
pub const ROW_GROUP_BYTES: usize = 32 << 20;

/// What [`write_dataset`] wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriteReport {
    /// Size of the final file.
    pub bytes: u64,
    pub rows: u64,
    pub episodes: u64,
    pub row_groups: u64,
}

/// Knobs of the writer; [`Default`] is what [`write_dataset`] uses: snappy, 64k-row row
/// groups, all cores. On the highway-shaped benchmark (1M steps, 2 cores) snappy read 1.6x
/// faster than zstd level 1 and wrote 1.15x faster, for a file 9% larger (255 vs 233 MB);
/// datasets are read far more often than written, so snappy is the default. Readers
/// accept any codec.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WriteOptions {
    pub compression: Compression,
    pub row_group_rows: usize,
    /// A [`DatasetWriter`] gathers appended batches until they hold this many bytes of steps
    /// (or `row_group_rows` rows) and writes them as one row group, so that many small
    /// appends (a label request's windows, a job's chunks) make few row groups: the footer's
    /// metadata grows with row groups, and the memory the writer holds stays within this.
    pub row_group_bytes: usize,
    /// Threads encoding the columns of a row group; 0 = available parallelism (max 8).
    pub threads: usize,
}

impl Default for WriteOptions {
    fn default() -> Self {
        Self {
            compression: Compression::SNAPPY,
            row_group_rows: ROW_GROUP_ROWS,
            row_group_bytes: ROW_GROUP_BYTES,
            threads: 0,
        }
    }
}

/// Write `batch` with `meta` to `path` atomically (see [`write_dataset_with`]).
pub fn write_dataset(
    path: &Path,
    batch: &TrajectoryBatch,
    meta: &DatasetMeta,
) -> Result<WriteReport, DataError> {
    write_dataset_with(path, batch, meta, &WriteOptions::default())
}

/// Write `batch` with `meta` to `path`.
///
/// The batch is validated (and its episode ids checked unique) and `meta` checked against
/// it first; nothing touches the disk if either fails. Then it is one [`DatasetWriter`]
/// given the whole batch: atomic, as that is.
pub fn write_dataset_with(
    path: &Path,
    batch: &TrajectoryBatch,
    meta: &DatasetMeta,
    options: &WriteOptions,
) -> Result<WriteReport, DataError> {
    batch.validate().map_err(|source| DataError::Invalid {
        path: path.to_path_buf(),
        source,
    })?;
    check_meta(path, batch, meta)?;
    let mut w = DatasetWriter::create(path, batch.obs_dim, batch.act_dim, options)?;
    w.append_as(batch, Gather::No)?;
    w.finish(meta)
}

type FileWriter = parquet::file::writer::SerializedFileWriter<Hashing<BufWriter<File>>>;

/// Whether an append may be gathered with others into one row group.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Gather {
    Yes,
    No,
}

/// A dataset written in parts, for data that does not fit in memory at once: [`append`]
/// batches (each validated, episode ids unique across all of them), then [`finish`] with
/// the metadata. Memory is one appended batch, the appends not yet written (less than
/// [`WriteOptions::row_group_bytes`]), the footer's metadata (a few column chunks per row
/// group, whatever the width: wide vectors are one list column) and a few numbers per
/// episode (for the statistics and the id check).
///
/// The file is written to `.<name>.tmp-<pid>-<nanos>` in the same directory, fsynced,
/// renamed over `path`, and the directory fsynced: a crash never leaves a partial file at
/// `path`, and a dataset already there stays intact unless `finish` succeeds. The
/// temporary file is removed on any error and when the writer is dropped unfinished.
///
/// The metadata and statistics are only known at the end, so the footer gets them then:
/// the Parquet key-value pairs, and the Arrow schema (`ARROW:schema`) with them in its
/// metadata, which is where pyarrow's `schema.metadata` reads them from.
///
/// [`append`]: DatasetWriter::append
/// [`finish`]: DatasetWriter::finish
pub struct DatasetWriter {
    path: PathBuf,
    dir: PathBuf,
    tmp: PathBuf,
    guard: TempGuard,
    schema: Arc<Schema>,
    dims: (usize, usize),
    options: WriteOptions,
    workers: usize,
    file_writer: FileWriter,
    factory: parquet::arrow::arrow_writer::ArrowRowGroupWriterFactory,
    ranges: Vec<crate::checksum::ByteRange>,
    row_groups: u64,
    rows: u64,
    ids: std::collections::HashSet<u64>,
    stats: rci_core::StatsBuilder,
    /// Appended episodes not yet written, fewer than a row group's worth.
    pending: Option<TrajectoryBatch>,
}

impl std::fmt::Debug for DatasetWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatasetWriter")
            .field("path", &self.path)
            .field("rows", &self.rows)
            .field("episodes", &self.ids.len())
            .field("row_groups", &self.row_groups)
            .finish_non_exhaustive()
    }
}

impl DatasetWriter {
    /// Start a dataset of these dimensions at `path` (nothing is at `path` until `finish`).
    pub fn create(
        path: &Path,
        obs_dim: usize,
        act_dim: usize,
        options: &WriteOptions,
    ) -> Result<Self, DataError> {
        let file_name = path.file_name().ok_or_else(|| {
            DataError::io(
                path,
                std::io::Error::new(std::io::ErrorKind::InvalidInput, "path has no file name"),
            )
        })?;
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let nanos = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let tmp = dir.join(format!(
            ".{}.tmp-{}-{}",
            file_name.to_string_lossy(),
            std::process::id(),
            nanos
        ));
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
            .map_err(|e| DataError::io(&tmp, e))?;
        let guard = TempGuard {
            path: Some(tmp.clone()),
        };
        let schema = Arc::new(arrow_schema(obs_dim, act_dim));
        let props = writer_properties(options, (obs_dim, act_dim));
        let pq = |source| DataError::Parquet {
            path: path.to_path_buf(),
            source,
        };
        // ArrowWriter's lower-level halves let the columns of a row group be encoded and
        // compressed on several threads; its `ARROW:schema` waits for `finish` (above).
        let writer = ArrowWriter::try_new_with_options(
            Hashing::new(BufWriter::with_capacity(1 << 20, file)),
            schema.clone(),
            parquet::arrow::arrow_writer::ArrowWriterOptions::new()
                .with_properties(props)
                .with_skip_arrow_metadata(true),
        )
        .map_err(pq)?;
        let (file_writer, factory) = writer.into_serialized_writer().map_err(pq)?;
        Ok(Self {
            path: path.to_path_buf(),
            dir,
            tmp,
            guard,
            schema,
            dims: (obs_dim, act_dim),
            options: *options,
            workers: worker_count(options.threads),
            file_writer,
            factory,
            ranges: Vec::new(),
            row_groups: 0,
            rows: 0,
            ids: std::collections::HashSet::new(),
            stats: rci_core::StatsBuilder::default(),
            pending: None,
        })
    }

    /// Append a batch's episodes (validated; same dimensions; ids not seen before). Batches
    /// smaller than a row group are gathered ([`WriteOptions::row_group_bytes`]).
    pub fn append(&mut self, batch: &TrajectoryBatch) -> Result<(), DataError> {
        self.append_as(batch, Gather::Yes)
    }

    fn append_as(&mut self, batch: &TrajectoryBatch, gather: Gather) -> Result<(), DataError> {
        batch.validate().map_err(|source| DataError::Invalid {
            path: self.path.clone(),
            source,
        })?;
        let dims = self.dims;
        if (batch.obs_dim, batch.act_dim) != dims {
            return Err(DataError::MetaMismatch {
                path: self.path.clone(),
                problem: format!(
                    "the dataset has obs/act dims {}/{}, the batch {}/{}",
                    dims.0, dims.1, batch.obs_dim, batch.act_dim
                ),
            });
        }
        if let Some(e) = batch
            .episodes
            .iter()
            .find(|e| self.ids.contains(&e.episode_id))
        {
            return Err(DataError::DuplicateEpisode {
                path: self.path.clone(),
                episode_id: e.episode_id,
            });
        }
        check_unique(&self.path, batch)?;
        self.ids.extend(batch.episodes.iter().map(|e| e.episode_id));
        self.stats.add(batch);
        self.rows += batch.len() as u64;
        let full = |b: &TrajectoryBatch, o: &WriteOptions| {
            b.len() * rci_core::row_bytes(b.obs_dim, b.act_dim) >= o.row_group_bytes
                || b.len() >= o.row_group_rows
        };
        match self.pending.as_mut() {
            // a batch of a row group's worth or more goes straight to the file, uncopied
            None if gather == Gather::No || full(batch, &self.options) => {
                return self.write_rows(batch);
            }
            None => self.pending = Some(batch.clone()),
            Some(p) => p.extend(batch).map_err(|source| DataError::Invalid {
                path: self.path.clone(),
                source,
            })?,
        }
        if self
            .pending
            .as_ref()
            .is_some_and(|p| full(p, &self.options))
        {
            let p = self.pending.take().expect("checked above");
            self.write_rows(&p)?;
        }
        Ok(())
    }

    /// Encode `batch` as row groups of at most `row_group_rows` rows and write them.
    fn write_rows(&mut self, batch: &TrajectoryBatch) -> Result<(), DataError> {
        let path = self.path.clone();
        let pq = |source| DataError::Parquet {
            path: path.clone(),
            source,
        };
        let policies = PolicyDict::new(batch);
        let rows = batch.len();
        let step = self.options.row_group_rows.max(1);
        let mut start = 0;
        while start < rows {
            let end = (start + step).min(rows);
            let columns = columns(batch, &policies, start, end);
            let writers = self
                .factory
                .create_column_writers(self.row_groups as usize)
                .map_err(pq)?;
            let chunks =
                encode_parallel(&self.schema, columns, writers, self.workers).map_err(pq)?;
            let mut rg = self.file_writer.next_row_group().map_err(pq)?;
            for chunk in chunks {
                chunk.append_to_row_group(&mut rg).map_err(pq)?;
            }
            rg.close().map_err(pq)?;
            // every byte of the row group down to the hashing writer, so the range ends with it
            self.file_writer
                .flush()
                .map_err(|e| DataError::io(&self.tmp, e))?;
            self.ranges.push(self.file_writer.inner_mut().cut());
            self.row_groups += 1;
            start = end;
        }
        Ok(())
    }

    /// Episodes appended so far.
    pub fn episodes(&self) -> u64 {
        self.ids.len() as u64
    }

    /// Write the footer with `meta` (checked against what was appended) and the statistics,
    /// fsync, and rename the file into place.
    pub fn finish(mut self, meta: &DatasetMeta) -> Result<WriteReport, DataError> {
        if let Some(p) = self.pending.take() {
            self.write_rows(&p)?;
        }
        let path = self.path.clone();
        let mismatch = |problem: String| DataError::MetaMismatch {
            path: path.clone(),
            problem,
        };
        let want = format_version_for(self.dims.0, self.dims.1);
        if meta.format_version != want {
            return Err(mismatch(format!(
                "format_version is {}, this build writes {want} for these dimensions",
                meta.format_version
            )));
        }
        let dims = self.dims;
        if (meta.obs_dim, meta.act_dim) != dims {
            return Err(mismatch(format!(
                "meta says obs/act dims {}/{}, the dataset has {}/{}",
                meta.obs_dim, meta.act_dim, dims.0, dims.1
            )));
        }
        if meta.episodes != self.episodes() {
            return Err(mismatch(format!(
                "meta says {} episodes, the dataset has {}",
                meta.episodes,
                self.episodes()
            )));
        }
        let bad = |key: &'static str, e: serde_json::Error| DataError::BadMetadata {
            path: path.clone(),
            key,
            reason: e.to_string(),
        };
        let meta_json = serde_json::to_string(meta).map_err(|e| bad(META_KEY, e))?;
        let stats_json =
            serde_json::to_string(&self.stats.finish()).map_err(|e| bad(STATS_KEY, e))?;
        self.file_writer
            .flush()
            .map_err(|e| DataError::io(&self.tmp, e))?;
        if self.ranges.is_empty() {
            // no row groups: the range holds the leading magic alone
            self.ranges.push(self.file_writer.inner_mut().cut());
        }
        debug_assert_eq!(
            self.file_writer.inner().position(),
            self.file_writer.bytes_written() as u64
        );
        let sums = Checksums {
            algorithm: ALGORITHM.to_string(),
            ranges: std::mem::take(&mut self.ranges),
        };
        let sums_json = serde_json::to_string(&sums).map_err(|e| bad(CHECKSUMS_KEY, e))?;
        // the JSON goes in the Parquet key-value metadata (what every reader sees) and in the
        // Arrow schema's metadata (what pyarrow's `table.schema.metadata` shows)
        let with_meta = self.schema.as_ref().clone().with_metadata(
            [
                (META_KEY.to_string(), meta_json.clone()),
                (STATS_KEY.to_string(), stats_json.clone()),
            ]
            .into(),
        );
        for (k, v) in [
            (META_KEY.to_string(), meta_json),
            (STATS_KEY.to_string(), stats_json),
            (
                parquet::arrow::ARROW_SCHEMA_META_KEY.to_string(),
                parquet::arrow::encode_arrow_schema(&with_meta),
            ),
            (CHECKSUMS_KEY.to_string(), sums_json),
        ] {
            self.file_writer
                .append_key_value_metadata(KeyValue::new(k, v));
        }
        let tmp = self.tmp.clone();
        let buf = self
            .file_writer
            .into_inner()
            .map_err(|source| DataError::Parquet {
                path: path.clone(),
                source,
            })?
            .into_inner();
        let file = buf
            .into_inner()
            .map_err(|e| DataError::io(&tmp, e.into_error()))?;
        file.sync_all().map_err(|e| DataError::io(&tmp, e))?;
        let bytes = file.metadata().map_err(|e| DataError::io(&tmp, e))?.len();
        drop(file);

        fs::rename(&tmp, &path).map_err(|e| DataError::io(&path, e))?;
        self.guard.path = None;
        // Make the rename durable. Some platforms cannot open or fsync a directory; the data
        // is already safe in that case, so only a real failure of the fsync itself is reported.
        if let Ok(d) = File::open(&self.dir) {
            d.sync_all().map_err(|e| DataError::io(&self.dir, e))?;
        }
        Ok(WriteReport {
            bytes,
            rows: self.rows,
            episodes: self.ids.len() as u64,
            row_groups: self.row_groups,
        })
    }
}

fn check_unique(path: &Path, batch: &TrajectoryBatch) -> Result<(), DataError> {
    let mut seen = std::collections::HashSet::with_capacity(batch.num_episodes());
    match batch.episodes.iter().find(|e| !seen.insert(e.episode_id)) {
        Some(e) => Err(DataError::DuplicateEpisode {
            path: path.to_path_buf(),
            episode_id: e.episode_id,
        }),
        None => Ok(()),
    }
}

/// Removes the temporary file unless disarmed.
struct TempGuard {
    path: Option<PathBuf>,
}

impl Drop for TempGuard {
    fn drop(&mut self) {
        if let Some(p) = self.path.take() {
            let _ = fs::remove_file(p);
        }
    }
}

fn check_meta(path: &Path, batch: &TrajectoryBatch, meta: &DatasetMeta) -> Result<(), DataError> {
    let mismatch = |problem: String| {
        Err(DataError::MetaMismatch {
            path: path.to_path_buf(),
            problem,
        })
    };
    let want = format_version_for(batch.obs_dim, batch.act_dim);
    if meta.format_version != want {
        return mismatch(format!(
            "format_version is {}, this build writes {want} for these dimensions",
            meta.format_version
        ));
    }
    if (meta.obs_dim, meta.act_dim) != (batch.obs_dim, batch.act_dim) {
        return mismatch(format!(
            "meta says obs/act dims {}/{}, the batch has {}/{}",
            meta.obs_dim, meta.act_dim, batch.obs_dim, batch.act_dim
        ));
    }
    check_unique(path, batch)?;
    if meta.episodes != batch.num_episodes() as u64 {
        return mismatch(format!(
            "meta says {} episodes, the batch has {}",
            meta.episodes,
            batch.num_episodes()
        ));
    }
    Ok(())
}

fn writer_properties(
    options: &WriteOptions,
    (obs_dim, act_dim): (usize, usize),
) -> WriterProperties {
    let mut b = WriterProperties::builder()
        .set_compression(options.compression)
        .set_max_row_group_size(options.row_group_rows.max(1))
        // floats (and the vectors) are stored PLAIN: dictionaries do not pay for noisy data
        .set_dictionary_enabled(false)
        .set_statistics_enabled(EnabledStatistics::Chunk)
        .set_created_by(format!(
            "{} ({})",
            crate::meta::created_by(),
            parquet::file::properties::DEFAULT_CREATED_BY
        ));
    // few distinct values per row group: dictionary + RLE makes them nearly free
    for col in [
        schema::EPISODE_ID,
        schema::STEP,
        schema::POLICY,
        schema::EPISODE_LABEL,
        schema::RAW_LEN,
        schema::TRUE_FIRST_UNSAFE,
        schema::STOP_INDEX,
    ] {
        b = b.set_column_dictionary_enabled(ColumnPath::from(col), true);
    }
    // min/max of each observation feature is of no use to a query; skip computing it
    for (prefix, dim) in [
        (schema::OBS_PREFIX, obs_dim),
        (schema::NEXT_OBS_PREFIX, obs_dim),
        (schema::ACT_PREFIX, act_dim),
    ] {
        if let schema::VectorLayout::Columns(names) = schema::VectorLayout::of(prefix, dim) {
            for name in names {
                b = b
                    .set_column_statistics_enabled(ColumnPath::from(name), EnabledStatistics::None);
            }
        }
    }
    b.build()
}

/// Sorted distinct policy names and each episode's index among them.
struct PolicyDict {
    values: ArrayRef,
    key_of_episode: Vec<i32>,
}

impl PolicyDict {
    fn new(batch: &TrajectoryBatch) -> Self {
        let mut names: Vec<&str> = batch.episodes.iter().map(|e| e.policy.as_str()).collect();
        names.sort_unstable();
        names.dedup();
        let key_of_episode = batch
            .episodes
            .iter()
            .map(|e| names.binary_search(&e.policy.as_str()).unwrap_or(0) as i32)
            .collect();
        Self {
            values: Arc::new(StringArray::from(names)),
            key_of_episode,
        }
    }
}

/// Threads to use: `requested`, or (0) the available parallelism, at most 8.
pub(crate) fn worker_count(requested: usize) -> usize {
    if requested > 0 {
        return requested;
    }
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .clamp(1, 8)
}

/// Encode and compress the columns of one row group on `workers` threads (column `i` goes
/// to worker `i % workers`); the chunks come back in column order.
fn encode_parallel(
    schema: &Schema,
    columns: Vec<ArrayRef>,
    writers: Vec<ArrowColumnWriter>,
    workers: usize,
) -> parquet::errors::Result<Vec<ArrowColumnChunk>> {
    let mut jobs: Vec<Vec<(usize, ArrayRef, ArrowColumnWriter)>> =
        (0..workers).map(|_| Vec::new()).collect();
    for (i, (column, writer)) in columns.into_iter().zip(writers).enumerate() {
        jobs[i % workers].push((i, column, writer));
    }
    let encode = |job: Vec<(usize, ArrayRef, ArrowColumnWriter)>| {
        job.into_iter()
            .map(|(i, column, mut writer)| {
                for leaf in compute_leaves(schema.field(i), &column)? {
                    writer.write(&leaf)?;
                }
                Ok((i, writer.close()?))
            })
            .collect::<parquet::errors::Result<Vec<_>>>()
    };
    let mut done: Vec<(usize, ArrowColumnChunk)> = Vec::with_capacity(schema.fields().len());
    if workers == 1 {
        for job in jobs {
            done.extend(encode(job)?);
        }
    } else {
        let results: Vec<_> = std::thread::scope(|s| {
            let handles: Vec<_> = jobs
                .into_iter()
                .map(|job| s.spawn(|| encode(job)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("an encoder thread panicked"))
                .collect()
        });
        for r in results {
            done.extend(r?);
        }
    }
    done.sort_unstable_by_key(|(i, _)| *i);
    Ok(done.into_iter().map(|(_, c)| c).collect())
}

fn floats(values: Vec<f32>) -> ArrayRef {
    Arc::new(Float32Array::new(ScalarBuffer::from(values), None))
}

/// Split row-major `rows x dim` values into `dim` column arrays, a cache-sized block of
/// rows at a time.
fn transpose(values: &[f32], dim: usize) -> impl Iterator<Item = ArrayRef> {
    const BLOCK: usize = 1024;
    let m = values.len() / dim;
    let mut cols: Vec<Vec<f32>> = (0..dim).map(|_| vec![0.0; m]).collect();
    for (b, block) in values.chunks(BLOCK * dim).enumerate() {
        let base = b * BLOCK;
        let rows = block.len() / dim;
        for (j, col) in cols.iter_mut().enumerate() {
            let dst = &mut col[base..base + rows];
            for (i, v) in dst.iter_mut().enumerate() {
                *v = block[i * dim + j];
            }
        }
    }
    cols.into_iter().map(floats)
}

fn bools(values: &[bool]) -> ArrayRef {
    Arc::new(BooleanArray::new(
        BooleanBuffer::collect_bool(values.len(), |i| values[i]),
        None,
    ))
}

/// Rows `start..end` of `batch` as the columns of the file schema, in order.
fn columns(
    batch: &TrajectoryBatch,
    policies: &PolicyDict,
    start: usize,
    end: usize,
) -> Vec<ArrayRef> {
    let n = end - start;
    let (od, ad) = (batch.obs_dim, batch.act_dim);
    let mut episode_id = Vec::with_capacity(n);
    let mut policy = Vec::with_capacity(n);
    let mut label = Vec::with_capacity(n);
    let mut raw_len = Vec::with_capacity(n);
    let mut tfu = Vec::with_capacity(n);
    let mut tfu_valid = Vec::with_capacity(n);
    let mut stop = Vec::with_capacity(n);
    let mut stop_valid = Vec::with_capacity(n);
    // first episode overlapping `start`
    let mut e = batch.episode_starts.partition_point(|&s| s <= start) - 1;
    let mut row = start;
    while row < end {
        let ep_end = batch.episode_starts[e + 1].min(end);
        let k = ep_end - row;
        let m = &batch.episodes[e];
        episode_id.extend(std::iter::repeat_n(m.episode_id, k));
        policy.extend(std::iter::repeat_n(policies.key_of_episode[e], k));
        label.extend(std::iter::repeat_n(m.label(), k));
        raw_len.extend(std::iter::repeat_n(m.raw_len, k));
        tfu.extend(std::iter::repeat_n(m.true_first_unsafe.unwrap_or(0), k));
        tfu_valid.extend(std::iter::repeat_n(m.true_first_unsafe.is_some(), k));
        stop.extend(std::iter::repeat_n(m.stop_index.unwrap_or(0), k));
        stop_valid.extend(std::iter::repeat_n(m.stop_index.is_some(), k));
        row = ep_end;
        e += 1;
    }
    let nullable = |values: Vec<u32>, valid: Vec<bool>| -> ArrayRef {
        let nulls = NullBuffer::from(valid);
        let nulls = (nulls.null_count() > 0).then_some(nulls);
        Arc::new(UInt32Array::new(ScalarBuffer::from(values), nulls))
    };
    let mut per_episode: HashMap<&str, ArrayRef> = HashMap::from([
        (
            schema::EPISODE_ID,
            Arc::new(UInt64Array::from(episode_id)) as ArrayRef,
        ),
        (
            schema::POLICY,
            Arc::new(DictionaryArray::new(
                Int32Array::from(policy),
                policies.values.clone(),
            )),
        ),
        (schema::EPISODE_LABEL, floats(label)),
        (schema::RAW_LEN, Arc::new(UInt32Array::from(raw_len))),
        (schema::TRUE_FIRST_UNSAFE, nullable(tfu, tfu_valid)),
        (schema::STOP_INDEX, nullable(stop, stop_valid)),
    ]);
    let step_columns = batch.columns();
    let rows_of = |spec: &ColumnSpec| {
        let (_, c) = step_columns
            .iter()
            .find(|(s, _)| s.name == spec.name)
            .expect("the file's columns are the table's");
        let w = spec.width.of(od, ad);
        c.slice(start * w..end * w)
    };
    // in schema order: the scalar columns, then each vector as one column per component
    let mut columns: Vec<ArrayRef> = schema::scalar_columns()
        .into_iter()
        .map(|c| match c.step_column {
            Some(spec) => match rows_of(spec) {
                ColumnRef::F32(v) => floats(v.to_vec()),
                ColumnRef::U32(v) => Arc::new(UInt32Array::from(v.to_vec())) as ArrayRef,
                ColumnRef::Bool(v) => bools(v),
            },
            None => per_episode
                .remove(c.name)
                .expect("every per-episode column is built above"),
        })
        .collect();
    for (spec, _) in schema::vector_columns_of_table() {
        let ColumnRef::F32(values) = rows_of(spec) else {
            unreachable!("vector columns are float")
        };
        let dim = spec.width.of(od, ad);
        if schema::is_wide(dim) {
            let list = FixedSizeListArray::new(
                Arc::new(Field::new("item", DataType::Float32, false)),
                dim as i32,
                Arc::new(Float32Array::from(values.to_vec())),
                None,
            );
            columns.push(Arc::new(list));
        } else {
            columns.extend(transpose(values, dim));
        }
    }
    columns
}
