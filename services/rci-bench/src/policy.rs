//! `rci bench` policy-serving rows: actions/s of a BCQ-L policy (the paper's Highway
//! networks) called in process and over gRPC (`rci.v1.Policy` on loopback), at batch 1 and
//! 256, and 64 concurrent callers at batch 1 with merging on and off; two rows keep the
//! settings that lost (a 1 ms merge wait; accepted sockets with Nagle's algorithm on). The ratios against the
//! in-process call are the figures to read; absolute numbers move with the machine's load.

use std::time::{Duration, Instant};

use comfy_table::Table;
use rci_bcql::{Bcql, EvalLatent};
use rci_envs::EnvKind;
use rci_policy_server::{BatchOptions, PolicyStore};
use rci_proto::v1::ActRequest;
use rci_proto::v1::policy_client::PolicyClient;

const OBS: usize = 35;
const ACT: usize = 2;

fn states(n: usize) -> Vec<f32> {
    (0..n * OBS)
        .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
        .collect()
}

/// Actions per second of `f` (one call = `rows` actions), over at least `min` seconds.
fn rate(rows: usize, min: Duration, mut f: impl FnMut()) -> f64 {
    f();
    let t = Instant::now();
    let mut calls = 0;
    while t.elapsed() < min {
        f();
        calls += 1;
    }
    (calls * rows) as f64 / t.elapsed().as_secs_f64()
}

/// `with_python`: also the PyTorch rows (the exported module through the test venv).
pub fn rows(t: &mut Table, quick: bool, with_python: bool) {
    if let Err(e) = measure(t, quick, with_python) {
        t.add_row(vec!["policy serving".into(), "-".into(), "".into(), e]);
    }
}

fn measure(t: &mut Table, quick: bool, with_python: bool) -> Result<(), String> {
    let min = Duration::from_millis(if quick { 300 } else { 2000 });
    let dir = tempfile::tempdir().map_err(|e| format!("no scratch dir: {e}"))?;
    let mut cfg = rci_pipeline::LearnerPreset::Paper.config(EnvKind::Highway);
    cfg.matmul = rci_nn::MatmulPrecision::F32;
    let learner =
        Bcql::new(cfg, OBS, ACT, 1.0, rci_nn::default_device()).map_err(|e| e.to_string())?;
    learner
        .save(&dir.path().join("run-bench"))
        .map_err(|e| e.to_string())?;
    let agent = learner.agent();
    let mut local = Vec::new();
    for n in [1usize, 256] {
        let obs = states(n);
        let mut out = vec![0f32; n * ACT];
        let r = rate(n, min, || {
            agent.act_with(EvalLatent::Zero, &obs, n, &mut out)
        });
        local.push(r);
        t.add_row(vec![
            format!("policy act in process, batch {n}"),
            format!("{r:.0}"),
            "actions/s".into(),
            "BcqlAgent::act_with, paper Highway nets, f32".into(),
        ]);
    }
    if with_python {
        python_rows(t, dir.path(), min, &local);
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| format!("no runtime: {e}"))?;
    let grpc = |batch: BatchOptions,
                callers: usize,
                n: usize,
                nodelay: bool|
     -> Result<f64, String> {
        rt.block_on(async {
            let metrics = rci_service::Metrics::new("policy");
            let svc =
                rci_policy_server::service(PolicyStore::runs(dir.path(), None), batch, &metrics)
                    .map_err(|e| e.to_string())?;
            let l = tokio::net::TcpListener::bind("127.0.0.1:0")
                .await
                .map_err(|e| e.to_string())?;
            let addr = l.local_addr().map_err(|e| e.to_string())?;
            let router = rci_service::server().add_service(svc);
            // without TCP_NODELAY on accepted sockets: what the services did before
            let server = if nodelay {
                tokio::spawn(router.serve_with_incoming(rci_service::incoming(l)))
            } else {
                let plain = tokio_stream::wrappers::TcpListenerStream::new(l);
                tokio::spawn(router.serve_with_incoming(plain))
            };
            let client = PolicyClient::connect(format!("http://{addr}"))
                .await
                .map_err(|e| e.to_string())?;
            let req = ActRequest {
                run_id: "run-bench".into(),
                observations: states(n),
                rows: n as u32,
                deterministic: true,
            };
            // warm up: load the policy
            client
                .clone()
                .act(req.clone())
                .await
                .map_err(|e| e.to_string())?;
            let start = Instant::now();
            let mut tasks = Vec::new();
            for _ in 0..callers {
                let (mut c, req) = (client.clone(), req.clone());
                tasks.push(tokio::spawn(async move {
                    let mut calls = 0usize;
                    while start.elapsed() < min {
                        c.act(req.clone()).await.map_err(|e| e.to_string())?;
                        calls += 1;
                    }
                    Ok::<usize, String>(calls)
                }));
            }
            let mut calls = 0;
            for task in tasks {
                calls += task.await.map_err(|e| e.to_string())??;
            }
            let r = (calls * n) as f64 / start.elapsed().as_secs_f64();
            server.abort();
            Ok(r)
        })
    };
    let merging = BatchOptions::default();
    let lone = BatchOptions {
        max_rows: 1,
        max_wait: Duration::ZERO,
    };
    // the 1 ms rows: what waiting for more calls buys (nothing, measured: the default waits 0)
    let waiting = BatchOptions {
        max_wait: Duration::from_millis(1),
        ..merging
    };
    // (row, merging, callers, rows per call, TCP_NODELAY on accepted sockets)
    let cases = [
        ("batch 1, 1 caller", merging, 1, 1, true),
        ("batch 1, 1 caller, 1 ms wait", waiting, 1, 1, true),
        ("batch 256, 1 caller", merging, 1, 256, true),
        ("batch 256, 1 caller, Nagle on", merging, 1, 256, false),
        ("batch 1, 64 callers, merging off", lone, 64, 1, true),
        ("batch 1, 64 callers, merged", merging, 64, 1, true),
        (
            "batch 1, 64 callers, merged, 1 ms wait",
            waiting,
            64,
            1,
            true,
        ),
    ];
    for (what, batch, callers, n, nodelay) in cases {
        let what = format!("policy Act over gRPC, {what}");
        let base = if n == 1 { local[0] } else { local[1] };
        match grpc(batch, callers, n, nodelay) {
            Ok(r) => t.add_row(vec![
                what,
                format!("{r:.0}"),
                "actions/s".into(),
                format!("{:.2}x in process at batch {n}", r / base),
            ]),
            Err(e) => t.add_row(vec![what, "-".into(), "".into(), e]),
        };
    }
    Ok(())
}

/// The same policy in PyTorch, side by side: the exported nn.Module (z = 0) through
/// `benchmarks/policy_act.py`, timed by the same protocol.
fn python_rows(t: &mut Table, dir: &std::path::Path, min: Duration, local: &[f64]) {
    let file = dir.join("policy.safetensors");
    let py = rci_policy_server::export(&dir.join("run-bench"), &file)
        .map_err(anyhow::Error::from)
        .and_then(|()| {
            let args = [file.display().to_string(), min.as_secs_f64().to_string()];
            let out = crate::learners::python("policy_act.py", &args)?;
            Ok(serde_json::from_str::<serde_json::Value>(out.trim())?)
        });
    for (i, n) in [1usize, 256].into_iter().enumerate() {
        let what = format!("policy act in PyTorch, batch {n}");
        match &py {
            Ok(v) => {
                let r = v[format!("batch{n}")].as_f64().unwrap_or(f64::NAN);
                t.add_row(vec![
                    what,
                    format!("{r:.0}"),
                    "actions/s".into(),
                    format!(
                        "the exported nn.Module, torch {} with {} threads; Rust {:.2}x",
                        v["torch"].as_str().unwrap_or("?"),
                        v["threads"],
                        local[i] / r
                    ),
                ]);
            }
            Err(e) => {
                t.add_row(vec![what, "-".into(), "".into(), e.to_string()]);
            }
        }
    }
}
