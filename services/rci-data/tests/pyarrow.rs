//! Interop: a dataset written here must be readable by plain pyarrow + pandas.
//!
//! Runs `$RCI_PYTHON tests/interop/read_with_pyarrow.py <file>` from the workspace root
//! (`RCI_PYTHON` is the test-reference venv that scripts/setup.sh makes and names in
//! .cargo/config.toml; plain `python3` otherwise). Where it or pyarrow/pandas is missing the test prints a skip message and passes, unless
//! the `CI` environment variable is set, in which case it fails.

use std::path::PathBuf;
use std::process::Command;

use rci_core::StopLabeler;
use rci_data::{DatasetMeta, WriteOptions, synthetic_batch, write_dataset_with};

fn skip_or_fail(why: &str) {
    if std::env::var_os("CI").is_some() {
        panic!("pyarrow interop test cannot run in CI: {why}");
    }
    eprintln!("SKIPPED pyarrow interop test: {why} (set CI=1 to make this a failure)");
}

fn python() -> String {
    std::env::var("RCI_PYTHON").unwrap_or_else(|_| "python3".into())
}

#[test]
fn pyarrow_reads_dataset() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let script = root.join("tests/interop/read_with_pyarrow.py");
    assert!(script.is_file(), "missing {}", script.display());

    match Command::new(python())
        .args(["-c", "import pyarrow, pandas"])
        .output()
    {
        Err(e) => return skip_or_fail(&format!("python3 cannot be run: {e}")),
        Ok(out) if !out.status.success() => {
            return skip_or_fail(&format!(
                "python3 lacks pyarrow or pandas: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        Ok(_) => {}
    }

    let dir = tempfile::tempdir().unwrap();
    // several row groups, so pyarrow has to unify the policy dictionaries; and a file of
    // 1024-wide observations, which are one list column (format 3)
    for (obs_dim, steps) in [(35, 3_000), (1024, 600)] {
        let path = dir.path().join(format!("interop-{obs_dim}.parquet"));
        let batch = synthetic_batch(steps, obs_dim, 2, 40, 11);
        let meta = DatasetMeta::new(
            "synthetic-highway",
            serde_json::json!({"ep_len": 40}),
            StopLabeler::new(3),
            11,
            &batch,
        );
        let opts = WriteOptions {
            row_group_rows: steps / 3,
            ..WriteOptions::default()
        };
        write_dataset_with(&path, &batch, &meta, &opts).unwrap();

        let out = Command::new(python())
            .arg(&script)
            .arg(&path)
            .current_dir(&root)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success(),
            "read_with_pyarrow.py failed ({}):\n{stdout}\n{stderr}",
            out.status
        );
        assert!(
            stdout.contains(&format!("{steps} rows")) && stdout.contains("OK"),
            "{stdout}"
        );
        assert!(
            stdout.contains(&format!("obs ({steps}, {obs_dim})")),
            "{stdout}"
        );
        println!("{stdout}");
    }
}
