//! Forward-pass throughput of the decomposition LSTM (length 40, input 37, hidden 64).
//! Compare with `benchmarks/lstm_inference.py` (PyTorch nn.LSTM, same shapes).
//!
//! `cargo run -p rci-decomp --example bench_inference [--release]`

use rci_decomp::{CellKind, bench_inference, bench_inference_cell};

fn main() {
    let info = rci_nn::torch_info();
    println!("device {} threads {}", info.device, info.threads);
    let sizes = [1, 64, 1024];
    let lstm = bench_inference(&sizes, 40, 37, 64);
    let rudder = bench_inference_cell(CellKind::Rudder, &sizes, 40, 37, 64);
    let base = lstm[0].1;
    for ((b, l), (_, r)) in lstm.iter().zip(&rudder) {
        println!(
            "batch {b:5}: lstm {l:10.0} traj/s ({:5.1}x batch-1)   rudder cell {r:10.0} traj/s",
            l / base
        );
    }
}
