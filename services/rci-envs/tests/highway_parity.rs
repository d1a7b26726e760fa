//! Parity against the real highway-env 1.12.1, on scenes it generates itself: with traffic and
//! with the ego alone, random and constant actions, 10 steps. It also checks that
//! `examples/python/env_server.py`'s `--unsafe highway` rule, computed on highway-env's
//! observation, gives rci's unsafe flag and margin. The full harness (36 runs of 40
//! steps, stress scenes) is `make parity`; this is the quick version CI runs every time.
//!
//! Needs the test-reference venv of scripts/setup.sh (found through `RCI_PYTHON`, which the
//! setup's .cargo/config.toml sets). Without it the test says so and passes, except under CI
//! (`CI` set), where a missing reference is a failure.

use std::path::{Path, PathBuf};
use std::process::Command;

use rci_envs::highway::{Replay, Scene, replay};

fn python() -> Option<String> {
    match std::env::var("RCI_PYTHON") {
        Ok(p) if Path::new(&p).exists() => Some(p),
        _ if std::env::var_os("CI").is_some() => {
            panic!("CI needs RCI_PYTHON (run scripts/setup.sh)")
        }
        _ => None,
    }
}

fn harness() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/parity/highway_parity.py")
}

fn run(py: &str, args: &[&str]) {
    let out = Command::new(py)
        .arg(harness())
        .args(args)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "highway_parity.py {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn native_highway_matches_highway_env() {
    let Some(py) = python() else {
        eprintln!("skipped: no test-reference Python venv (run scripts/setup.sh)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    run(
        &py,
        &[
            "gen",
            "--dir",
            d,
            "--traffic-seeds",
            "7",
            "--alone-seeds",
            "3",
            "--warmup",
            "0",
            "--steps",
            "10",
        ],
    );
    run(&py, &["run-dir", "--dir", d, "--jobs", "2"]);
    let mut scenes = 0;
    for entry in std::fs::read_dir(d).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let Some(stem) = name.strip_suffix(".scene.json") else {
            continue;
        };
        scenes += 1;
        let scene = Scene::from_json_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let actions: Vec<[f32; 2]> = serde_json::from_str(
            &std::fs::read_to_string(path.with_file_name(format!("{stem}.actions.json"))).unwrap(),
        )
        .unwrap();
        let want = Replay::from_json_str(
            &std::fs::read_to_string(path.with_file_name(format!("{stem}.py.json"))).unwrap(),
        )
        .unwrap();
        let got = replay(&scene, &actions).unwrap();
        assert_eq!(got.steps.len(), want.steps.len(), "{stem}: step count");
        for (g, w) in got.steps.iter().zip(&want.steps) {
            assert_eq!(g.vehicles.len(), w.vehicles.len(), "{stem} step {}", g.step);
            for (k, (a, b)) in g.vehicles.iter().zip(&w.vehicles).enumerate() {
                let dev = [
                    (a.x - b.x).abs(),
                    (a.y - b.y).abs(),
                    (a.heading - b.heading).abs(),
                    (a.speed - b.speed).abs(),
                ]
                .into_iter()
                .fold(0.0, f64::max);
                assert!(
                    dev <= 1e-9,
                    "{stem} step {} vehicle {k}: deviation {dev:e}\n rust {a:?}\n py   {b:?}",
                    g.step
                );
                assert_eq!(
                    a.crashed, b.crashed,
                    "{stem} step {} vehicle {k}: crashed",
                    g.step
                );
            }
            // env_server.py's `--unsafe highway` rule on highway-env's observation is rci's
            // criterion: the same flag, and the margin to float rounding while the nearest
            // observed vehicle is inside the observation's range (normalized distance < 1;
            // beyond, the observation is clipped at +-1 and so is the rule's margin, while
            // rci's is not: seen at step 2 of a traffic scene, 0.81 against 0.96).
            if g.step > 0 {
                assert_eq!(
                    g.unsafe_event, w.unsafe_event,
                    "{stem} step {}: the unsafe flag of env_server.py's highway rule",
                    g.step
                );
                let (a, b) = (g.hazard_margin, w.hazard_margin);
                assert!(
                    a == b || (a - b).abs() <= 1e-5 || a.min(b) >= 0.8 - 1e-5,
                    "{stem} step {}: margin {a} (rci) vs {b} (env_server.py)",
                    g.step
                );
            }
            let obs_dev = g
                .obs
                .iter()
                .zip(&w.obs)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(
                obs_dev <= 1e-6,
                "{stem} step {}: observation deviation {obs_dev:e}",
                g.step
            );
            assert_eq!(
                (g.terminated, g.truncated),
                (w.terminated, w.truncated),
                "{stem} step {}",
                g.step
            );
        }
    }
    assert_eq!(scenes, 4, "the harness should have generated 4 scenes");
}
