//! The learners' rows of `rci bench`: BCQ-L updates/s (OSRL-faithful and fused) against
//! OSRL's computation in PyTorch, LSTM inference against nn.LSTM, PPO env steps/s while
//! training, and the learner's peak memory on 1,000,000 transitions. The PyTorch references
//! run in the same command, on the same machine, right after the Rust side.

use std::process::Command;

use comfy_table::Table;
use rci_bcql::{
    BcqlConfig, Implementation, bench_side_by_side, bench_stacked, bench_stacks_side_by_side,
    bench_updates, stacked_flops_per_update,
};
use rci_decomp::{CellKind, bench_inference_cell};
use rci_nn::MatmulPrecision;

/// The pinned torch wheel's site directory (the parent of the LIBTORCH the build used), for
/// the PyTorch reference scripts.
fn torch_pythonpath() -> Option<String> {
    let lib = option_env!("LIBTORCH")?;
    Some(std::path::Path::new(lib).parent()?.display().to_string())
}

pub(crate) fn python(script: &str, args: &[String]) -> anyhow::Result<String> {
    let py = option_env!("RCI_PYTHON").unwrap_or("python3");
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../benchmarks/");
    let mut cmd = Command::new(py);
    cmd.arg(format!("{path}{script}")).args(args);
    if let Some(p) = torch_pythonpath() {
        cmd.env("PYTHONPATH", p);
    }
    crate::stdout_of(cmd)
}

pub fn rows(t: &mut Table, quick: bool, ceiling_gflops: f64) {
    bcql_rows(t, quick, ceiling_gflops);
    stacked_rows(t, quick, ceiling_gflops, true);
    other_rows(t, quick, ceiling_gflops);
}

/// BCQ-L updates/s at the paper's Highway shapes and the quick preset: both code paths in
/// f32, Fused with bf16 operands, and OSRL's update in PyTorch (f32 and autocast bf16).
pub fn bcql_rows(t: &mut Table, quick: bool, ceiling_gflops: f64) {
    let threads = rci_nn::torch_info().threads;
    // BCQ-L: the paper's Highway shapes and the quick preset, both code paths, then PyTorch.
    for (name, base, updates, vae) in [
        (
            "paper Highway",
            BcqlConfig::paper_highway(),
            if quick { 3 } else { 12 },
            750,
        ),
        (
            "quick",
            BcqlConfig::quick(),
            if quick { 10 } else { 60 },
            256,
        ),
    ] {
        let mut rust = Vec::new();
        // f32 both code paths, then Fused with bf16 operands (f32 master weights and Adam).
        for (imp, mm) in [
            (Implementation::Faithful, MatmulPrecision::F32),
            (Implementation::Fused, MatmulPrecision::F32),
            (Implementation::Fused, MatmulPrecision::Bf16),
        ] {
            let cfg = BcqlConfig {
                implementation: imp,
                matmul: mm,
                ..base.clone()
            };
            let r = bench_updates(&cfg, 35, 2, updates);
            let label = match mm {
                MatmulPrecision::Bf16 => format!(
                    "BCQ-L {name}, {imp:?} bf16 ({})",
                    rci_nn::bf16_units().unwrap_or("no bf16 units: emulated, slow")
                ),
                _ => format!("BCQ-L {name}, {imp:?}"),
            };
            t.add_row(vec![
                label,
                format!("{:.2}", r.updates_per_s),
                "updates/s".into(),
                format!(
                    "{:.1} GFLOP/update, {:.0} GFLOP/s = {:.0}% of the matmul ceiling",
                    r.flops_per_update / 1e9,
                    r.achieved_gflops,
                    100.0 * r.achieved_gflops / ceiling_gflops
                ),
            ]);
            rust.push(r.updates_per_s);
        }
        let args: Vec<String> = [
            "--vae-hidden",
            &vae.to_string(),
            "--updates",
            &updates.to_string(),
            "--threads",
            &threads.to_string(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let run_py = |extra: &[&str]| {
            let mut args = args.clone();
            args.extend(extra.iter().map(|s| s.to_string()));
            python("bcql_update.py", &args).and_then(|o| {
                let v: serde_json::Value = serde_json::from_str(o.trim())?;
                Ok(v)
            })
        };
        match run_py(&[]) {
            Ok(v) => {
                let py = v["updates_per_s"].as_f64().unwrap_or(f64::NAN);
                t.add_row(vec![
                    format!("  PyTorch (OSRL's update), {name}"),
                    format!("{py:.2}"),
                    "updates/s".into(),
                    format!(
                        "Faithful {:.2}x, Fused {:.2}x, Fused bf16 {:.2}x PyTorch f32; {} GFLOP/s",
                        rust[0] / py,
                        rust[1] / py,
                        rust[2] / py,
                        v["achieved_gflops"]
                    ),
                ]);
            }
            Err(e) => {
                t.add_row(vec![
                    format!("  PyTorch (OSRL's update), {name}"),
                    "-".into(),
                    String::new(),
                    format!("not run: {e}"),
                ]);
            }
        }
        if let Ok(v) = run_py(&["--bf16"]) {
            let py = v["updates_per_s"].as_f64().unwrap_or(f64::NAN);
            t.add_row(vec![
                format!("  PyTorch autocast bf16, {name}"),
                format!("{py:.2}"),
                "updates/s".into(),
                format!("Fused bf16 {:.2}x PyTorch bf16", rust[2] / py),
            ]);
        }
    }
}

/// LSTM inference, PPO and the learner's memory.
fn other_rows(t: &mut Table, quick: bool, ceiling_gflops: f64) {
    // LSTM inference at the decomposition's shapes.
    let sizes = [1usize, 64, 1024];
    let py = python("lstm_inference.py", &[]).ok().map(|o| {
        o.lines()
            .filter_map(|l| {
                let (b, rest) = l.strip_prefix("batch")?.split_once(':')?;
                let rate: f64 = rest.split_whitespace().next()?.parse().ok()?;
                Some((b.trim().parse::<usize>().ok()?, rate))
            })
            .collect::<Vec<_>>()
    });
    for cell in [CellKind::Lstm, CellKind::Rudder] {
        let r = bench_inference_cell(cell, &sizes, 40, 37, 64);
        for &(b, rate) in &r {
            let reference = py
                .as_ref()
                .and_then(|p| p.iter().find(|x| x.0 == b))
                .filter(|_| cell == CellKind::Lstm);
            let note = match reference {
                Some(&(_, p)) => format!("PyTorch nn.LSTM {p:.0} (ours {:.2}x)", rate / p),
                None => String::new(),
            };
            t.add_row(vec![
                format!("{cell:?} inference, batch {b} (len 40, in 37, hidden 64)"),
                format!("{rate:.0}"),
                "traj/s".into(),
                format!("{:.1}x batch-1; {note}", rate / r[0].1),
            ]);
        }
    }
    // Physical bound: 2 * 40 * (37 + 64) * 256 FLOP per trajectory at the ceiling.
    let per_traj = 2.0 * 40.0 * (37.0 + 64.0) * 256.0;
    t.add_row(vec![
        "  LSTM bound at the matmul ceiling".into(),
        format!("{:.0}", ceiling_gflops * 1e9 / per_traj),
        "traj/s".into(),
        format!("{:.2} MFLOP per trajectory", per_traj / 1e6),
    ]);

    // PPO: env steps/s while training (rollout + updates), quick preset on highway.
    let mut cfg = rci_ppo::PpoConfig::quick(rci_envs::EnvKind::Highway);
    cfg.total_timesteps = if quick { cfg.n_steps } else { 4 * cfg.n_steps };
    let mut sps = 0.0;
    let env = rci_envs::EnvConfig::default_for(rci_envs::EnvKind::Highway);
    match rci_ppo::train(&env, &cfg, &mut |l| sps = l.env_steps_per_s) {
        Ok(_) => t.add_row(vec![
            "PPO training, highway (quick preset)".into(),
            format!("{sps:.0}"),
            "env steps/s".into(),
            format!("{} steps incl. updates", cfg.total_timesteps),
        ]),
        Err(e) => t.add_row(vec![
            "PPO training".into(),
            "-".into(),
            String::new(),
            e.to_string(),
        ]),
    };

    // Peak memory of the learner on 1M transitions, in a fresh process so the high-water
    // mark is the learner's alone.
    let exe = std::env::current_exe().ok();
    let mem = exe.and_then(|exe| {
        let out = Command::new(exe)
            .args(["bench-memory", "--transitions", "1000000"])
            .output()
            .ok()?;
        out.status
            .success()
            .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
    });
    t.add_row(vec![
        "BCQ-L peak memory, 1,000,000 transitions (paper Highway)".into(),
        mem.clone().unwrap_or("-".into()),
        "MiB".into(),
        "peak RSS of a process that loads the data, builds the learner, runs 5 updates".into(),
    ]);
}

/// The `bench-memory` child: build a paper-Highway learner on `n` random transitions, run a
/// few updates, print the peak RSS (VmHWM) in MiB.
pub fn learner_memory(n: usize) -> anyhow::Result<()> {
    let cfg = BcqlConfig::paper_highway();
    let device = rci_nn::default_device();
    let data = rci_bcql::Dataset::random(n, 35, 2, 0, device);
    let mut l = rci_bcql::Bcql::new(cfg, 35, 2, 10.0, device)?;
    for _ in 0..5 {
        let _ = l.update(&data);
    }
    let status = std::fs::read_to_string("/proc/self/status")?;
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .ok_or_else(|| anyhow::anyhow!("no VmHWM in /proc/self/status"))?;
    println!("{:.0}", kb / 1024.0);
    Ok(())
}

/// Stacked runs at the default preset's sizes (the sweep's runs): K runs as one model against
/// one run alone (what K runs one after another each reach), in the same process.
pub fn stacked_rows(t: &mut Table, quick: bool, ceiling_gflops: f64, with_python: bool) {
    let default = rci_pipeline::PipelineConfig::for_preset(
        rci_pipeline::Preset::Default,
        rci_envs::EnvKind::Highway,
    )
    .bcql;
    let single = bench_updates(&default, 35, 2, if quick { 20 } else { 150 });
    let alone = single.updates_per_s;
    t.add_row(vec![
        "BCQ-L default preset, one run alone".into(),
        format!("{alone:.1}"),
        "updates/s".into(),
        format!(
            "K runs one after another: the same run·updates/s; {:.0} GFLOP/s = {:.0}% of the \
             f32 ceiling",
            single.achieved_gflops,
            100.0 * single.achieved_gflops / ceiling_gflops
        ),
    ]);
    // OSRL's update in PyTorch at the same sizes, in this run: what one run costs there.
    let osrl = if with_python {
        let args: Vec<String> = [
            ("--vae-hidden", default.vae_hidden),
            ("--hidden", default.critic_hidden[0]),
            ("--batch", default.batch_size),
            ("--samples", default.sample_action_num),
            ("--num-q", default.num_q),
            ("--updates", if quick { 5 } else { 60 }),
            ("--threads", rci_nn::torch_info().threads as usize),
        ]
        .iter()
        .flat_map(|(k, v)| [k.to_string(), v.to_string()])
        .collect();
        python("bcql_update.py", &args).and_then(|o| {
            let v: serde_json::Value = serde_json::from_str(o.trim())?;
            v["updates_per_s"]
                .as_f64()
                .ok_or_else(|| anyhow::anyhow!("no updates_per_s in {o}"))
        })
    } else {
        Err(anyhow::anyhow!("--no-python"))
    };
    match &osrl {
        Ok(py) => t.add_row(vec![
            "  PyTorch (OSRL's update), default preset".into(),
            format!("{py:.1}"),
            "updates/s".into(),
            format!("one run alone is {:.2}x", alone / py),
        ]),
        Err(e) => t.add_row(vec![
            "  PyTorch (OSRL's update), default preset".into(),
            "-".into(),
            String::new(),
            format!("not run: {e}"),
        ]),
    };
    // What the pipeline did before stacking: two runs side by side, one thread each.
    let pair = bench_side_by_side(&default, 35, 2, 2, if quick { 20 } else { 150 });
    t.add_row(vec![
        "  two runs side by side, one thread each".into(),
        format!("{pair:.1}"),
        "run·updates/s".into(),
        format!("{:.2}x one run alone", pair / alone),
    ]);
    let mut k16 = 0.0;
    for k in [1usize, 3, 10, 15, 16, 20, 75] {
        let updates = if quick { 3 } else { (600 / k).clamp(8, 150) };
        // The ceiling again just before the row, the higher of the two: on a shared machine
        // a neighbour's load can sink one reading of it, and a low ceiling inflates the %.
        let ceiling = ceiling_gflops.max(rci_nn::matmul_gflops(
            2048,
            if quick { 1 } else { 3 },
            rci_nn::default_device(),
            rci_nn::Matmul::F32,
        ));
        let r = bench_stacked(&default, 35, 2, k, updates);
        if k == 16 {
            k16 = r;
        }
        let gflops = r * stacked_flops_per_update(&default, 35, 2) / 1e9;
        let vs_osrl = match &osrl {
            Ok(py) => format!(", {:.2}x OSRL", r / py),
            Err(_) => String::new(),
        };
        t.add_row(vec![
            format!("  stacked, K = {k}"),
            format!("{r:.1}"),
            "run·updates/s".into(),
            format!(
                "{:.2}x K runs alone, {:.2}x two side by side{vs_osrl}; {gflops:.0} GFLOP/s = \
                 {:.0}% of the f32 ceiling ({ceiling:.0})",
                r / alone,
                r / pair,
                100.0 * gflops / ceiling
            ),
        ]);
    }
    // The sweep's schedule: its 16 runs as two stacks of 8, one libtorch thread each.
    let two = bench_stacks_side_by_side(&default, 35, 2, 8, 2, if quick { 3 } else { 75 });
    t.add_row(vec![
        "  two stacks of 8 side by side, one thread each".into(),
        format!("{two:.1}"),
        "run·updates/s".into(),
        format!(
            "{:.2}x one stack of 16 on every thread, {:.2}x one run alone",
            two / k16,
            two / alone
        ),
    ]);
    let updates = if quick { 3 } else { 40 };
    let bf16 = rci_bcql::BcqlConfig {
        matmul: MatmulPrecision::Bf16,
        ..default.clone()
    };
    let r = bench_stacked(&bf16, 35, 2, 15, updates);
    let r32 = bench_stacked(&default, 35, 2, 15, updates);
    t.add_row(vec![
        "  stacked, K = 15, bf16 operands".into(),
        format!("{r:.1}"),
        "run·updates/s".into(),
        format!("{:.2}x the same stack in f32 ({r32:.1})", r / r32),
    ]);
}
