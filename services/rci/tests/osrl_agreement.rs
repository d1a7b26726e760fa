//! This project's BCQ-L against OSRL's own BCQL (`osrl-lib` from PyPI) on one small mixed
//! Highway dataset: `tests/osrl/agreement.py --small` trains both learners on the same data
//! with the same configuration (4 seeds each) and evaluates every policy on the same episodes;
//! it fails when their violation rate or return differ by more than 2 SE.
//!
//! Ignored by default: it takes about 15 minutes on 2 cores (PPO, the dataset, 8 trainings).
//! Run it with `cargo test -p rci --test osrl_agreement -- --ignored`, or the full-size check
//! with `make osrl-agreement`. `RCI_PYTHON` is the test-reference venv (scripts/setup.sh).

use std::path::PathBuf;
use std::process::Command;

#[test]
#[ignore = "about 15 minutes; `make osrl-agreement` is the full check"]
fn bcql_agrees_with_osrl_on_mixed_highway() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let python = std::env::var("RCI_PYTHON").unwrap_or_else(|_| "python3".into());
    let work = tempfile::tempdir().unwrap();
    let mut cmd = Command::new(&python);
    cmd.arg(root.join("tests/osrl/agreement.py"))
        .args(["--small", "--rci", env!("CARGO_BIN_EXE_rci"), "--work"])
        .arg(work.path())
        .current_dir(&root);
    if let Ok(lt) = std::env::var("LIBTORCH")
        && let Some(site) = std::path::Path::new(&lt).parent()
    {
        cmd.env("TORCH_SITE", site);
    }
    let out = cmd.output().expect("python runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    assert!(
        out.status.success(),
        "the learners disagree or the check failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}
