//! One stack's throughput at the default preset's sizes (what `rci bench --stacked-only`
//! measures for every K), for profiling one K under `perf`:
//!
//! `cargo run --release -p rci-bcql --example bench_stacked -- [k] [updates] [threads]`
//! (defaults 16, 40, all). Prints run·updates/s and the GFLOP/s the update performs.

use rci_bcql::{BcqlConfig, Implementation, bench_stacked, stacked_flops_per_update};

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("numeric arguments"))
        .collect();
    let k = args.first().copied().unwrap_or(16);
    let updates = args.get(1).copied().unwrap_or(40);
    if let Some(&t) = args.get(2) {
        tch::set_num_threads(t as i32);
    }
    // rci_pipeline's default preset (that crate depends on this one): 64x64 critics and actor,
    // VAE 128, the Fused update.
    let cfg = BcqlConfig {
        critic_hidden: vec![64, 64],
        actor_hidden: vec![64, 64],
        vae_hidden: 128,
        implementation: Implementation::Fused,
        ..BcqlConfig::quick()
    };
    let r = bench_stacked(&cfg, 35, 2, k, updates);
    let gflops = r * stacked_flops_per_update(&cfg, 35, 2) / 1e9;
    println!("K = {k}: {r:.1} run·updates/s, {gflops:.1} GFLOP/s");
}
