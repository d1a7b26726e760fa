//! Architecture rules, checked like rust-analyzer's tidy tests: the forbidden dependency
//! edges (from `cargo metadata`), where `unsafe` may appear (the list in ARCHITECTURE.md),
//! and a module doc on every crate. `make lint` runs this test.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Workspace crates and their normal (non-dev, non-build) dependencies by name.
fn workspace() -> BTreeMap<String, (PathBuf, BTreeSet<String>)> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(root())
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut crates = BTreeMap::new();
    for p in meta["packages"].as_array().unwrap() {
        let deps = p["dependencies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| d["kind"].is_null())
            .map(|d| d["name"].as_str().unwrap().to_string())
            .collect();
        let manifest = PathBuf::from(p["manifest_path"].as_str().unwrap());
        crates.insert(
            p["name"].as_str().unwrap().to_string(),
            (manifest.parent().unwrap().to_path_buf(), deps),
        );
    }
    crates
}

/// Every dependency `name` reaches through workspace crates (external crates' own
/// dependencies are not followed: the rules are about what our crates pull in).
fn reach(crates: &BTreeMap<String, (PathBuf, BTreeSet<String>)>, name: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut stack = vec![name.to_string()];
    while let Some(n) = stack.pop() {
        if let Some((_, deps)) = crates.get(&n) {
            for d in deps {
                if seen.insert(d.clone()) {
                    stack.push(d.clone());
                }
            }
        }
    }
    seen
}

/// The domain crates know nothing of the services' transport: no tokio, tonic, protobuf,
/// shared memory. rci-core knows no tch, arrow or simulator either, and rci-wire (the bulk
/// format) neither iceoryx2 nor the async stack.
#[test]
fn forbidden_dependency_edges() {
    let crates = workspace();
    let transport = [
        "tokio",
        "tonic",
        "prost",
        "rci-proto",
        "rci-shm",
        "iceoryx2",
    ];
    // the learning layer: what rolls out, stores, fits, trains and evaluates
    let learning = [
        "rci-rollout",
        "rci-data",
        "rci-nn",
        "rci-decomp",
        "rci-bcql",
        "rci-bc",
        "rci-costs",
        "rci-eval",
        "rci-ppo",
        "rci-pipeline",
    ];
    let domain = learning.iter().copied().chain([
        "rci-core",
        "rci-envs",
        "rci-report",
        "rci-wire",
        "rci-interop",
    ]);
    let mut broken = Vec::new();
    for c in domain {
        assert!(crates.contains_key(c), "no crate `{c}` in the workspace");
        let reached = reach(&crates, c);
        for t in transport {
            if reached.contains(t) {
                broken.push(format!("{c} -> {t}"));
            }
        }
    }
    let core = reach(&crates, "rci-core");
    for t in ["tch", "arrow-array", "parquet", "rci-envs", "rci-nn"] {
        if core.contains(t) {
            broken.push(format!("rci-core -> {t}"));
        }
    }
    // The plumbing every service binary links (rci-service) knows no learner or rollout
    // type: turning a wire spec into a rollout config lives in rci-env-rpc.
    let plumbing = reach(&crates, "rci-service");
    for l in learning {
        if plumbing.contains(l) {
            broken.push(format!("rci-service -> {l}"));
        }
    }
    // What only benchmarks need stays in rci-bench: the CLI parses `rci bench`'s flags and
    // calls it.
    let cli = &crates["rci"].1;
    for b in ["rci-cluster", "rci-shm", "rci-shm-bench"] {
        if cli.contains(b) {
            broken.push(format!("rci -> {b} (bench only: rci-bench's)"));
        }
    }
    assert!(broken.is_empty(), "forbidden edges: {broken:?}");
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            if p.file_name().is_some_and(|n| n != "target") {
                rust_files(&p, out);
            }
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The code of a Rust source with comments, string and char literals blanked out (a small
/// lexer: enough for this workspace's sources, which have no raw strings with quotes).
fn code_only(text: &str) -> String {
    let c: Vec<char> = text.chars().collect();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while i < c.len() {
        match c[i] {
            '/' if c.get(i + 1) == Some(&'/') => {
                while i < c.len() && c[i] != '\n' {
                    i += 1;
                }
            }
            '/' if c.get(i + 1) == Some(&'*') => {
                i += 2;
                while i + 1 < c.len() && !(c[i] == '*' && c[i + 1] == '/') {
                    i += 1;
                }
                i += 2;
            }
            '"' => {
                i += 1;
                while i < c.len() && c[i] != '"' {
                    i += if c[i] == '\\' { 2 } else { 1 };
                }
                i += 1;
                out.push(' ');
            }
            // a char literal ('x', '\n', '"'), not a lifetime
            '\'' if c.get(i + 2) == Some(&'\'') || c.get(i + 1) == Some(&'\\') => {
                i += if c.get(i + 1) == Some(&'\\') { 4 } else { 3 };
                out.push(' ');
            }
            ch => {
                out.push(ch);
                i += 1;
            }
        }
    }
    out
}

/// Whether Rust source uses the `unsafe` keyword in code.
fn uses_unsafe(text: &str) -> bool {
    code_only(text)
        .split(|c: char| !(c.is_alphanumeric() || c == '_'))
        .any(|w| w == "unsafe")
}

/// `unsafe` appears only in the files ARCHITECTURE.md's invariant lists.
#[test]
fn unsafe_only_where_documented() {
    let doc = std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap();
    let para: String = doc
        .split("\n- ")
        .find(|p| p.starts_with("`unsafe` appears only in"))
        .expect("ARCHITECTURE.md has the `unsafe` invariant")
        .to_string();
    let allowed: BTreeSet<String> = para
        .split('`')
        .skip(1)
        .step_by(2)
        .filter(|s| s.ends_with(".rs"))
        .map(str::to_string)
        .collect();
    assert!(!allowed.is_empty(), "the invariant lists no file");
    let mut files = Vec::new();
    for dir in ["services", "tests"] {
        rust_files(&root().join(dir), &mut files);
    }
    let mut found = BTreeSet::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        if uses_unsafe(&text) {
            let rel = f
                .strip_prefix(root())
                .unwrap()
                .to_string_lossy()
                .to_string();
            found.insert(rel.trim_start_matches("./").to_string());
        }
    }
    // the invariant names this test, which uses the word only in strings and comments
    let mut allowed = allowed;
    allowed.remove("tests/e2e/tests/architecture.rs");
    let undocumented: Vec<_> = found.difference(&allowed).collect();
    assert!(
        undocumented.is_empty(),
        "`unsafe` in files ARCHITECTURE.md does not list: {undocumented:?}"
    );
    let stale: Vec<_> = allowed.difference(&found).collect();
    assert!(
        stale.is_empty(),
        "ARCHITECTURE.md lists files without `unsafe`: {stale:?}"
    );
}

/// Every crate's root file opens with a module doc (`//!`).
#[test]
fn every_crate_has_a_module_doc() {
    let mut missing = Vec::new();
    for (name, (dir, _)) in workspace() {
        for root_file in ["src/lib.rs", "src/main.rs"] {
            let p = dir.join(root_file);
            if let Ok(text) = std::fs::read_to_string(&p)
                && !text.trim_start().starts_with("//!")
            {
                missing.push(format!("{name}: {root_file}"));
            }
        }
    }
    assert!(missing.is_empty(), "no module doc: {missing:?}");
}

#[test]
fn the_unsafe_scanner_sees_code_only() {
    assert!(uses_unsafe("    let x = unsafe { f() };"));
    assert!(!uses_unsafe("    // unsafe here is a comment"));
    assert!(!uses_unsafe("    let s = \"an unsafe step\";"));
    assert!(!uses_unsafe("    let gt_unsafe = true;"));
    assert!(!uses_unsafe(
        "let s = \"a multi-line string,\n an unsafe step\";"
    ));
    assert!(!uses_unsafe("/* unsafe */ let q = '\"'; let r = \"x\";"));
    assert!(uses_unsafe("fn f<'a>(x: &'a u8) { unsafe { g() } }"));
}
