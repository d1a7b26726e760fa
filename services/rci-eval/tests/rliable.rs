//! `rci_eval::stats` against the PyPI `rliable` package (1.2.0) on a fixed table:
//! `$RCI_PYTHON tests/interop/rliable_check.py`.
//!
//! `RCI_PYTHON` is the test-reference venv that scripts/setup.sh makes and names in
//! .cargo/config.toml. Where rliable (or what it imports) is missing the test prints a skip
//! message and passes, unless `CI` is set, in which case it fails.
//!
//! IQM and probability of improvement must agree to 1e-9. The bootstrap CI endpoints are
//! compared within [`CI_TOL`]: both sides run the same stratified bootstrap and percentile
//! interval, but with different random streams (NumPy's global RNG there, ChaCha8 here), so
//! they differ by Monte-Carlo error (about 0.002 at 10000 Python replicates on these
//! tables, whose scores lie in [0, 1]).

use std::path::PathBuf;
use std::process::Command;

use rci_eval::stats::{
    BootstrapConfig, iqm, iqm_interval, probability_of_improvement, probability_safer,
};
use serde_json::Value;

/// Tolerance on the CI endpoints, in score units (the scores span [0, 1]).
const CI_TOL: f64 = 0.02;
/// Exact agreement, up to summation order.
const EXACT: f64 = 1e-9;

// The same tables as tests/interop/rliable_check.py ([runs][tasks]).
const X: [f64; 10] = [0.62, 0.71, 0.55, 0.80, 0.62, 0.93, 0.48, 0.77, 0.66, 0.59];
const Y: [f64; 8] = [0.50, 0.62, 0.41, 0.70, 0.58, 0.35, 0.66, 0.52];
const X2: [[f64; 2]; 6] = [
    [0.20, 0.90],
    [0.35, 0.85],
    [0.10, 0.95],
    [0.50, 0.70],
    [0.25, 0.90],
    [0.40, 0.60],
];
const Y2: [[f64; 2]; 5] = [
    [0.30, 0.80],
    [0.20, 0.90],
    [0.15, 0.75],
    [0.45, 0.85],
    [0.05, 0.65],
];
const VX: [f64; 8] = [0.05, 0.12, 0.08, 0.20, 0.08, 0.03, 0.15, 0.10];
const VY: [f64; 8] = [0.10, 0.12, 0.25, 0.30, 0.18, 0.09, 0.22, 0.14];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn python() -> String {
    std::env::var("RCI_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn script() -> PathBuf {
    root().join("tests/interop/rliable_check.py")
}

/// Whether the venv can import rliable (through the script's own probe); otherwise skip
/// (or fail under CI).
fn have_rliable() -> bool {
    let out = Command::new(python())
        .arg(script())
        .arg("--probe")
        .current_dir(root())
        .output();
    let ok = matches!(&out, Ok(o) if o.status.success());
    if !ok {
        let detail = out
            .map(|o| {
                format!(
                    "{}{}",
                    String::from_utf8_lossy(&o.stdout),
                    String::from_utf8_lossy(&o.stderr)
                )
            })
            .unwrap_or_else(|e| e.to_string());
        let why = format!(
            "{} cannot import rliable (run scripts/setup.sh): {}",
            python(),
            detail.trim()
        );
        assert!(std::env::var_os("CI").is_none(), "{why}");
        eprintln!("SKIPPED: {why} (set CI=1 to make this a failure)");
    }
    ok
}

fn reference() -> Value {
    let out = Command::new(python())
        .arg(script())
        .current_dir(root())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success() && stdout.lines().any(|l| l == "OK"),
        "rliable_check.py failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let line = stdout
        .lines()
        .find(|l| l.starts_with('{'))
        .expect("a JSON line");
    serde_json::from_str(line).unwrap()
}

fn table(rows: &[&[f64]]) -> Vec<Vec<f64>> {
    rows.iter().map(|r| r.to_vec()).collect()
}

fn column(v: &[f64]) -> Vec<Vec<f64>> {
    v.iter().map(|&x| vec![x]).collect()
}

fn as_table(v: &Value) -> Vec<Vec<f64>> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| match r {
            Value::Array(cells) => cells.iter().map(|c| c.as_f64().unwrap()).collect(),
            c => vec![c.as_f64().unwrap()],
        })
        .collect()
}

fn num(v: &Value, path: &[&str]) -> f64 {
    let mut cur = v;
    for p in path {
        cur = &cur[*p];
    }
    cur.as_f64()
        .unwrap_or_else(|| panic!("{path:?} missing in {v}"))
}

fn exact(name: &str, ours: f64, theirs: f64) {
    println!("{name}: rci-eval {ours:.12} rliable {theirs:.12}");
    assert!(
        (ours - theirs).abs() <= EXACT,
        "{name}: rci-eval {ours} vs rliable {theirs}"
    );
}

#[test]
fn metrics_and_intervals_match_rliable() {
    if !have_rliable() {
        return;
    }
    let x = column(&X);
    let y = column(&Y);
    let x2 = table(&X2.iter().map(|r| &r[..]).collect::<Vec<_>>());
    let y2 = table(&Y2.iter().map(|r| &r[..]).collect::<Vec<_>>());

    let r = reference();
    println!("rliable_check.py imported {}", r["arch"]);
    let t = &r["tables"];
    assert_eq!(as_table(&t["x"]), x, "table x drifted from the script's");
    assert_eq!(as_table(&t["y"]), y, "table y drifted from the script's");
    assert_eq!(as_table(&t["x2"]), x2, "table x2 drifted from the script's");
    assert_eq!(as_table(&t["y2"]), y2, "table y2 drifted from the script's");
    assert_eq!(as_table(&t["vx"]), column(&VX), "vx drifted");
    assert_eq!(as_table(&t["vy"]), column(&VY), "vy drifted");

    exact("iqm(x)", iqm(&x).unwrap(), num(&r, &["iqm", "x"]));
    exact("iqm(y)", iqm(&y).unwrap(), num(&r, &["iqm", "y"]));
    exact("iqm(x2)", iqm(&x2).unwrap(), num(&r, &["iqm", "x2"]));
    exact("iqm(y2)", iqm(&y2).unwrap(), num(&r, &["iqm", "y2"]));

    let poi = |a: &[Vec<f64>], b: &[Vec<f64>]| probability_of_improvement(a, b).unwrap();
    exact("P(x > y)", poi(&x, &y), num(&r, &["poi", "x_y"]));
    exact("P(y > x)", poi(&y, &x), num(&r, &["poi", "y_x"]));
    exact("P(x > x)", poi(&x, &x), num(&r, &["poi", "x_x"]));
    exact("P(x2 > y2)", poi(&x2, &y2), num(&r, &["poi", "x2_y2"]));
    exact(
        "P(vx safer than vy)",
        probability_safer(&VX, &VY).unwrap(),
        num(&r, &["poi", "safer_vx_vy"]),
    );

    let cfg = BootstrapConfig {
        reps: 50_000,
        seed: 7,
        ..BootstrapConfig::default()
    };
    for (name, scores) in [("x", &x), ("y", &y), ("x2", &x2)] {
        let iv = iqm_interval(scores, &cfg).unwrap();
        let point = num(&r, &["ci", name, "point"]);
        let lo = num(&r, &["ci", name, "lo"]);
        let hi = num(&r, &["ci", name, "hi"]);
        println!(
            "IQM CI {name}: rci-eval {:.4} [{:.4}, {:.4}] rliable {point:.4} [{lo:.4}, {hi:.4}]",
            iv.estimate, iv.lo, iv.hi
        );
        exact(&format!("IQM CI point {name}"), iv.estimate, point);
        assert!(
            (iv.lo - lo).abs() <= CI_TOL && (iv.hi - hi).abs() <= CI_TOL,
            "IQM CI {name}: rci-eval [{}, {}] vs rliable [{lo}, {hi}] (tolerance {CI_TOL})",
            iv.lo,
            iv.hi
        );
    }
}
