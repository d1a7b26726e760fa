//! deploy/k8s, validated offline (no cluster on these machines): every manifest against
//! the Kubernetes schemas and the references between them (`tests/k8s/validate.py`, with
//! PyPI's kubernetes-validate from the test venv). A broken copy must fail the same check.
//! Where the venv lacks the package the test prints a skip message and passes, unless `CI`
//! is set, in which case it fails.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn validate(dir: &Path) -> Output {
    let python = std::env::var("RCI_PYTHON").unwrap_or_else(|_| "python3".into());
    Command::new(python)
        .arg(root().join("tests/k8s/validate.py"))
        .arg(dir)
        .arg(root().join("deploy/docker-compose.yml"))
        .output()
        .unwrap()
}

fn have_validator() -> bool {
    let python = std::env::var("RCI_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = Command::new(&python)
        .args(["-c", "import kubernetes_validate, yaml"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        let why = format!("{python} cannot import kubernetes_validate (run scripts/setup.sh)");
        assert!(std::env::var_os("CI").is_none(), "{why}");
        eprintln!("SKIPPED: {why} (set CI=1 to make this a failure)");
    }
    ok
}

#[test]
fn the_manifests_are_valid_kubernetes() {
    if !have_validator() {
        return;
    }
    let out = validate(&root().join("deploy/k8s"));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("OK"),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_broken_manifest_fails_the_check() {
    if !have_validator() {
        return;
    }
    let cases = [
        // a field the API does not have
        ("actors.yaml", "containerPort: 50052", "containerPrt: 50052"),
        // an address no Service answers
        (
            "actors.yaml",
            "http://coordinator:50051",
            "http://coordinatr:50051",
        ),
        // a setting the binary would ignore
        ("learner.yaml", "RCI_DATASET_ROOT", "RCI_DATASETS_ROOT"),
        // a probe on a port the container does not open
        (
            "redistributor.yaml",
            "grpc: {port: 50053}",
            "grpc: {port: 50099}",
        ),
    ];
    for (file, from, to) in cases {
        let dir = tempfile::tempdir().unwrap();
        for e in std::fs::read_dir(root().join("deploy/k8s")).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "yaml") {
                std::fs::copy(&p, dir.path().join(p.file_name().unwrap())).unwrap();
            }
        }
        let target = dir.path().join(file);
        let text = std::fs::read_to_string(&target).unwrap();
        assert!(text.contains(from), "{file} has no `{from}`");
        std::fs::write(&target, text.replacen(from, to, 1)).unwrap();
        let out = validate(dir.path());
        assert!(
            !out.status.success(),
            "{file}: `{to}` passed the check:\n{}",
            String::from_utf8_lossy(&out.stdout)
        );
    }
}
