//! The benchmarks behind `rci bench`: one table of throughput figures, each beside its
//! reference in the same run (the machine's matmul ceiling, highway-env, OSRL's PyTorch
//! update, nn.LSTM, memcpy, the in-process call), so ratios stay meaningful on a shared,
//! noisy machine. The CLI only parses flags into [`Options`]; everything measured lives here,
//! and so do the dependencies only benchmarks need (the in-process cluster, the shm bench).
//! A benchmark is an edge of the system, like a binary: it reports failures with `anyhow`.

mod env_rpc;
mod learners;
mod policy;
mod system;

use std::path::PathBuf;
use std::process::Command;

use comfy_table::{Table, presets::UTF8_FULL_CONDENSED};
use rci_envs::{EnvConfig, EnvKind, highway, reach};
use rci_rollout::{GenerateConfig, PolicyMix, generate};

pub use learners::learner_memory;

/// Which rows to measure (`rci bench`'s flags).
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Smaller workloads (for a smoke run).
    pub quick: bool,
    /// Skip the Python highway-env reference.
    pub no_python: bool,
    /// Skip the learner rows (BCQ-L, LSTM, PPO, memory).
    pub no_learners: bool,
    /// Skip the system rows (bulk transfer, job throughput, redistributor batching).
    pub no_system: bool,
    /// Only the system rows.
    pub system_only: bool,
    /// Only the stacked BCQ-L rows (K runs as one model against one run alone).
    pub stacked_only: bool,
    /// Only the matmul ceilings and the BCQ-L update rows (f32, bf16, PyTorch beside them).
    pub bcql_only: bool,
    /// Only the policy-serving rows.
    pub policy_only: bool,
    /// Only the env-protocol rows.
    pub env_rpc_only: bool,
    /// Where the Parquet round trip writes its scratch file.
    pub scratch: PathBuf,
}

/// Measure the rows `a` asks for and print them as one table.
pub fn run(a: &Options) -> anyhow::Result<()> {
    let scale = if a.quick { 10 } else { 1 };
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED);
    t.set_header(vec!["what", "figure", "unit", "note"]);

    if a.policy_only {
        policy::rows(&mut t, a.quick, !a.no_python);
        println!("{t}");
        return Ok(());
    }
    if a.env_rpc_only {
        env_rpc::rows(&mut t, a.quick, !a.no_python);
        println!("{t}");
        return Ok(());
    }
    if a.system_only {
        system::rows(&mut t, a.quick);
        policy::rows(&mut t, a.quick, !a.no_python);
        env_rpc::rows(&mut t, a.quick, !a.no_python);
        println!("{t}");
        return Ok(());
    }
    // The machine's float32 ceiling first, so every GFLOP/s below compares with this run's.
    let reps = if a.quick { 2 } else { 8 };
    let device = rci_nn::default_device();
    let g = rci_nn::matmul_gflops(2048, reps, device, rci_nn::Matmul::F32);
    t.add_row(vec![
        "f32 matmul 2048^3 (libtorch)".into(),
        format!("{g:.0}"),
        "GFLOP/s".into(),
        format!("{device:?}, {} threads: the ceiling", tch_threads()),
    ]);
    let g16 = rci_nn::matmul_gflops(2048, reps, device, rci_nn::Matmul::Bf16);
    t.add_row(vec![
        "bf16 matmul 2048^3 (libtorch)".into(),
        format!("{g16:.0}"),
        "GFLOP/s".into(),
        format!(
            "{:.1}x f32; bf16 units: {}; `auto` picks {}",
            g16 / g,
            rci_nn::bf16_units().unwrap_or("none"),
            rci_nn::MatmulPrecision::Auto.resolve(device).name()
        ),
    ]);

    if a.stacked_only {
        crate::learners::stacked_rows(&mut t, a.quick, g, !a.no_python);
        println!("{t}");
        return Ok(());
    }
    if a.bcql_only {
        crate::learners::bcql_rows(&mut t, a.quick, g);
        println!("{t}");
        return Ok(());
    }
    let hw = best_of(3, || highway::bench_steps(20_000 / scale, 1));
    t.add_row(vec![
        "highway env, 1 core".into(),
        format!("{hw:.0}"),
        "steps/s".into(),
        "50 vehicles, 15 frames/step".to_string(),
    ]);
    let frames = hw * 15.0 * 51.0;
    let floor_ns = libm_floor_ns(2_000_000 / scale);
    t.add_row(vec![
        "  per vehicle-frame".into(),
        format!("{:.0}", 1e9 / frames),
        "ns".into(),
        format!(
            "{floor_ns:.0} ns of it is the 12 libm calls a frame needs: {:.1}x that floor",
            1e9 / frames / floor_ns
        ),
    ]);
    if !a.no_python {
        match python_highway_steps(if a.quick { 10 } else { 40 }) {
            Ok(py) => {
                t.add_row(vec![
                    "highway-env 1.12.1 (Python)".into(),
                    format!("{py:.1}"),
                    "steps/s".into(),
                    format!("native is {:.0}x", hw / py),
                ]);
            }
            Err(e) => {
                t.add_row(vec![
                    "highway-env 1.12.1 (Python)".into(),
                    "-".into(),
                    "".into(),
                    format!("not run: {e}"),
                ]);
            }
        }
    }
    let rc = best_of(3, || reach::bench_steps(5_000_000 / scale, 1));
    t.add_row(vec![
        "safe-reach env, 1 core".into(),
        format!("{rc:.0}"),
        "steps/s".into(),
        String::new(),
    ]);

    for kind in EnvKind::ALL {
        let episodes = match kind {
            EnvKind::Highway => 400 / scale as u64,
            EnvKind::Reach => 20_000 / scale as u64,
        };
        let cfg = GenerateConfig::new(
            EnvConfig::default_for(kind),
            PolicyMix::mixed(),
            episodes,
            0,
        );
        let start = std::time::Instant::now();
        let b = generate(&cfg, &|_| {})?;
        let secs = start.elapsed().as_secs_f64();
        t.add_row(vec![
            format!(
                "{kind} labeled generation, {} threads",
                rayon::current_num_threads()
            ),
            format!("{:.0}", b.len() as f64 / secs),
            "steps/s".into(),
            format!(
                "{:.0} episodes/s, mixed policy, incl. labeling",
                episodes as f64 / secs
            ),
        ]);
    }

    std::fs::create_dir_all(&a.scratch)?;
    let r = rci_data::bench_roundtrip(1_000_000 / scale, &a.scratch);
    t.add_row(vec![
        format!("parquet write, {} steps", 1_000_000 / scale),
        format!("{:.0}", r.write_mb_s),
        "MB/s".into(),
        "of in-memory columns".into(),
    ]);
    t.add_row(vec![
        "parquet read".into(),
        format!("{:.0}", r.read_mb_s),
        "MB/s".into(),
        "to a validated batch".into(),
    ]);
    t.add_row(vec![
        "parquet size on disk".into(),
        format!("{:.1}", r.file_bytes as f64 / 1e6),
        "MB".into(),
        format!("{:.1} MB in memory", r.in_memory_bytes as f64 / 1e6),
    ]);

    if !a.no_learners {
        crate::learners::rows(&mut t, a.quick, g);
    }
    if !a.no_system {
        system::rows(&mut t, a.quick);
        policy::rows(&mut t, a.quick, !a.no_python);
        env_rpc::rows(&mut t, a.quick, !a.no_python);
    }
    println!("{t}");
    Ok(())
}

/// Nanoseconds for the transcendental calls one vehicle makes per frame (kinematics: tan,
/// atan, cos, sin, sin; state update: cos, sin; IDM: powf; steering control: asin, asin, atan,
/// tan), on inputs that vary so nothing is hoisted: the arithmetic floor of a frame.
fn libm_floor_ns(iters: usize) -> f64 {
    let start = std::time::Instant::now();
    let mut acc = 0.0f64;
    for i in 0..iters {
        let x = std::hint::black_box(0.1 + (i % 1000) as f64 * 1e-4);
        let beta = (0.5 * x.tan()).atan();
        acc += (x + beta).cos() + (x + beta).sin() + beta.sin();
        acc += x.cos() + x.sin();
        acc += (x * 0.9).powf(4.0 + x);
        acc += (x * 0.5).asin() + (x * 0.3).asin() + (2.0 * x.tan()).atan();
    }
    std::hint::black_box(acc);
    start.elapsed().as_secs_f64() * 1e9 / iters as f64
}

fn tch_threads() -> i32 {
    rci_nn::torch_info().threads
}

fn best_of(n: usize, mut f: impl FnMut() -> f64) -> f64 {
    (0..n).map(|_| f()).fold(0.0, f64::max)
}

/// The test-reference venv's Python: `RCI_PYTHON`, else the one the build was configured
/// with (scripts/setup.sh), so a bare `target/release/rci bench` finds highway-env too.
pub(crate) fn venv_python() -> String {
    std::env::var("RCI_PYTHON")
        .ok()
        .or_else(|| option_env!("RCI_PYTHON").map(String::from))
        .unwrap_or_else(|| "python3".into())
}

/// Steps/s of the real highway-env on the same configuration, through the reference venv.
fn python_highway_steps(steps: usize) -> anyhow::Result<f64> {
    let py = venv_python();
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/parity/bench_highway_env.py"
    );
    let mut cmd = Command::new(&py);
    cmd.arg(script).arg(steps.to_string());
    Ok(stdout_of(cmd)?.trim().parse()?)
}

/// A reference script's standard output; its last line of stderr when it fails.
pub(crate) fn stdout_of(mut cmd: Command) -> anyhow::Result<String> {
    let out = cmd.output()?;
    anyhow::ensure!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
            .lines()
            .last()
            .unwrap_or("failed")
    );
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}
