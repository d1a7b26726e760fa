//! Round trips, every read error, and the atomicity of writes.

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{ArrayRef, Int64Array, RecordBatch, UInt32Array, UInt64Array};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use rci_core::{DatasetStats, RawEpisode, StopLabeler, TrajectoryBatch};
use rci_data::{
    CHECKSUMS_KEY, Checksums, Compression, DataError, DatasetMeta, DatasetWriter, FORMAT_VERSION,
    PolicyWeight, WriteOptions, read_dataset, read_meta, synthetic_batch, write_dataset,
    write_dataset_with,
};
use serde_json::json;

fn raw(len: usize, unsafe_at: Option<usize>, seed: f32) -> RawEpisode {
    let mut r = RawEpisode::default();
    for t in 0..len {
        let x = seed + t as f32 * 0.25;
        r.observations.extend([x, -x, 0.5]);
        r.next_observations.extend([x + 0.25, -x - 0.25, 0.5]);
        r.actions.extend([0.1 * seed, -0.2]);
        r.rewards.push(1.0 - 0.01 * t as f32);
        r.terminated.push(unsafe_at == Some(t));
        r.truncated.push(t + 1 == len && unsafe_at.is_none());
        r.gt_unsafe.push(unsafe_at.is_some_and(|u| t >= u));
        r.gt_margin.push(match unsafe_at {
            Some(u) => (u as f32 - t as f32) * 0.5 - 0.25,
            None => f32::INFINITY,
        });
    }
    r
}

/// Safe and stopped episodes, three policies, a noisy labeler.
fn small_batch() -> TrajectoryBatch {
    let mut b = TrajectoryBatch::new(3, 2);
    let labeler = StopLabeler::default();
    let specs = [
        (10, None, "random"),
        (12, Some(4), "scripted"),
        (8, Some(0), "ppo"),
        (9, None, "scripted"),
        (15, Some(14), "random"),
    ];
    for (i, &(len, unsafe_at, policy)) in specs.iter().enumerate() {
        let r = raw(len, unsafe_at, i as f32);
        let label = labeler.label(&r.gt_unsafe, i as u64);
        b.push_labeled(&r, &label, 100 + i as u64, policy).unwrap();
    }
    b.validate().unwrap();
    b
}

fn meta_for(b: &TrajectoryBatch) -> DatasetMeta {
    let mut m = DatasetMeta::new(
        "highway-v0",
        json!({"vehicles_count": 50, "duration": 40, "lanes": [1, 2, 3], "name": "x"}),
        StopLabeler::new(0),
        42,
        b,
    );
    m.policy_mix = vec![
        PolicyWeight {
            policy: "random".into(),
            weight: 0.5,
        },
        PolicyWeight {
            policy: "scripted".into(),
            weight: 0.25,
        },
        PolicyWeight {
            policy: "ppo".into(),
            weight: 0.25,
        },
    ];
    m.extra.insert("note".into(), json!("test"));
    m
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn written(dir: &Path) -> (PathBuf, TrajectoryBatch, DatasetMeta) {
    let b = small_batch();
    let m = meta_for(&b);
    let path = dir.join("ds.parquet");
    write_dataset(&path, &b, &m).unwrap();
    (path, b, m)
}

/// Read every record batch and the key-value metadata of a Parquet file.
fn read_raw(path: &Path) -> (Vec<RecordBatch>, Vec<KeyValue>) {
    let builder = ParquetRecordBatchReaderBuilder::try_new(fs::File::open(path).unwrap()).unwrap();
    let kv = builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .cloned()
        .unwrap_or_default();
    let kv = kv.into_iter().filter(|k| k.key != "ARROW:schema").collect();
    let batches = builder
        .build()
        .unwrap()
        .collect::<Result<Vec<_>, _>>()
        .unwrap();
    (batches, kv)
}

/// The key-value metadata with the `rci.dataset` JSON changed by `f`.
fn edit_dataset_meta(kv: Vec<KeyValue>, f: impl Fn(&mut serde_json::Value)) -> Vec<KeyValue> {
    kv.into_iter()
        .map(|k| {
            if k.key == "rci.dataset" {
                let mut v: serde_json::Value =
                    serde_json::from_str(k.value.as_deref().unwrap()).unwrap();
                f(&mut v);
                KeyValue::new(k.key, v.to_string())
            } else {
                k
            }
        })
        .collect()
}

/// Write record batches with the given key-value metadata, plainly with arrow-rs.
fn write_raw(path: &Path, batches: &[RecordBatch], kv: Vec<KeyValue>) {
    let props = WriterProperties::builder()
        .set_key_value_metadata(Some(kv))
        .build();
    write_raw_with(path, batches, props);
}

/// The same with the writer's properties given.
fn write_raw_with(path: &Path, batches: &[RecordBatch], props: WriterProperties) {
    let mut w = ArrowWriter::try_new(
        fs::File::create(path).unwrap(),
        batches[0].schema(),
        Some(props),
    )
    .unwrap();
    for b in batches {
        w.write(b).unwrap();
    }
    w.close().unwrap();
}

/// Rewrite `src` to `dst`, replacing column `name` with what `f` makes of it.
fn rewrite_column(
    src: &Path,
    dst: &Path,
    name: &str,
    f: impl Fn(&ArrayRef) -> Option<(Field, ArrayRef)>,
) {
    let (batches, kv) = read_raw(src);
    let out: Vec<RecordBatch> = batches
        .iter()
        .map(|b| {
            let schema = b.schema();
            let mut fields = Vec::new();
            let mut cols = Vec::new();
            for (field, col) in schema.fields().iter().zip(b.columns()) {
                if field.name() == name {
                    if let Some((f2, c2)) = f(col) {
                        fields.push(f2);
                        cols.push(c2);
                    }
                } else {
                    fields.push(field.as_ref().clone());
                    cols.push(col.clone());
                }
            }
            RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap()
        })
        .collect();
    write_raw(dst, &out, kv);
}

#[test]
fn round_trip_small() {
    let dir = tempfile::tempdir().unwrap();
    let (path, b, m) = written(dir.path());
    let (b2, m2) = read_dataset(&path).unwrap();
    assert_eq!(b2, b);
    assert_eq!(m2, m);
    assert!(b.episodes.iter().any(|e| e.stop_index.is_some()));
    assert!(b.episodes.iter().any(|e| e.stop_index.is_none()));

    let (m3, stats) = read_meta(&path).unwrap();
    assert_eq!(m3, m);
    let stats = stats.expect("rci.stats is written");
    let want = DatasetStats::of(&b);
    assert_eq!(stats.all.episodes, want.all.episodes);
    assert_eq!(stats.all.steps, want.all.steps);
    assert_eq!(stats.stop_histogram, want.stop_histogram);
    assert!((stats.all.unsafe_share - want.all.unsafe_share).abs() < 1e-12);
    assert_eq!(
        stats.by_policy.keys().collect::<Vec<_>>(),
        want.by_policy.keys().collect::<Vec<_>>()
    );
    // only the dataset is left in the directory
    assert_eq!(files_in(dir.path()), vec!["ds.parquet"]);
}

#[test]
fn round_trip_many_row_groups_and_threads() {
    let dir = tempfile::tempdir().unwrap();
    let b = synthetic_batch(5_003, 35, 2, 40, 3);
    let m = meta_for(&b);
    let path = dir.path().join("big.parquet");
    for threads in [1, 3] {
        // 97 rows per group: episodes straddle row groups and thread boundaries
        let opts = WriteOptions {
            row_group_rows: 97,
            threads,
            ..WriteOptions::default()
        };
        let report = write_dataset_with(&path, &b, &m, &opts).unwrap();
        assert_eq!(report.rows, 5_003);
        assert_eq!(report.row_groups, 5_003_u64.div_ceil(97));
        assert_eq!(report.bytes, fs::metadata(&path).unwrap().len());
        let (b2, m2) = read_dataset(&path).unwrap();
        assert_eq!(b2, b);
        assert_eq!(m2, m);
    }
}

#[test]
fn round_trip_empty() {
    let dir = tempfile::tempdir().unwrap();
    let b = TrajectoryBatch::new(4, 1);
    let m = meta_for(&b);
    let path = dir.path().join("empty.parquet");
    assert_eq!(write_dataset(&path, &b, &m).unwrap().rows, 0);
    let (b2, m2) = read_dataset(&path).unwrap();
    assert_eq!(b2, b);
    assert_eq!(m2, m);
}

#[test]
fn synthetic_is_deterministic_and_realistic() {
    let a = synthetic_batch(1_000, 35, 2, 40, 9);
    a.validate().unwrap();
    assert_eq!(a.len(), 1_000);
    assert_eq!(a, synthetic_batch(1_000, 35, 2, 40, 9));
    assert_ne!(a, synthetic_batch(1_000, 35, 2, 40, 10));
    assert!(
        a.episodes.iter().any(|e| e.stop_index.is_some())
            && a.episodes.iter().any(|e| e.stop_index.is_none())
    );
    let distinct: std::collections::HashSet<u32> =
        a.observations.iter().map(|v| v.to_bits()).collect();
    assert!(
        distinct.len() > 10_000,
        "observations vary: {} distinct",
        distinct.len()
    );
    assert!(a.actions.iter().all(|x| (-1.0..=1.0).contains(x)));
}

#[test]
fn bench_roundtrip_small() {
    let dir = tempfile::tempdir().unwrap();
    let r = rci_data::bench_roundtrip(4_000, dir.path());
    assert!(r.roundtrip_ok);
    assert!(r.write_mb_s > 0.0 && r.read_mb_s > 0.0 && r.file_bytes > 0);
    assert!(files_in(dir.path()).is_empty());
}

#[test]
fn missing_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nope.parquet");
    let e = read_dataset(&path).unwrap_err();
    assert!(matches!(e, DataError::NotFound { .. }), "{e}");
    assert!(e.to_string().contains("does not exist"), "{e}");
    assert!(matches!(
        read_meta(&path).unwrap_err(),
        DataError::NotFound { .. }
    ));
}

#[test]
fn garbage_and_empty_files() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("garbage.parquet");
    fs::write(
        &path,
        b"this is not parquet at all, just some text bytes...",
    )
    .unwrap();
    let e = read_dataset(&path).unwrap_err();
    assert!(matches!(e, DataError::NotParquet { .. }), "{e}");
    assert!(e.to_string().contains("not a Parquet file"), "{e}");
    assert!(matches!(
        read_meta(&path).unwrap_err(),
        DataError::NotParquet { .. }
    ));
    fs::write(&path, b"").unwrap();
    let e = read_dataset(&path).unwrap_err();
    assert!(matches!(e, DataError::NotParquet { .. }), "{e}");
    assert!(e.to_string().contains("empty"), "{e}");
}

#[test]
fn truncated_file() {
    let dir = tempfile::tempdir().unwrap();
    let (path, ..) = written(dir.path());
    let bytes = fs::read(&path).unwrap();
    let cut = dir.path().join("cut.parquet");
    for keep in [bytes.len() / 2, bytes.len() - 1, 6] {
        fs::write(&cut, &bytes[..keep]).unwrap();
        let e = read_dataset(&cut).unwrap_err();
        assert!(matches!(e, DataError::Corrupt { .. }), "{keep}: {e}");
        assert!(e.to_string().contains("truncated or corrupt"), "{e}");
        assert!(matches!(
            read_meta(&cut).unwrap_err(),
            DataError::Corrupt { .. }
        ));
    }
    // a footer that points past a cut-out middle
    let mut holed = bytes[..8].to_vec();
    holed.extend_from_slice(&bytes[bytes.len() - 2_000.min(bytes.len() - 8)..]);
    fs::write(&cut, &holed).unwrap();
    assert!(read_dataset(&cut).is_err());
}

#[test]
fn non_rci_parquet() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("other.parquet");
    let schema = Arc::new(Schema::new(vec![Field::new("a", DataType::Int64, false)]));
    let b = RecordBatch::try_new(schema, vec![Arc::new(Int64Array::from(vec![1, 2, 3]))]).unwrap();
    write_raw(
        &path,
        &[b],
        vec![KeyValue::new("something".into(), "else".to_string())],
    );
    let e = read_dataset(&path).unwrap_err();
    assert!(matches!(e, DataError::NotRciDataset { .. }), "{e}");
    assert!(e.to_string().contains("rci.dataset"), "{e}");
    assert!(matches!(
        read_meta(&path).unwrap_err(),
        DataError::NotRciDataset { .. }
    ));
}

#[test]
fn different_schema_with_rci_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let (path, ..) = written(dir.path());
    let (_, kv) = read_raw(&path);
    let other = dir.path().join("other.parquet");
    let schema = Arc::new(Schema::new(vec![
        Field::new("a", DataType::Int64, false),
        Field::new("b", DataType::Int64, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from(vec![1, 2])),
        Arc::new(Int64Array::from(vec![3, 4])),
    ];
    write_raw(&other, &[RecordBatch::try_new(schema, cols).unwrap()], kv);
    // the footer alone looks fine
    read_meta(&other).unwrap();
    let e = read_dataset(&other).unwrap_err();
    assert!(
        matches!(&e, DataError::MissingColumn { column, .. } if column == "episode_id"),
        "{e}"
    );
    assert!(e.to_string().contains("missing column `episode_id`"), "{e}");
}

#[test]
fn missing_column() {
    let dir = tempfile::tempdir().unwrap();
    let (path, ..) = written(dir.path());
    let bad = dir.path().join("bad.parquet");
    rewrite_column(&path, &bad, "reward", |_| None);
    let e = read_dataset(&bad).unwrap_err();
    assert!(
        matches!(&e, DataError::MissingColumn { column, .. } if column == "reward"),
        "{e}"
    );
    rewrite_column(&path, &bad, "obs_2", |_| None);
    let e = read_dataset(&bad).unwrap_err();
    assert!(
        matches!(&e, DataError::MissingColumn { column, .. } if column == "obs_2"),
        "{e}"
    );
}

#[test]
fn mistyped_column() {
    let dir = tempfile::tempdir().unwrap();
    let (path, ..) = written(dir.path());
    let bad = dir.path().join("bad.parquet");
    rewrite_column(&path, &bad, "step", |c| {
        let v = c.as_any().downcast_ref::<UInt32Array>().unwrap();
        let wide: Int64Array = v.iter().map(|x| x.map(i64::from)).collect();
        Some((Field::new("step", DataType::Int64, false), Arc::new(wide)))
    });
    let e = read_dataset(&bad).unwrap_err();
    assert!(
        matches!(&e, DataError::ColumnType { column, .. } if column == "step"),
        "{e}"
    );
    let msg = e.to_string();
    assert!(
        msg.contains("`step`") && msg.contains("Int64") && msg.contains("UInt32"),
        "{msg}"
    );
    assert!(!msg.ends_with('.'), "{msg}");
}

#[test]
fn unsupported_format_version() {
    let dir = tempfile::tempdir().unwrap();
    let (path, ..) = written(dir.path());
    let (batches, kv) = read_raw(&path);
    let kv = edit_dataset_meta(kv, |v| {
        v["format_version"] = json!(FORMAT_VERSION + 1);
        v["some_new_field"] = json!(true);
    });
    let bad = dir.path().join("v2.parquet");
    write_raw(&bad, &batches, kv);
    for e in [
        read_dataset(&bad).unwrap_err(),
        read_meta(&bad).unwrap_err(),
    ] {
        assert!(
            matches!(
                e,
                DataError::UnsupportedVersion {
                    found,
                    supported: FORMAT_VERSION,
                    ..
                } if found == u64::from(FORMAT_VERSION) + 1
            ),
            "{e}"
        );
        assert!(
            e.to_string().contains(&format!(
                "unsupported format_version {}",
                FORMAT_VERSION + 1
            )),
            "{e}"
        );
    }
}

/// A format-1 file (before `gt_margin`) still reads: its margins are unknown (NaN), every
/// other column is as written, and the meta comes back as the current version.
#[test]
fn format_1_reads_with_unknown_margins() {
    let dir = tempfile::tempdir().unwrap();
    let (path, b, _) = written(dir.path());
    let (batches, kv) = read_raw(&path);
    let kv = edit_dataset_meta(kv, |v| v["format_version"] = json!(1));
    let old: Vec<RecordBatch> = batches
        .iter()
        .map(|rb| {
            let keep: Vec<usize> = (0..rb.num_columns())
                .filter(|&i| rb.schema().field(i).name() != "gt_margin")
                .collect();
            rb.project(&keep).unwrap()
        })
        .collect();
    let v1 = dir.path().join("v1.parquet");
    write_raw(&v1, &old, kv);
    let (got, meta) = read_dataset(&v1).unwrap();
    assert_eq!(
        meta.format_version, 2,
        "read back as the version it is written as now"
    );
    assert!(got.gt_margin.iter().all(|m| m.is_nan()));
    assert_eq!(got.gt_unsafe, b.gt_unsafe);
    assert_eq!(got.observations, b.observations);
    // a current-version file without the column is an error that names it
    let bad = dir.path().join("v2-missing.parquet");
    let (_, kv) = read_raw(&path);
    write_raw(&bad, &old, kv);
    let e = read_dataset(&bad).unwrap_err();
    assert!(e.to_string().contains("gt_margin"), "{e}");
}

#[test]
fn bad_metadata_json() {
    let dir = tempfile::tempdir().unwrap();
    let (path, ..) = written(dir.path());
    let (batches, kv) = read_raw(&path);
    let kv = kv
        .into_iter()
        .map(|k| {
            if k.key == "rci.dataset" {
                KeyValue::new(k.key, "{not json".to_string())
            } else {
                k
            }
        })
        .collect();
    let bad = dir.path().join("badmeta.parquet");
    write_raw(&bad, &batches, kv);
    let e = read_dataset(&bad).unwrap_err();
    assert!(
        matches!(
            e,
            DataError::BadMetadata {
                key: "rci.dataset",
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn non_contiguous_episode() {
    let dir = tempfile::tempdir().unwrap();
    let (path, b, _) = written(dir.path());
    // rows of the third episode claim to belong to the first
    let (first, third) = (b.episodes[0].episode_id, b.episodes[2].episode_id);
    let bad = dir.path().join("bad.parquet");
    rewrite_column(&path, &bad, "episode_id", |c| {
        let v = c.as_any().downcast_ref::<UInt64Array>().unwrap();
        let ids: UInt64Array = v
            .iter()
            .map(|x| x.map(|x| if x == third { first } else { x }))
            .collect();
        Some((
            Field::new("episode_id", DataType::UInt64, false),
            Arc::new(ids),
        ))
    });
    let e = read_dataset(&bad).unwrap_err();
    assert!(
        matches!(e, DataError::NonContiguousEpisode { episode_id, row, .. } if episode_id == first && row == b.episode_starts[2]),
        "{e}"
    );
}

#[test]
fn inconsistent_episode_column() {
    let dir = tempfile::tempdir().unwrap();
    let (path, b, _) = written(dir.path());
    let bad = dir.path().join("bad.parquet");
    rewrite_column(&path, &bad, "raw_len", |c| {
        let v = c.as_any().downcast_ref::<UInt32Array>().unwrap();
        let mut vals: Vec<u32> = v.values().to_vec();
        vals[3] += 1; // inside the first episode
        Some((
            Field::new("raw_len", DataType::UInt32, false),
            Arc::new(UInt32Array::from(vals)),
        ))
    });
    let e = read_dataset(&bad).unwrap_err();
    assert!(
        matches!(e, DataError::InconsistentEpisode { column: "raw_len", row: 3, episode_id, .. } if episode_id == b.episodes[0].episode_id),
        "{e}"
    );
}

#[test]
fn rows_failing_validation() {
    let dir = tempfile::tempdir().unwrap();
    let (path, ..) = written(dir.path());
    let bad = dir.path().join("bad.parquet");
    // drop every stop flag: stopped episodes no longer end in a stop
    rewrite_column(&path, &bad, "stopped", |c| {
        Some((
            Field::new("stopped", DataType::Boolean, false),
            Arc::new(arrow_array::BooleanArray::from(vec![false; c.len()])),
        ))
    });
    let e = read_dataset(&bad).unwrap_err();
    assert!(
        matches!(
            e,
            DataError::Invalid {
                source: rci_core::BatchError::Episode { .. },
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn null_in_required_column() {
    let dir = tempfile::tempdir().unwrap();
    let (path, ..) = written(dir.path());
    let bad = dir.path().join("bad.parquet");
    rewrite_column(&path, &bad, "reward", |c| {
        let v = c
            .as_any()
            .downcast_ref::<arrow_array::Float32Array>()
            .unwrap();
        let vals: arrow_array::Float32Array = v
            .iter()
            .enumerate()
            .map(|(i, x)| if i == 5 { None } else { x })
            .collect();
        Some((
            Field::new("reward", DataType::Float32, true),
            Arc::new(vals),
        ))
    });
    let e = read_dataset(&bad).unwrap_err();
    assert!(
        matches!(&e, DataError::NullValue { column, row: 5, .. } if column == "reward"),
        "{e}"
    );
}

#[test]
fn invalid_batch_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ds.parquet");
    let mut b = small_batch();
    let m = meta_for(&b);
    b.rewards[2] = f32::NAN;
    let e = write_dataset(&path, &b, &m).unwrap_err();
    assert!(matches!(e, DataError::Invalid { .. }), "{e}");
    assert!(files_in(dir.path()).is_empty());

    // metadata that disagrees with the batch
    let b = small_batch();
    let mut m = meta_for(&b);
    m.obs_dim += 1;
    assert!(matches!(
        write_dataset(&path, &b, &m).unwrap_err(),
        DataError::MetaMismatch { .. }
    ));
    // duplicate episode ids (validate() alone allows them)
    let mut b2 = small_batch();
    b2.episodes[3].episode_id = b2.episodes[0].episode_id;
    let m2 = meta_for(&b2);
    assert!(matches!(
        write_dataset(&path, &b2, &m2).unwrap_err(),
        DataError::DuplicateEpisode { .. }
    ));
    assert!(files_in(dir.path()).is_empty());
}

#[test]
fn failed_write_keeps_old_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let (path, b, m) = written(dir.path());
    let before = fs::read(&path).unwrap();
    let mut bad = synthetic_batch(300, 3, 2, 40, 1);
    bad.stopped.pop();
    let bad_meta = meta_for(&bad);
    assert!(write_dataset(&path, &bad, &bad_meta).is_err());
    assert_eq!(fs::read(&path).unwrap(), before);
    let (b2, m2) = read_dataset(&path).unwrap();
    assert_eq!((b2, m2), (b, m));
    assert_eq!(files_in(dir.path()), vec!["ds.parquet"]);
}

#[test]
fn failed_rename_removes_temp_file() {
    // the target is a non-empty directory: everything succeeds up to the rename
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("ds.parquet");
    fs::create_dir(&target).unwrap();
    fs::write(target.join("keep"), b"x").unwrap();
    let b = small_batch();
    let e = write_dataset(&target, &b, &meta_for(&b)).unwrap_err();
    assert!(matches!(e, DataError::Io { .. }), "{e}");
    assert_eq!(files_in(dir.path()), vec!["ds.parquet"]);
    assert_eq!(files_in(&target), vec!["keep"]);
}

#[test]
fn overwrite_replaces_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let (path, ..) = written(dir.path());
    let b = synthetic_batch(500, 3, 2, 40, 5);
    let m = meta_for(&b);
    write_dataset(&path, &b, &m).unwrap();
    assert_eq!(read_dataset(&path).unwrap(), (b, m));
    assert_eq!(files_in(dir.path()), vec!["ds.parquet"]);
}

#[test]
fn error_messages_have_no_trailing_period() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x");
    let errors = [read_dataset(&p).unwrap_err(), {
        fs::write(&p, b"garbage!garbage!").unwrap();
        read_dataset(&p).unwrap_err()
    }];
    for e in errors {
        let s = e.to_string();
        assert!(!s.ends_with('.'), "{s}");
        assert!(s.contains(&p.display().to_string()), "{s}");
    }
}

/// The footer's checksums of a file rci-data wrote.
fn checksums_of(path: &Path) -> Checksums {
    let (_, kv) = read_raw(path);
    let json = kv
        .iter()
        .find(|k| k.key == CHECKSUMS_KEY)
        .and_then(|k| k.value.clone())
        .expect("rci-data writes checksums");
    serde_json::from_str(&json).unwrap()
}

#[test]
fn a_flipped_bit_anywhere_in_the_data_is_an_error_naming_its_row_group() {
    let dir = tempfile::tempdir().unwrap();
    let b = synthetic_batch(2_000, 35, 2, 40, 3);
    let m = meta_for(&b);
    let path = dir.path().join("ds.parquet");
    // uncompressed: a flipped bit in a PLAIN float page would otherwise decode as a wrong
    // number, silently
    let opts = WriteOptions {
        compression: Compression::UNCOMPRESSED,
        row_group_rows: 500,
        ..WriteOptions::default()
    };
    write_dataset_with(&path, &b, &m, &opts).unwrap();
    let clean = fs::read(&path).unwrap();
    let sums = checksums_of(&path);
    assert_eq!(sums.algorithm, "xxh3-64");
    assert_eq!(sums.ranges.len(), 4, "one range per row group");
    assert_eq!(sums.ranges[0].start, 0);
    for w in sums.ranges.windows(2) {
        assert_eq!(w[0].start + w[0].len, w[1].start, "contiguous");
    }
    for (i, r) in sums.ranges.iter().enumerate() {
        for at in [r.start + r.len / 3, r.start + r.len - 1] {
            let mut bytes = clean.clone();
            bytes[at as usize] ^= 0x04;
            fs::write(&path, &bytes).unwrap();
            let e = read_dataset(&path).unwrap_err();
            assert!(matches!(e, DataError::Corrupt { .. }), "byte {at}: {e}");
            let msg = e.to_string();
            assert!(
                msg.contains(&format!("row group {i}")) && msg.contains("checksum"),
                "byte {at}: {msg}"
            );
        }
    }
    fs::write(&path, &clean).unwrap();
    assert_eq!(read_dataset(&path).unwrap().0, b);
}

#[test]
fn a_rewrite_by_another_writer_is_read_without_the_stale_checksums() {
    let dir = tempfile::tempdir().unwrap();
    let (path, b, m) = written(dir.path());
    // arrow-rs's own writer (as pyarrow would) carries the key-value metadata over,
    // `rci.checksums` included, but not the bytes
    let (batches, kv) = read_raw(&path);
    assert!(kv.iter().any(|k| k.key == CHECKSUMS_KEY));
    let copy = dir.path().join("copy.parquet");
    write_raw(&copy, &batches, kv);
    let (b2, m2) = read_dataset(&copy).unwrap();
    assert_eq!((b2, m2), (b, m));
}

#[test]
fn a_file_from_before_checksums_still_reads() {
    let dir = tempfile::tempdir().unwrap();
    let (path, b, m) = written(dir.path());
    // what rci-data wrote before checksums: its own created_by, no `rci.checksums`
    let (batches, kv) = read_raw(&path);
    let kv = kv.into_iter().filter(|k| k.key != CHECKSUMS_KEY).collect();
    let props = WriterProperties::builder()
        .set_key_value_metadata(Some(kv))
        .set_created_by(format!("rci-data {}", env!("CARGO_PKG_VERSION")))
        .build();
    let older = dir.path().join("older.parquet");
    write_raw_with(&older, &batches, props);
    let (b2, m2) = read_dataset(&older).unwrap();
    assert_eq!((b2, m2), (b, m));
}

/// A dataset written in windows reads back as the whole batch written at once, with the
/// same metadata and statistics; ids must stay unique across windows; an unfinished writer
/// leaves nothing behind.
#[test]
fn windowed_writes_equal_one_write() {
    let dir = tempfile::tempdir().unwrap();
    let batch = small_batch();
    let meta = meta_for(&batch);
    let whole = dir.path().join("whole.parquet");
    write_dataset(&whole, &batch, &meta).unwrap();
    let parts = dir.path().join("parts.parquet");
    let mut w = DatasetWriter::create(
        &parts,
        batch.obs_dim,
        batch.act_dim,
        &WriteOptions::default(),
    )
    .unwrap();
    let n = batch.num_episodes();
    for range in [0..1, 1..n / 2, n / 2..n] {
        w.append(&batch.select(|i, _| range.contains(&i))).unwrap();
    }
    assert!(!parts.exists(), "nothing at the path before finish");
    let report = w.finish(&meta).unwrap();
    assert_eq!(report.episodes, n as u64);
    assert_eq!(
        report.row_groups, 1,
        "small appends are gathered into one row group"
    );
    let (a, ma) = read_dataset(&whole).unwrap();
    let (b, mb) = read_dataset(&parts).unwrap();
    assert!(a == b);
    assert_eq!(ma, mb);
    assert_eq!(read_meta(&whole).unwrap().1, read_meta(&parts).unwrap().1);

    let again = dir.path().join("again.parquet");
    let mut w = DatasetWriter::create(
        &again,
        batch.obs_dim,
        batch.act_dim,
        &WriteOptions::default(),
    )
    .unwrap();
    w.append(&batch.select(|i, _| i < 2)).unwrap();
    let e = w.append(&batch.select(|i, _| i == 1)).unwrap_err();
    assert!(matches!(e, DataError::DuplicateEpisode { .. }), "{e}");
    let e = DatasetWriter::create(&again, 1, 1, &WriteOptions::default())
        .unwrap()
        .append(&batch)
        .unwrap_err();
    assert!(matches!(e, DataError::MetaMismatch { .. }), "{e}");
    drop(w);
    assert_eq!(files_in(dir.path()), ["parts.parquet", "whole.parquet"]);
}

/// The fuzzer's two footers that made the parquet crate's Thrift decoder ask for 4.8 GB
/// (`Vec::with_capacity` of a declared list length) are refused before it decodes them, by
/// name, and reading them allocates nothing of that size.
#[test]
fn footers_declaring_more_than_they_hold_are_refused_before_decoding() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/regressions/parquet");
    let mut seen = 0;
    for e in fs::read_dir(&dir).unwrap() {
        let path = e.unwrap().path();
        if !path
            .file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with("oom-")
        {
            continue;
        }
        seen += 1;
        for err in [
            read_meta(&path).unwrap_err(),
            read_dataset(&path).unwrap_err(),
        ] {
            let msg = err.to_string();
            assert!(
                matches!(err, DataError::Corrupt { .. })
                    && msg.contains("footer's Thrift declares"),
                "{}: {msg}",
                path.display()
            );
        }
    }
    assert_eq!(seen, 2, "the two OOM inputs in {}", dir.display());
}

/// Every dataset this crate writes passes the footer walk (it knows no schema, so this is
/// the check that it reads valid Thrift as valid): small, empty and many-row-group files.
#[test]
fn written_footers_pass_the_walk() {
    let dir = tempfile::tempdir().unwrap();
    let (path, b, _) = written(dir.path());
    assert_eq!(read_dataset(&path).unwrap().0, b);
    // three row groups of highway-sized rows
    let big = synthetic_batch(140_000, 35, 2, 50, 7);
    let meta = meta_for(&big);
    let p = dir.path().join("big.parquet");
    write_dataset(&p, &big, &meta).unwrap();
    assert_eq!(read_dataset(&p).unwrap().0, big);
}

/// Wide vectors (more than `WIDE_VECTOR_DIM` components) are one list column and the file is
/// format 3; it reads back exactly, and small appends are gathered into few row groups.
#[test]
fn wide_vectors_are_one_list_column_and_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let wide = rci_data::schema::WIDE_VECTOR_DIM + 1;
    let b = synthetic_batch(900, wide, 2, 30, 5);
    let meta = DatasetMeta::new("user", json!({}), StopLabeler::new(0), 5, &b);
    assert_eq!(meta.format_version, 3);
    let path = dir.path().join("wide.parquet");
    // appended episode by episode, as the label path does with its windows
    let mut w = DatasetWriter::create(&path, wide, 2, &WriteOptions::default()).unwrap();
    for e in 0..b.num_episodes() {
        w.append(&b.select(|i, _| i == e)).unwrap();
    }
    let report = w.finish(&meta).unwrap();
    assert!(b.num_episodes() > 10);
    assert_eq!(
        report.row_groups, 1,
        "the appends were gathered into one row group"
    );
    let (got, back) = read_dataset(&path).unwrap();
    assert!(got == b, "the wide batch did not round-trip");
    assert_eq!(back.format_version, 3);
    let f = fs::File::open(&path).unwrap();
    let schema = ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .schema()
        .clone();
    assert!(matches!(
        schema.field_with_name("obs").unwrap().data_type(),
        DataType::FixedSizeList(_, n) if *n as usize == wide
    ));
    assert!(schema.field_with_name("obs_0").is_err());
    assert_eq!(
        schema.fields().len(),
        14 + 2 + 2,
        "list obs and next_obs, per-component act"
    );

    // narrow ones stay per component, format 2
    let n = synthetic_batch(100, 8, 2, 20, 6);
    let nm = DatasetMeta::new("user", json!({}), StopLabeler::new(0), 6, &n);
    assert_eq!(nm.format_version, 2);
    // and a meta that claims the other version is refused before anything is written
    let bad = DatasetMeta {
        format_version: 3,
        ..nm
    };
    let e = write_dataset(&dir.path().join("narrow.parquet"), &n, &bad).unwrap_err();
    assert!(e.to_string().contains("format_version"), "{e}");
    assert!(!dir.path().join("narrow.parquet").exists());
}
