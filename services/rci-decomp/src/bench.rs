//! Forward-pass throughput of the sequence model (no grad), for the batch-size knob.

use std::time::Instant;

use tch::{Device, Kind, Tensor, nn};

use crate::config::CellKind;
use crate::model::{Net, init_weights};

/// Trajectories per second of the LSTM + head forward pass (no grad) on
/// [`rci_nn::default_device`], for sequences of `len` steps with `input` features and
/// `hidden` units, at each batch size. Each figure is the best of three timed runs of about
/// 0.3 s after a warm-up.
pub fn bench_inference(
    batch_sizes: &[usize],
    len: usize,
    input: usize,
    hidden: usize,
) -> Vec<(usize, f64)> {
    bench_inference_cell(CellKind::Lstm, batch_sizes, len, input, hidden)
}

/// [`bench_inference`] for either cell.
pub fn bench_inference_cell(
    cell: CellKind,
    batch_sizes: &[usize],
    len: usize,
    input: usize,
    hidden: usize,
) -> Vec<(usize, f64)> {
    let device = rci_nn::default_device();
    let vs = nn::VarStore::new(device);
    let net = Net::new(&vs, cell, input as i64, hidden as i64);
    init_weights(&vs, hidden, 0);
    let sync = || {
        if let Device::Cuda(i) = device {
            tch::Cuda::synchronize(i as i64);
        }
    };
    tch::no_grad(|| {
        batch_sizes
            .iter()
            .map(|&b| {
                let x = Tensor::randn([b as i64, len as i64, input as i64], (Kind::Float, device));
                // Warm-up, then size the timed runs from it.
                let start = Instant::now();
                let mut warm = 0u32;
                while warm < 3 || start.elapsed().as_secs_f64() < 0.05 {
                    let _ = net.forward(&x);
                    warm += 1;
                }
                sync();
                let per = start.elapsed().as_secs_f64() / f64::from(warm);
                let reps = ((0.3 / per).ceil() as u32).clamp(3, 100_000);
                let mut best = 0.0f64;
                for _ in 0..3 {
                    let t = Instant::now();
                    for _ in 0..reps {
                        let _ = net.forward(&x);
                    }
                    sync();
                    let rate = (b as f64 * f64::from(reps)) / t.elapsed().as_secs_f64();
                    best = best.max(rate);
                }
                (b, best)
            })
            .collect()
    })
}
