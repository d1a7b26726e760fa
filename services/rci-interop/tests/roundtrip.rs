//! Export, read back, import: what goes out comes back, bad files are refused by name, and
//! an existing target is never replaced.

use std::path::Path;

use hdf5_pure::FileBuilder;
use rci_core::{StopLabeler, TrajectoryBatch};
use rci_interop::{InteropError, dsrl, minari};

fn batch() -> TrajectoryBatch {
    // sparse stop costs, stopped and crashed episodes, a consistent observation chain
    rci_data::synthetic_batch(2_000, 7, 2, 40, 5)
}

fn options() -> dsrl::ImportOptions {
    dsrl::ImportOptions {
        labeler: StopLabeler::new(0),
        seed: 5,
        policy: "dsrl".into(),
    }
}

#[test]
fn dsrl_export_reads_back_and_imports_to_the_same_labels() {
    let b = batch();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.h5");
    let report = dsrl::export(&b, "{}", &path).unwrap();
    assert_eq!(
        (report.transitions, report.episodes),
        (b.len(), b.num_episodes())
    );

    let file = dsrl::read(&path).unwrap();
    assert_eq!((file.obs_dim, file.act_dim), (7, 2));
    assert_eq!(file.episodes.len(), b.num_episodes());
    for (raw, e) in file.episodes.iter().zip(b.iter_episodes()) {
        let r = e.rows.clone();
        assert_eq!(raw.observations, b.observations[r.start * 7..r.end * 7]);
        assert_eq!(
            raw.next_observations,
            b.next_observations[r.start * 7..r.end * 7]
        );
        assert_eq!(raw.actions, b.actions[r.start * 2..r.end * 2]);
        assert_eq!(raw.rewards, b.rewards[r.clone()]);
        assert_eq!(raw.terminated, b.terminated[r.clone()]);
        // the stop (the only cost > 0) is where the imported labeler halts
        assert_eq!(
            raw.gt_unsafe.iter().position(|&u| u),
            e.meta.stop_index.map(|s| s as usize)
        );
    }

    let imported = dsrl::import(&path, &options()).unwrap();
    assert_eq!(imported.len(), b.len());
    assert_eq!(imported.costs, b.costs);
    assert_eq!(imported.stopped, b.stopped);
    assert_eq!(imported.observations, b.observations);
    for (a, e) in imported.episodes.iter().zip(&b.episodes) {
        assert_eq!(a.stop_index, e.stop_index);
        assert_eq!(a.policy, "dsrl");
    }
    // no simulator behind a file: the dense ground truth is unknown
    assert!(imported.gt_margin.iter().all(|m| m.is_nan()));
}

#[test]
fn label_noise_on_import_follows_the_seed() {
    let b = batch();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.h5");
    dsrl::export(&b, "{}", &path).unwrap();
    let noisy = |seed| {
        let opts = dsrl::ImportOptions {
            labeler: StopLabeler::new(5),
            seed,
            ..options()
        };
        dsrl::import(&path, &opts).unwrap()
    };
    assert_eq!(noisy(1), noisy(1));
    let moved = noisy(1)
        .episodes
        .iter()
        .zip(&b.episodes)
        .filter(|(a, e)| a.stop_index != e.stop_index)
        .count();
    assert!(moved > 0, "noise k = 5 moved no stop");
}

#[test]
fn an_existing_target_is_refused_and_kept() {
    let b = batch();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.h5");
    std::fs::write(&path, b"precious").unwrap();
    let err = dsrl::export(&b, "{}", &path).unwrap_err();
    assert!(matches!(err, InteropError::Exists { .. }), "{err}");
    assert_eq!(std::fs::read(&path).unwrap(), b"precious");

    let mdir = dir.path().join("rci/x-v0");
    std::fs::create_dir_all(&mdir).unwrap();
    std::fs::write(mdir.join("keep"), b"precious").unwrap();
    let err = minari::export(&b, &minari_options(), &mdir).unwrap_err();
    assert!(matches!(err, InteropError::Exists { .. }), "{err}");
    assert_eq!(std::fs::read(mdir.join("keep")).unwrap(), b"precious");
    // nothing half-written is left beside them
    let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    assert_eq!(left.len(), 2, "{left:?}");
}

fn write_h5(path: &Path, skip: &str, obs_rows: u64) {
    let mut f = FileBuilder::new();
    let n = 10u64;
    let put = |f: &mut FileBuilder, key: &str, rows: u64, width: u64| {
        if key != skip {
            f.create_dataset(key)
                .with_f32_data(&vec![0.5; (rows * width) as usize])
                .with_shape(&[rows, width]);
        }
    };
    put(&mut f, "observations", obs_rows, 3);
    put(&mut f, "next_observations", n, 3);
    put(&mut f, "actions", n, 2);
    for key in ["rewards", "costs", "terminals", "timeouts"] {
        if key != skip {
            f.create_dataset(key).with_f32_data(&vec![0.0; n as usize]);
        }
    }
    f.write(path).unwrap();
}

#[test]
fn bad_files_are_refused_by_key() {
    let dir = tempfile::tempdir().unwrap();
    for key in dsrl::REQUIRED_KEYS {
        let p = dir.path().join(format!("no-{key}.h5"));
        write_h5(&p, key, 10);
        let err = dsrl::read(&p).unwrap_err();
        assert!(
            matches!(err, InteropError::MissingKey { key: k, .. } if k == key),
            "{key}: {err}"
        );
        assert!(err.to_string().contains(key), "{err}");
    }
    let p = dir.path().join("short.h5");
    write_h5(&p, "", 9);
    let err = dsrl::read(&p).unwrap_err();
    assert!(
        err.to_string().contains("next_observations") && err.to_string().contains("shape"),
        "{err}"
    );
    let p = dir.path().join("not.h5");
    std::fs::write(&p, b"not an hdf5 file at all").unwrap();
    let err = dsrl::read(&p).unwrap_err();
    assert!(matches!(err, InteropError::Hdf5 { .. }), "{err}");
    let err = dsrl::read(&dir.path().join("absent.h5")).unwrap_err();
    assert!(err.to_string().contains("absent.h5"), "{err}");
}

#[test]
fn a_file_without_flags_at_the_end_is_one_truncated_episode() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("one.h5");
    write_h5(&p, "", 10);
    let file = dsrl::read(&p).unwrap();
    assert_eq!(file.episodes.len(), 1);
    assert_eq!(file.episodes[0].len(), 10);
    assert!(file.episodes[0].truncated[9] && !file.episodes[0].terminated[9]);
}

fn minari_options() -> minari::MinariOptions {
    minari::MinariOptions {
        dataset_id: "rci/x-v0".into(),
        author: "rci".into(),
        author_email: "rci@example.org".into(),
        code_permalink: "https://example.org/rci".into(),
        algorithm_name: "stop labels".into(),
        provenance: serde_json::json!({"env": "synthetic"}),
    }
}

#[test]
fn minari_export_writes_t_plus_one_rows_per_episode() {
    let b = batch();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rci/x-v0");
    let report = minari::export(&b, &minari_options(), &out).unwrap();
    assert_eq!((report.episodes, report.steps), (b.num_episodes(), b.len()));
    assert_eq!(report.broken_chains, 0);
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("data/metadata.json")).unwrap()).unwrap();
    assert_eq!(meta["total_steps"], b.len());
    assert_eq!(meta["data_format"], "arrow");
    for (i, e) in b.iter_episodes().enumerate() {
        let f = std::fs::File::open(out.join(format!("data/{i}/part-0.arrow"))).unwrap();
        let r = arrow_ipc::reader::FileReader::try_new(f, None).unwrap();
        let rows: usize = r.map(|b| b.unwrap().num_rows()).sum();
        assert_eq!(rows, e.len() + 1);
    }
    let err = minari::export(
        &b,
        &minari::MinariOptions {
            dataset_id: "no version".into(),
            ..minari_options()
        },
        &dir.path().join("other"),
    )
    .unwrap_err();
    assert!(err.to_string().contains("no version"), "{err}");
}
