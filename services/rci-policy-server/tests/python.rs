//! Against the real outside packages, from the test-reference venv (`RCI_PYTHON`, made by
//! scripts/setup.sh): plain PyTorch loads an export into `examples/python/rci_policy.py`'s
//! module and acts as Rust does; `examples/python/drive_highway.py` drives highway-env from
//! PyPI with a served policy over grpcio. torch comes from the project's libtorch wheel
//! (`LIBTORCH`'s parent). A missing package skips the test, or fails it when `CI` is set.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use rci_bcql::EvalLatent;
use rci_policy_server::{BatchOptions, PolicyStore};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn python() -> Command {
    let mut cmd = Command::new(std::env::var("RCI_PYTHON").unwrap_or_else(|_| "python3".into()));
    if let Ok(lt) = std::env::var("LIBTORCH")
        && let Some(site) = Path::new(&lt).parent()
    {
        cmd.env("TORCH_SITE", site);
    }
    cmd.current_dir(root());
    cmd
}

/// Whether the venv imports `modules` (torch through TORCH_SITE); otherwise skip, or fail
/// under CI.
fn have(modules: &str) -> bool {
    let code = format!(
        "import os, sys\nif os.environ.get('TORCH_SITE'): sys.path.append(os.environ['TORCH_SITE'])\nimport {modules}"
    );
    let ok = python()
        .args(["-c", &code])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        let why = format!("the test venv cannot import {modules} (run scripts/setup.sh)");
        assert!(std::env::var_os("CI").is_none(), "{why}");
        eprintln!("SKIPPED: {why} (set CI=1 to make this a failure)");
    }
    ok
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success() && stdout.contains("OK"),
        "{cmd:?} failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{stdout}");
    stdout
}

#[test]
fn plain_pytorch_loads_the_export_and_acts_as_rust_does() {
    if !have("torch, safetensors") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run-export");
    let (s, a, n) = (35, 2, 50);
    let l = common::trained_run(&dir, s, a, 3, serde_json::json!({"env": "highway"}));
    let file = tmp.path().join("policy.safetensors");
    rci_policy_server::export(&dir, &file).unwrap();
    let obs = common::states(n, s);
    let mut actions = vec![0f32; n * a];
    l.agent().act_with(EvalLatent::Zero, &obs, n, &mut actions);
    // the training's own rule (best of 10 by the critics) on latents drawn here
    let agent = l.agent();
    assert_eq!(agent.latent, EvalLatent::BEST_OF_10);
    let k = 10;
    let z: Vec<f32> = (0..n * k * 2 * a)
        .map(|i| (((i * 104_729) % 1000) as f32 / 1000.0) - 0.5)
        .collect();
    let mut best = vec![0f32; n * a];
    agent.act_latents(k, &z, &obs, n, &mut best);
    assert_ne!(best, actions);
    let io = serde_json::json!({
        "obs": obs.chunks(s).collect::<Vec<_>>(),
        "actions": actions.chunks(a).collect::<Vec<_>>(),
        "z": z,
        "best": best.chunks(a).collect::<Vec<_>>(),
    });
    let io_path = tmp.path().join("io.json");
    std::fs::write(&io_path, io.to_string()).unwrap();
    let out = run_ok(
        python()
            .arg("tests/interop/policy_check.py")
            .arg(&file)
            .arg(&io_path),
    );
    assert!(out.contains("run run-export"), "{out}");
}

#[test]
fn the_example_drives_highway_env_with_a_served_policy() {
    if !have("grpc, grpc_tools, highway_env") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let env = serde_json::to_value(rci_envs::EnvConfig::Highway(Default::default())).unwrap();
    let obs_dim = 5 * 7;
    common::trained_run(&tmp.path().join("run-drive"), obs_dim, 2, 4, env);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let listener = rt
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = rt.spawn(rci_policy_server::serve(
        listener,
        PolicyStore::runs(tmp.path(), Some("run.json")),
        BatchOptions::default(),
        None,
        async {
            let _ = stopped.await;
        },
    ));
    let out = run_ok(python().args([
        "examples/python/drive_highway.py",
        "--addr",
        &addr.to_string(),
        "--run-id",
        "run-drive",
        "--episodes",
        "2",
        "--max-steps",
        "8",
    ]));
    assert!(out.contains("episode 1: return"), "{out}");
    let _ = stop.send(());
    rt.block_on(server).unwrap().unwrap();
}
