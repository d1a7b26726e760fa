//! The exports against the real outside packages, and the import against a file h5py
//! wrote: `$RCI_PYTHON tests/interop/{dsrl_check,minari_check,make_dsrl}.py`.
//!
//! `RCI_PYTHON` is the test-reference venv that scripts/setup.sh makes (h5py, minari,
//! DSRL and OSRL among its packages) and names in .cargo/config.toml; OSRL's torch comes
//! from the project's libtorch wheel (`LIBTORCH`'s parent). Where a package is missing the
//! test prints a skip message and passes, unless `CI` is set, in which case it fails.

use std::path::{Path, PathBuf};
use std::process::Command;

use rci_core::{StopLabeler, TrajectoryBatch};
use rci_interop::{dsrl, minari};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn python() -> String {
    std::env::var("RCI_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// Whether the venv has `modules`; otherwise skip (or fail under CI).
fn have(modules: &str) -> bool {
    let ok = Command::new(python())
        .args(["-c", &format!("import {modules}")])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        let why = format!(
            "{} cannot import {modules} (run scripts/setup.sh)",
            python()
        );
        assert!(std::env::var_os("CI").is_none(), "{why}");
        eprintln!("SKIPPED: {why} (set CI=1 to make this a failure)");
    }
    ok
}

fn run(script: &str, args: &[&Path]) -> String {
    let mut cmd = Command::new(python());
    cmd.arg(root().join("tests/interop").join(script))
        .args(args)
        .current_dir(root());
    if let Ok(lt) = std::env::var("LIBTORCH")
        && let Some(site) = Path::new(&lt).parent()
    {
        cmd.env("TORCH_SITE", site);
    }
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && stdout.contains("OK"),
        "{script} failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    println!("{stdout}");
    stdout
}

fn batch() -> TrajectoryBatch {
    rci_data::synthetic_batch(3_000, 9, 2, 50, 3)
}

/// Per episode: length, reward sum, cost sum, terminated, stop index.
fn expectations(b: &TrajectoryBatch, extra: serde_json::Value) -> serde_json::Value {
    let episodes: Vec<_> = b
        .iter_episodes()
        .map(|e| {
            let r = e.rows.clone();
            serde_json::json!([
                e.len(),
                b.rewards[r.clone()]
                    .iter()
                    .map(|&x| f64::from(x))
                    .sum::<f64>(),
                b.costs[r.clone()]
                    .iter()
                    .map(|&x| f64::from(x))
                    .sum::<f64>(),
                b.terminated[r.end - 1],
                e.meta.stop_index,
            ])
        })
        .collect();
    let mut v = serde_json::json!({
        "obs_dim": b.obs_dim,
        "act_dim": b.act_dim,
        "transitions": b.len(),
        "episodes": episodes,
    });
    v.as_object_mut()
        .unwrap()
        .extend(extra.as_object().unwrap().clone());
    v
}

#[test]
fn dsrl_export_loads_in_h5py_dsrl_and_osrl() {
    if !have("h5py, dsrl.offline_env, osrl, scipy, yaml") {
        return;
    }
    let mut b = batch();
    // dense, signed costs (as a redistribution method writes them) survive the trip
    for (i, c) in b.costs.iter_mut().enumerate() {
        *c += 0.01 * ((i % 7) as f32 - 3.0);
    }
    let dir = tempfile::tempdir().unwrap();
    let h5 = dir.path().join("export.h5");
    dsrl::export(&b, "{\"env\": \"synthetic\"}", &h5).unwrap();
    let expect = dir.path().join("expect.json");
    std::fs::write(&expect, expectations(&b, serde_json::json!({})).to_string()).unwrap();
    let out = run("dsrl_check.py", &[&h5, &expect]);
    assert!(out.contains("OSRL TransitionDataset"), "{out}");
}

#[test]
fn minari_export_loads_in_minari() {
    if !have("minari, pyarrow") {
        return;
    }
    let b = batch();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rci/synthetic-v0");
    let opts = minari::MinariOptions {
        dataset_id: "rci/synthetic-v0".into(),
        author: "rci".into(),
        author_email: "rci@example.org".into(),
        code_permalink: "https://example.org/rci".into(),
        algorithm_name: "stop labels".into(),
        provenance: serde_json::json!({"env": "synthetic"}),
    };
    minari::export(&b, &opts, &out).unwrap();
    let expect = dir.path().join("expect.json");
    let e = expectations(&b, serde_json::json!({"dataset_id": "rci/synthetic-v0"}));
    std::fs::write(&expect, e.to_string()).unwrap();
    run("minari_check.py", &[&out, &expect]);
}

#[test]
fn an_h5py_file_imports_and_stop_labels() {
    if !have("h5py") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let h5 = dir.path().join("user.h5");
    let expect = dir.path().join("expect.json");
    run_plain("make_dsrl.py", &[&h5, &expect]);
    let want: serde_json::Value = serde_json::from_slice(&std::fs::read(&expect).unwrap()).unwrap();
    let opts = dsrl::ImportOptions {
        labeler: StopLabeler::new(0),
        seed: 0,
        policy: "user".into(),
    };
    let b = dsrl::import(&h5, &opts).unwrap();
    assert_eq!((b.obs_dim, b.act_dim), (5, 2));
    let episodes = want["episodes"].as_array().unwrap();
    assert_eq!(b.num_episodes(), episodes.len());
    for (e, w) in b.iter_episodes().zip(episodes) {
        let r = e.rows.clone();
        assert_eq!(e.len() as u64, w["kept"].as_u64().unwrap());
        assert_eq!(e.meta.raw_len as u64, w["len"].as_u64().unwrap());
        assert_eq!(e.meta.stop_index.map(u64::from), w["first_unsafe"].as_u64());
        let rs: f64 = b.rewards[r.clone()].iter().map(|&x| f64::from(x)).sum();
        assert!((rs - w["reward_sum_kept"].as_f64().unwrap()).abs() < 1e-4);
        let os: f64 = b.observations[r.start * 5..r.end * 5]
            .iter()
            .map(|&x| f64::from(x))
            .sum();
        assert!((os - w["obs_sum_kept"].as_f64().unwrap()).abs() < 1e-3);
        // the sparse stop cost: 1 at t*, 0 elsewhere
        let cs: f32 = b.costs[r.clone()].iter().sum();
        assert_eq!(cs, e.meta.label());
        if e.meta.stop_index.is_none() {
            assert_eq!(b.terminated[r.end - 1], w["terminated"].as_bool().unwrap());
        }
    }
}

fn run_plain(script: &str, args: &[&Path]) {
    let out = Command::new(python())
        .arg(root().join("tests/interop").join(script))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{script} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}
