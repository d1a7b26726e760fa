//! Dataset reader: footer checks, schema checks, bulk column copies, episode rebuild.

use std::collections::{HashMap, HashSet};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, UInt32Type, UInt64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::{DataType, Schema};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder,
};
use parquet::file::metadata::{ParquetMetaData, ParquetMetaDataReader};
use rci_core::columns::ColumnMut;
use rci_core::{DatasetStats, EpisodeMeta, TrajectoryBatch, Width};

use crate::checksum::{self, CHECKSUMS_KEY};
use crate::error::DataError;
use crate::footer_guard;
use crate::meta::{DatasetMeta, FORMAT_VERSION, META_KEY, OLDEST_READABLE_VERSION, STATS_KEY};
use crate::posfile::PosFile;
use crate::schema;
use crate::write::worker_count;

const MAGIC: &[u8; 4] = b"PAR1";

/// Rows per decoded record batch.
const READ_BATCH_ROWS: usize = 64 * 1024;

/// Read the metadata and statistics of a dataset from its footer only (cheap: the data
/// pages are not read). Statistics are `None` when the file has no `rci.stats` key.
pub fn read_meta(path: &Path) -> Result<(DatasetMeta, Option<DatasetStats>), DataError> {
    undecodable_is_corrupt(path, || read_meta_unguarded(path))
}

/// A malformed file must be an error, not a crash: the parquet and arrow crates (57.3) can
/// panic on some (found by the fuzzer: an `unwrap` in the thrift footer decoder, an
/// unsupported integer width in the embedded Arrow schema), so a panic while decoding is
/// [`DataError::Corrupt`] with its message.
fn undecodable_is_corrupt<T>(
    path: &Path,
    f: impl FnOnce() -> Result<T, DataError>,
) -> Result<T, DataError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).unwrap_or_else(|payload| {
        let why = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        Err(DataError::Corrupt {
            path: path.to_path_buf(),
            reason: format!("the file could not be decoded (its decoder panicked: {why})"),
        })
    })
}

fn read_meta_unguarded(path: &Path) -> Result<(DatasetMeta, Option<DatasetStats>), DataError> {
    let (_, pq_meta) = open(path)?;
    let meta = dataset_meta(path, &pq_meta)?;
    let stats = match kv(&pq_meta, STATS_KEY) {
        None => None,
        Some(json) => Some(
            serde_json::from_str(json).map_err(|e| DataError::BadMetadata {
                path: path.to_path_buf(),
                key: STATS_KEY,
                reason: e.to_string(),
            })?,
        ),
    };
    Ok((meta, stats))
}

/// Read a whole dataset: the batch (validated, episodes rebuilt from the rows) and its
/// metadata. Row groups are decoded on several threads.
pub fn read_dataset(path: &Path) -> Result<(TrajectoryBatch, DatasetMeta), DataError> {
    undecodable_is_corrupt(path, || read_dataset_unguarded(path))
}

fn read_dataset_unguarded(path: &Path) -> Result<(TrajectoryBatch, DatasetMeta), DataError> {
    let (file, pq_meta) = open(path)?;
    let meta = dataset_meta(path, &pq_meta)?;
    let file_len = file.metadata().map_err(|e| DataError::io(path, e))?.len();
    // checksums bind to the bytes rci-data wrote; a rewrite by another tool (pyarrow keeps
    // the key-value metadata) has its own `created_by` and is read unchecked
    let ours = pq_meta
        .file_metadata()
        .created_by()
        .is_some_and(|c| c.starts_with(checksum::WRITER));
    // (files from before checksums have none, and read as they always did)
    if let Some(json) = kv(&pq_meta, CHECKSUMS_KEY).filter(|_| ours) {
        checksum::verify(path, &file, json, row_groups_end(path, &pq_meta)?)?;
    }
    let group_rows: Vec<usize> = pq_meta
        .row_groups()
        .iter()
        .map(|g| usize::try_from(g.num_rows()).unwrap_or(0))
        .collect();
    let total_rows: usize = group_rows
        .iter()
        .try_fold(0usize, |a, &n| a.checked_add(n))
        .unwrap_or(usize::MAX);
    let footer_rows = usize::try_from(pq_meta.file_metadata().num_rows()).unwrap_or(0);
    if footer_rows != total_rows {
        return Err(DataError::Corrupt {
            path: path.to_path_buf(),
            reason: format!("footer says {footer_rows} rows, its row groups hold {total_rows}"),
        });
    }
    let arrow_meta = ArrowReaderMetadata::try_new(Arc::new(pq_meta), ArrowReaderOptions::new())
        .map_err(|source| DataError::Parquet {
            path: path.to_path_buf(),
            source,
        })?;
    let layout = Layout::check(path, arrow_meta.schema(), &meta)?;
    let (od, ad) = (meta.obs_dim, meta.act_dim);
    // The vectors below are sized from the footer before any page is read: a footer may not
    // declare more rows than its file could hold, or a few KB could ask for gigabytes.
    // MAX_EXPANSION is far beyond any codec on real data (rci's own files are 1-2x).
    const MAX_EXPANSION: u64 = 1024;
    let declared = (total_rows as u64).saturating_mul(rci_core::row_bytes(od, ad) as u64);
    if declared > file_len.saturating_mul(MAX_EXPANSION) {
        return Err(DataError::Corrupt {
            path: path.to_path_buf(),
            reason: format!(
                "the footer declares {total_rows} rows ({declared} bytes), more than a \
                 {file_len}-byte file can hold"
            ),
        });
    }
    let reader = PosFile::new(file, file_len);

    let workers = worker_count(0).min(group_rows.len()).max(1);
    let parts = plan_parts(&group_rows, workers);

    let mut observations = vec![0f32; total_rows * od];
    let mut next_observations = vec![0f32; total_rows * od];
    let mut actions = vec![0f32; total_rows * ad];
    let results: Vec<Result<Part, DataError>> = {
        let (mut obs_rest, mut next_rest, mut act_rest) = (
            &mut observations[..],
            &mut next_observations[..],
            &mut actions[..],
        );
        let mut jobs = Vec::with_capacity(parts.len());
        for range in parts {
            let rows = range.rows;
            let (obs, r1) = std::mem::take(&mut obs_rest).split_at_mut(rows * od);
            let (next, r2) = std::mem::take(&mut next_rest).split_at_mut(rows * od);
            let (act, r3) = std::mem::take(&mut act_rest).split_at_mut(rows * ad);
            (obs_rest, next_rest, act_rest) = (r1, r2, r3);
            jobs.push((range, Vectors { obs, next, act }));
        }
        let run = |(range, out): (RowRange, Vectors<'_>)| {
            let builder = ParquetRecordBatchReaderBuilder::new_with_metadata(
                reader.clone(),
                arrow_meta.clone(),
            )
            .with_projection(ProjectionMask::roots(
                arrow_meta.parquet_schema(),
                layout.indices.iter().copied(),
            ))
            .with_row_groups(range.groups)
            .with_batch_size(READ_BATCH_ROWS);
            read_part(path, &layout, builder, range.first, range.rows, out)
        };
        if jobs.len() == 1 {
            jobs.into_iter().map(run).collect()
        } else {
            std::thread::scope(|s| {
                let handles: Vec<_> = jobs.into_iter().map(|job| s.spawn(|| run(job))).collect();
                handles
                    .into_iter()
                    .map(|h| h.join().expect("a decoder thread panicked"))
                    .collect()
            })
        }
    };
    let parts = results
        .into_iter()
        .collect::<Result<Vec<Part>, DataError>>()?;
    let batch = assemble(path, &meta, parts, observations, next_observations, actions)?;
    if batch.num_episodes() as u64 != meta.episodes {
        return Err(DataError::MetaMismatch {
            path: path.to_path_buf(),
            problem: format!(
                "meta says {} episodes, the rows hold {}",
                meta.episodes,
                batch.num_episodes()
            ),
        });
    }
    batch.validate().map_err(|source| DataError::Invalid {
        path: path.to_path_buf(),
        source,
    })?;
    // an older file is now a batch of the current shape (its missing columns unknown), so
    // writing it back writes the current version for its dimensions
    let meta = DatasetMeta {
        format_version: crate::meta::format_version_for(meta.obs_dim, meta.act_dim),
        ..meta
    };
    Ok((batch, meta))
}

/// A contiguous run of row groups and the file rows they hold: one decoder thread's share.
#[derive(Debug, Clone, PartialEq, Eq)]
struct RowRange {
    groups: Vec<usize>,
    /// File row of the first row of the first group.
    first: usize,
    rows: usize,
}

/// Split row groups (their row counts, in file order) into `workers` contiguous runs of about
/// equal rows; the last run takes what is left, so every group is in exactly one run.
fn plan_parts(group_rows: &[usize], workers: usize) -> Vec<RowRange> {
    let total: usize = group_rows.iter().sum();
    let workers = workers.max(1);
    let mut parts = Vec::with_capacity(workers);
    let (mut g, mut row) = (0, 0);
    for k in 0..workers {
        let target = total * (k + 1) / workers;
        let (first, mut groups) = (row, Vec::new());
        while g < group_rows.len() && (row < target || k + 1 == workers) {
            groups.push(g);
            row += group_rows[g];
            g += 1;
        }
        parts.push(RowRange {
            groups,
            first,
            rows: row - first,
        });
    }
    parts
}

/// Open `path`, tell missing / not Parquet / truncated apart, and parse the footer.
fn open(path: &Path) -> Result<(File, ParquetMetaData), DataError> {
    let mut file = File::open(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => DataError::NotFound {
            path: path.to_path_buf(),
        },
        _ => DataError::io(path, e),
    })?;
    let len = file.metadata().map_err(|e| DataError::io(path, e))?.len();
    let mut head = [0u8; 4];
    let got = read_up_to(&mut file, &mut head).map_err(|e| DataError::io(path, e))?;
    if got < 4 || &head != MAGIC {
        let reason = if len == 0 {
            "the file is empty".to_string()
        } else {
            "it does not start with the PAR1 magic".to_string()
        };
        return Err(DataError::NotParquet {
            path: path.to_path_buf(),
            reason,
        });
    }
    let mut tail = [0u8; 4];
    if len >= 12 {
        file.seek(SeekFrom::End(-4))
            .map_err(|e| DataError::io(path, e))?;
        read_up_to(&mut file, &mut tail).map_err(|e| DataError::io(path, e))?;
    }
    if len < 12 || &tail != MAGIC {
        return Err(DataError::Corrupt {
            path: path.to_path_buf(),
            reason: format!(
                "it does not end with the PAR1 magic after {len} bytes: the footer is missing"
            ),
        });
    }
    check_footer_thrift(path, &mut file, len)?;
    file.seek(SeekFrom::Start(0))
        .map_err(|e| DataError::io(path, e))?;
    let pq_meta = ParquetMetaDataReader::new()
        .parse_and_finish(&file)
        .map_err(|e| DataError::Corrupt {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
    Ok((file, pq_meta))
}

/// Walk the footer's Thrift before the parquet crate decodes it (see [`footer_guard`]): a
/// declared list or string larger than the footer is corrupt, not an allocation request.
fn check_footer_thrift(path: &Path, file: &mut File, len: u64) -> Result<(), DataError> {
    let corrupt = |reason: String| DataError::Corrupt {
        path: path.to_path_buf(),
        reason,
    };
    let mut footer_len = [0u8; 4];
    file.seek(SeekFrom::End(-8))
        .map_err(|e| DataError::io(path, e))?;
    read_up_to(file, &mut footer_len).map_err(|e| DataError::io(path, e))?;
    let footer_len = u64::from(u32::from_le_bytes(footer_len));
    // leading magic, footer, its length, trailing magic
    if footer_len + 12 > len {
        return Err(corrupt(format!(
            "its footer says it is {footer_len} bytes long, more than the file's {len} bytes hold"
        )));
    }
    let mut footer = vec![0u8; footer_len as usize];
    file.seek(SeekFrom::End(-8 - footer_len as i64))
        .map_err(|e| DataError::io(path, e))?;
    file.read_exact(&mut footer)
        .map_err(|e| DataError::io(path, e))?;
    footer_guard::check(&footer).map_err(corrupt)
}

/// Where the last row group's bytes end (the leading magic's end when there are none): the
/// page indexes and the footer follow. A footer whose column chunks have negative or
/// overflowing offsets is corrupt (parquet's own `byte_range` would panic on it).
fn row_groups_end(path: &Path, pq_meta: &ParquetMetaData) -> Result<u64, DataError> {
    let mut end = MAGIC.len() as u64;
    for c in pq_meta.row_groups().iter().flat_map(|g| g.columns()) {
        let start = c.dictionary_page_offset().unwrap_or(c.data_page_offset());
        let chunk_end = u64::try_from(start)
            .ok()
            .zip(u64::try_from(c.compressed_size()).ok())
            .and_then(|(s, l)| s.checked_add(l))
            .ok_or_else(|| DataError::Corrupt {
                path: path.to_path_buf(),
                reason: format!(
                    "a column chunk of `{}` starts at {start} with {} bytes",
                    c.column_path(),
                    c.compressed_size()
                ),
            })?;
        end = end.max(chunk_end);
    }
    Ok(end)
}

fn read_up_to(file: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match file.read(&mut buf[got..])? {
            0 => break,
            n => got += n,
        }
    }
    Ok(got)
}

fn kv<'a>(pq_meta: &'a ParquetMetaData, key: &str) -> Option<&'a str> {
    pq_meta
        .file_metadata()
        .key_value_metadata()?
        .iter()
        .find(|kv| kv.key == key)
        .and_then(|kv| kv.value.as_deref())
}

fn dataset_meta(path: &Path, pq_meta: &ParquetMetaData) -> Result<DatasetMeta, DataError> {
    let json = kv(pq_meta, META_KEY).ok_or_else(|| DataError::NotRciDataset {
        path: path.to_path_buf(),
    })?;
    let bad = |reason: String| DataError::BadMetadata {
        path: path.to_path_buf(),
        key: META_KEY,
        reason,
    };
    // check the version before the shape, so a newer file gets a version error
    let value: serde_json::Value = serde_json::from_str(json).map_err(|e| bad(e.to_string()))?;
    let version = value
        .get("format_version")
        .and_then(serde_json::Value::as_u64)
        .ok_or_else(|| bad("no unsigned integer `format_version`".to_string()))?;
    if !(u64::from(OLDEST_READABLE_VERSION)..=u64::from(FORMAT_VERSION)).contains(&version) {
        return Err(DataError::UnsupportedVersion {
            path: path.to_path_buf(),
            found: version,
            oldest: OLDEST_READABLE_VERSION,
            supported: FORMAT_VERSION,
        });
    }
    serde_json::from_value(value).map_err(|e| bad(e.to_string()))
}

/// Where each column is, checked against the expected schema.
struct Layout {
    /// Root indices of every column read (projection).
    indices: Vec<usize>,
    /// Scalar batch columns the file predates (read as unknown).
    absent: Vec<&'static str>,
    obs: schema::VectorLayout,
    next_obs: schema::VectorLayout,
    act: schema::VectorLayout,
}

impl Layout {
    fn check(path: &Path, schema: &Schema, meta: &DatasetMeta) -> Result<Self, DataError> {
        let mut indices = Vec::new();
        let mut find =
            |column: &str, ok: &dyn Fn(&DataType) -> bool, expected: &dyn Fn() -> String| {
                let Ok(idx) = schema.index_of(column) else {
                    return Err(DataError::MissingColumn {
                        path: path.to_path_buf(),
                        column: column.to_string(),
                    });
                };
                let found = schema.field(idx).data_type();
                if !ok(found) {
                    return Err(DataError::ColumnType {
                        path: path.to_path_buf(),
                        column: column.to_string(),
                        expected: expected(),
                        found: found.to_string(),
                    });
                }
                indices.push(idx);
                Ok(())
            };
        let mut absent = Vec::new();
        for c in schema::scalar_columns() {
            if meta.format_version < c.since {
                absent.push(c.name);
            } else if c.name == schema::POLICY {
                find(c.name, &is_string, &|| {
                    "Utf8 or Dictionary(_, Utf8)".to_string()
                })?;
            } else {
                let t = c.data_type;
                find(c.name, &|found| found == &t, &|| t.to_string())?;
            }
        }
        let v = meta.format_version;
        let obs = schema::VectorLayout::in_file(schema::OBS_PREFIX, meta.obs_dim, v);
        let next_obs = schema::VectorLayout::in_file(schema::NEXT_OBS_PREFIX, meta.obs_dim, v);
        let act = schema::VectorLayout::in_file(schema::ACT_PREFIX, meta.act_dim, v);
        for v in [&obs, &next_obs, &act] {
            match v {
                schema::VectorLayout::Columns(names) => {
                    for column in names {
                        find(column, &|found| found == &DataType::Float32, &|| {
                            DataType::Float32.to_string()
                        })?;
                    }
                }
                schema::VectorLayout::List { name, dim } => {
                    let want = schema::list_type(*dim);
                    // the item field's name and nullability are the writer's business
                    let ok = |found: &DataType| match found {
                        DataType::FixedSizeList(f, n) => {
                            *n as usize == *dim && f.data_type() == &DataType::Float32
                        }
                        _ => false,
                    };
                    find(name, &ok, &|| want.to_string())?;
                }
            }
        }
        for (prefix, dim, what) in [
            (schema::OBS_PREFIX, meta.obs_dim, "obs_dim"),
            (schema::NEXT_OBS_PREFIX, meta.obs_dim, "obs_dim"),
            (schema::ACT_PREFIX, meta.act_dim, "act_dim"),
        ] {
            // a per-component column past the width, or the other layout's columns
            let other = if matches!(
                schema::VectorLayout::in_file(prefix, dim, v),
                schema::VectorLayout::List { .. }
            ) {
                format!("{prefix}0")
            } else {
                prefix.trim_end_matches('_').to_string()
            };
            for extra in [format!("{prefix}{dim}"), other] {
                if schema.index_of(&extra).is_ok() {
                    return Err(DataError::MetaMismatch {
                        path: path.to_path_buf(),
                        problem: format!("column `{extra}` exists but meta says {what} = {dim}"),
                    });
                }
            }
        }
        Ok(Self {
            indices,
            absent,
            obs,
            next_obs,
            act,
        })
    }
}

fn is_string(t: &DataType) -> bool {
    match t {
        DataType::Utf8 => true,
        DataType::Dictionary(k, v) => k.is_dictionary_key_type() && v.as_ref() == &DataType::Utf8,
        _ => false,
    }
}

/// The output slices of one thread's rows for the vector columns.
struct Vectors<'a> {
    obs: &'a mut [f32],
    next: &'a mut [f32],
    act: &'a mut [f32],
}

/// The scalar columns of one thread's rows; `policy` indexes `policy_names`.
#[derive(Default)]
struct Part {
    /// The scalar batch columns of these rows (the vector columns stay empty).
    steps: TrajectoryBatch,
    ids: Vec<u64>,
    label: Vec<f32>,
    raw_len: Vec<u32>,
    tfu: Vec<Option<u32>>,
    stop: Vec<Option<u32>>,
    policy: Vec<u32>,
    policy_names: Vec<String>,
    policy_index: HashMap<String, u32>,
}

impl Part {
    fn policy_key(&mut self, name: &str) -> u32 {
        if let Some(&k) = self.policy_index.get(name) {
            return k;
        }
        let k = self.policy_names.len() as u32;
        self.policy_names.push(name.to_string());
        self.policy_index.insert(name.to_string(), k);
        k
    }
}

fn column<'b>(path: &Path, rb: &'b RecordBatch, column: &str) -> Result<&'b ArrayRef, DataError> {
    rb.column_by_name(column)
        .ok_or_else(|| DataError::MissingColumn {
            path: path.to_path_buf(),
            column: column.to_string(),
        })
}

/// `column` of `rb`, refusing nulls (row numbers are file rows from `row`).
fn required<'b>(
    path: &Path,
    rb: &'b RecordBatch,
    name: &str,
    row: usize,
) -> Result<&'b ArrayRef, DataError> {
    let a = column(path, rb, name)?;
    match a.logical_nulls() {
        Some(n) if n.null_count() > 0 => Err(DataError::NullValue {
            path: path.to_path_buf(),
            column: name.to_string(),
            row: row + n.iter().position(|v| !v).unwrap_or(0),
        }),
        _ => Ok(a),
    }
}

/// One vector's rows into the row-major `out` (`rows x dim`): a list column's values as they
/// are, or `dim` float columns interleaved.
fn scatter(
    path: &Path,
    rb: &RecordBatch,
    layout: &schema::VectorLayout,
    row: usize,
    out: &mut [f32],
) -> Result<(), DataError> {
    let names = match layout {
        schema::VectorLayout::List { name, dim } => {
            let list = required(path, rb, name, row)?.as_fixed_size_list();
            if list.values().null_count() > 0 {
                return Err(DataError::NullValue {
                    path: path.to_path_buf(),
                    column: name.clone(),
                    row,
                });
            }
            // a sliced list array slices its values too; rows are `dim` values apart
            let from = list.value_offset(0) as usize;
            let values = list.values().as_primitive::<Float32Type>().values();
            debug_assert_eq!(out.len() % (*dim).max(1), 0);
            let Some(src) = values.get(from..from + out.len()) else {
                return Err(DataError::Corrupt {
                    path: path.to_path_buf(),
                    reason: format!("column `{name}` holds fewer values than its rows"),
                });
            };
            out.copy_from_slice(src);
            return Ok(());
        }
        schema::VectorLayout::Columns(names) => names,
    };
    let dim = names.len();
    let mut cols = Vec::with_capacity(dim);
    for name in names {
        cols.push(
            required(path, rb, name, row)?
                .as_primitive::<Float32Type>()
                .values(),
        );
    }
    for (i, dst) in out.chunks_exact_mut(dim).enumerate() {
        for (v, c) in dst.iter_mut().zip(&cols) {
            *v = c[i];
        }
    }
    Ok(())
}

fn read_part(
    path: &Path,
    layout: &Layout,
    builder: ParquetRecordBatchReaderBuilder<PosFile>,
    first: usize,
    rows: usize,
    out: Vectors<'_>,
) -> Result<Part, DataError> {
    let corrupt = |e: &dyn std::fmt::Display| DataError::Corrupt {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let reader = builder.build().map_err(|e| corrupt(&e))?;
    let (od, ad) = (layout.obs.dim(), layout.act.dim());
    let mut p = Part {
        ids: Vec::with_capacity(rows),
        label: Vec::with_capacity(rows),
        raw_len: Vec::with_capacity(rows),
        tfu: Vec::with_capacity(rows),
        stop: Vec::with_capacity(rows),
        policy: Vec::with_capacity(rows),
        ..Part::default()
    };
    let mut local = 0;
    for rb in reader {
        let rb = rb.map_err(|e| corrupt(&e))?;
        let m = rb.num_rows();
        if local + m > rows {
            return Err(corrupt(&format!(
                "its row groups hold more rows than the footer's {rows}"
            )));
        }
        let row = first + local;
        scatter(
            path,
            &rb,
            &layout.obs,
            row,
            &mut out.obs[local * od..(local + m) * od],
        )?;
        scatter(
            path,
            &rb,
            &layout.next_obs,
            row,
            &mut out.next[local * od..(local + m) * od],
        )?;
        scatter(
            path,
            &rb,
            &layout.act,
            row,
            &mut out.act[local * ad..(local + m) * ad],
        )?;
        let f32s =
            |name| required(path, &rb, name, row).map(|a| a.as_primitive::<Float32Type>().values());
        let u32s =
            |name| required(path, &rb, name, row).map(|a| a.as_primitive::<UInt32Type>().values());
        for (spec, column) in p.steps.columns_mut() {
            if spec.width != Width::One {
                continue;
            }
            let name = schema::file_name(spec);
            if layout.absent.contains(&name) {
                match column {
                    ColumnMut::F32(v) => v.extend(std::iter::repeat_n(f32::NAN, m)),
                    _ => unreachable!("only float columns may be absent"),
                }
                continue;
            }
            match column {
                ColumnMut::F32(v) => v.extend_from_slice(f32s(name)?),
                ColumnMut::U32(v) => v.extend_from_slice(u32s(name)?),
                ColumnMut::Bool(v) => {
                    v.extend(required(path, &rb, name, row)?.as_boolean().values().iter())
                }
            }
        }
        p.label.extend_from_slice(f32s(schema::EPISODE_LABEL)?);
        p.raw_len.extend_from_slice(u32s(schema::RAW_LEN)?);
        p.ids.extend_from_slice(
            required(path, &rb, schema::EPISODE_ID, row)?
                .as_primitive::<UInt64Type>()
                .values(),
        );
        for (name, dst) in [
            (schema::TRUE_FIRST_UNSAFE, &mut p.tfu),
            (schema::STOP_INDEX, &mut p.stop),
        ] {
            dst.extend(column(path, &rb, name)?.as_primitive::<UInt32Type>().iter());
        }
        let policy = required(path, &rb, schema::POLICY, row)?;
        if let Some(d) = policy.as_any_dictionary_opt() {
            let values = d.values().as_string::<i32>();
            let remap: Vec<u32> = values
                .iter()
                .map(|v| p.policy_key(v.unwrap_or("")))
                .collect();
            p.policy
                .extend(d.normalized_keys().into_iter().map(|k| remap[k]));
        } else {
            for v in policy.as_string::<i32>().iter() {
                let k = p.policy_key(v.unwrap_or(""));
                p.policy.push(k);
            }
        }
        local += m;
    }
    if local != rows {
        return Err(corrupt(&format!(
            "its row groups hold {local} of the footer's {rows} rows"
        )));
    }
    Ok(p)
}

/// Concatenate the parts and rebuild `episode_starts` / `episodes` from the rows.
fn assemble(
    path: &Path,
    meta: &DatasetMeta,
    parts: Vec<Part>,
    observations: Vec<f32>,
    next_observations: Vec<f32>,
    actions: Vec<f32>,
) -> Result<TrajectoryBatch, DataError> {
    let rows = observations.len() / meta.obs_dim.max(1);
    let mut b = TrajectoryBatch {
        obs_dim: meta.obs_dim,
        act_dim: meta.act_dim,
        observations,
        next_observations,
        actions,
        ..TrajectoryBatch::default()
    };
    let mut names: Vec<String> = Vec::new();
    let mut index: HashMap<String, u32> = HashMap::new();
    let mut policy: Vec<u32> = Vec::with_capacity(rows);
    let (mut ids, mut label, mut raw_len, mut tfu, mut stop) = (
        Vec::with_capacity(rows),
        Vec::with_capacity(rows),
        Vec::with_capacity(rows),
        Vec::with_capacity(rows),
        Vec::with_capacity(rows),
    );
    for p in parts {
        let remap: Vec<u32> = p
            .policy_names
            .into_iter()
            .map(|n| {
                *index.entry(n.clone()).or_insert_with(|| {
                    names.push(n);
                    (names.len() - 1) as u32
                })
            })
            .collect();
        policy.extend(p.policy.iter().map(|&k| remap[k as usize]));
        for ((spec, mut dst), (_, src)) in b.columns_mut().into_iter().zip(p.steps.columns()) {
            if spec.width == Width::One {
                dst.extend_from(src).expect("same struct, same types");
            }
        }
        ids.extend(p.ids);
        label.extend(p.label);
        raw_len.extend(p.raw_len);
        tfu.extend(p.tfu);
        stop.extend(p.stop);
    }
    let eps = usize::try_from(meta.episodes).unwrap_or(0).min(rows);
    b.episode_starts.reserve(eps + 1);
    b.episodes.reserve(eps);
    let mut seen: HashSet<u64> = HashSet::with_capacity(eps);
    let inconsistent =
        |episode_id: u64, column: &'static str, row: usize| DataError::InconsistentEpisode {
            path: path.to_path_buf(),
            episode_id,
            column,
            row,
        };
    let mut start = 0; // first row of the current episode
    for row in 0..ids.len() {
        let id = ids[row];
        if row > 0 && ids[row - 1] == id {
            let checks = [
                (raw_len[row] == raw_len[start], schema::RAW_LEN),
                (tfu[row] == tfu[start], schema::TRUE_FIRST_UNSAFE),
                (stop[row] == stop[start], schema::STOP_INDEX),
                (
                    label[row].to_bits() == label[start].to_bits(),
                    schema::EPISODE_LABEL,
                ),
                (policy[row] == policy[start], schema::POLICY),
            ];
            if let Some(&(_, column)) = checks.iter().find(|c| !c.0) {
                return Err(inconsistent(id, column, row));
            }
            continue;
        }
        // a new episode starts at this row
        if !seen.insert(id) {
            return Err(DataError::NonContiguousEpisode {
                path: path.to_path_buf(),
                episode_id: id,
                row,
            });
        }
        let m = EpisodeMeta {
            episode_id: id,
            policy: names[policy[row] as usize].clone(),
            raw_len: raw_len[row],
            true_first_unsafe: tfu[row],
            stop_index: stop[row],
        };
        if label[row] != m.label() {
            return Err(inconsistent(id, schema::EPISODE_LABEL, row));
        }
        start = row;
        b.episode_starts.push(row);
        b.episodes.push(m);
    }
    b.episode_starts.push(ids.len());
    Ok(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_parts_covers_every_group_once_in_order() {
        let groups = [64, 64, 64, 10];
        let parts = plan_parts(&groups, 2);
        assert_eq!(
            parts,
            vec![
                RowRange {
                    groups: vec![0, 1],
                    first: 0,
                    rows: 128
                },
                RowRange {
                    groups: vec![2, 3],
                    first: 128,
                    rows: 74
                },
            ]
        );
        for w in 1..6 {
            let p = plan_parts(&groups, w);
            let all: Vec<usize> = p.iter().flat_map(|r| r.groups.clone()).collect();
            assert_eq!(all, vec![0, 1, 2, 3], "{w} workers");
            assert_eq!(p.iter().map(|r| r.rows).sum::<usize>(), 202);
        }
    }
}
