//! `rci bench --env-rpc-only`: what rolling out over `rci.v1.Environment` costs. The same
//! generation in process and on the reference server (rci's simulators behind the protocol,
//! on loopback), then highway-env from PyPI stepped in Python alone and served by
//! `examples/python/env_server.py`, each pair in one run.

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::Instant;

use comfy_table::Table;
use rci_env_rpc::RemoteEnvConfig;
use rci_envs::{EnvConfig, EnvKind};
use rci_rollout::{Builtin, EnvSource, GenerateConfig, PolicyKind, PolicyMix, generate_with};

/// highway-v0 as the e2e test serves it: rci's Kinematics observation, light traffic.
const HIGHWAY_V0: &str = r#"{"config": {"action": {"type": "ContinuousAction"},
  "observation": {"type": "Kinematics", "vehicles_count": 5,
    "features": ["presence", "x", "y", "vx", "vy", "cos_h", "sin_h"],
    "normalize": true, "absolute": false, "order": "sorted", "see_behind": false, "clip": true},
  "vehicles_count": 15, "simulation_frequency": 5, "duration": 20}}"#;

pub fn rows(t: &mut Table, quick: bool, with_python: bool) {
    if let Err(e) = native_rows(t, quick) {
        t.add_row(vec![
            "env over rci.v1.Environment".into(),
            "-".into(),
            "".into(),
            e.to_string(),
        ]);
    }
    if with_python && let Err(e) = python_rows(t, quick) {
        t.add_row(vec![
            "highway-env over rci.v1.Environment".into(),
            "-".into(),
            "".into(),
            e.to_string(),
        ]);
    }
}

/// Steps/s of one generation (random policy, `slots` envs per block, one block per core).
fn steps_per_s<E: EnvSource>(
    env: E,
    episodes: u64,
    slots: usize,
    block: u64,
) -> anyhow::Result<(f64, rci_core::TrajectoryBatch)> {
    let mut cfg = GenerateConfig::new(env, PolicyMix::single(PolicyKind::Random), episodes, 1);
    cfg.envs_per_worker = slots;
    cfg.block_episodes = block;
    let start = Instant::now();
    let b = generate_with(&cfg, &Builtin, &|_| {})?;
    Ok((b.len() as f64 / start.elapsed().as_secs_f64(), b))
}

/// The reference server on a loopback port, on its own runtime thread.
fn reference_server() -> anyhow::Result<String> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
    let addr = listener.local_addr()?.to_string();
    listener.set_nonblocking(true)?;
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .expect("runtime");
        rt.block_on(async move {
            let l = tokio::net::TcpListener::from_std(listener).expect("listener");
            let _ = rci_env_rpc::serve(l, std::future::pending()).await;
        });
    });
    Ok(addr)
}

fn native_rows(t: &mut Table, quick: bool) -> anyhow::Result<()> {
    let addr = reference_server()?;
    for (kind, episodes) in [(EnvKind::Highway, 256u64), (EnvKind::Reach, 1024)] {
        let episodes = if quick { episodes / 8 } else { episodes };
        let native = EnvConfig::default_for(kind);
        let remote = RemoteEnvConfig {
            address: addr.clone(),
            name: kind.name().into(),
            config_json: String::new(),
            spec: rci_env_rpc::server::native_spec(&native),
        };
        for slots in [1usize, 16] {
            let block = (slots as u64 * 4).max(16);
            // Each best of 3: shared machines are noisy.
            let mut local = (0.0f64, None);
            let mut over = (0.0f64, None);
            for _ in 0..3 {
                let (r, b) = steps_per_s(native.clone(), episodes, slots, block)?;
                if r > local.0 {
                    local = (r, Some(b));
                }
                let (r, b) = steps_per_s(remote.clone(), episodes, slots, block)?;
                if r > over.0 {
                    over = (r, Some(b));
                }
            }
            let same = local.1 == over.1;
            t.add_row(vec![
                format!("{kind} rollout in process, {slots} slot(s) a block"),
                format!("{:.0}", local.0),
                "steps/s".into(),
                format!("{episodes} random episodes, one block per core"),
            ]);
            t.add_row(vec![
                format!("{kind} rollout over rci.v1.Environment, {slots} slot(s)"),
                format!("{:.0}", over.0),
                "steps/s".into(),
                format!(
                    "reference server on loopback; {:.2}x in process; same data: {}",
                    over.0 / local.0,
                    if same { "yes" } else { "NO" }
                ),
            ]);
        }
    }
    Ok(())
}

/// highway-env stepped alone in Python, then served by env_server.py and rolled out by the
/// same generation loop with one session (one block), so both step one env at a time.
fn python_rows(t: &mut Table, quick: bool) -> anyhow::Result<()> {
    let episodes: u64 = if quick { 2 } else { 8 };
    let kwargs = serde_json::to_string(&serde_json::from_str::<serde_json::Value>(HIGHWAY_V0)?)?;
    let out = crate::learners::python(
        "env_step.py",
        &[kwargs.clone(), episodes.to_string(), "1".into()],
    )?;
    let v: serde_json::Value = serde_json::from_str(out.trim())?;
    let direct = v["steps"].as_f64().unwrap_or(0.0) / v["seconds"].as_f64().unwrap_or(1.0);
    t.add_row(vec![
        "highway-env 1.12.1 stepped in Python".into(),
        format!("{direct:.1}"),
        "steps/s".into(),
        "15 vehicles at 5 Hz (the e2e test's config), random actions".into(),
    ]);

    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../examples/python/env_server.py"
    );
    let mut child = Command::new(crate::venv_python())
        .arg(script)
        .args([
            "--listen",
            "127.0.0.1:0",
            "--import",
            "highway_env",
            "--unsafe",
            "highway",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()?;
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().expect("piped")).read_line(&mut line)?;
    let addr = line.split_whitespace().nth(3).map(String::from);
    let result = (|| {
        let addr = addr.ok_or_else(|| anyhow::anyhow!("env_server.py said {line:?}"))?;
        let spec = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?
            .block_on(rci_env_rpc::describe(&addr, "highway-v0", HIGHWAY_V0))
            .map_err(anyhow::Error::msg)?;
        let remote = RemoteEnvConfig {
            address: addr,
            name: "highway-v0".into(),
            config_json: HIGHWAY_V0.into(),
            spec,
        };
        let (r, _) = steps_per_s(remote, episodes, 1, episodes)?;
        Ok::<_, anyhow::Error>(r)
    })();
    let _ = child.kill();
    let _ = child.wait();
    let r = result?;
    t.add_row(vec![
        "highway-env over rci.v1.Environment".into(),
        format!("{r:.1}"),
        "steps/s".into(),
        format!(
            "env_server.py, one session of 1 slot; {:.2}x stepped in Python",
            r / direct
        ),
    ]);
    Ok(())
}
