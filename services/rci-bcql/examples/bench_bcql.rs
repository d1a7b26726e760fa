//! Update throughput of Faithful vs Fused at the paper's Highway shapes and at `quick`.
//!
//! `cargo run -p rci-bcql --example bench_bcql -- [updates_paper] [updates_quick] [threads]`
//! (defaults 10, 40, 2). Prints one JSON line per run.

use rci_bcql::{BcqlConfig, Implementation, bench_updates};

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("numeric arguments"))
        .collect();
    let paper_updates = args.first().copied().unwrap_or(10);
    let quick_updates = args.get(1).copied().unwrap_or(40);
    if let Some(&t) = args.get(2) {
        tch::set_num_threads(t as i32);
    }
    let (s, a) = (35, 2);
    for (name, base, updates) in [
        ("paper_highway", BcqlConfig::paper_highway(), paper_updates),
        ("quick", BcqlConfig::quick(), quick_updates),
    ] {
        if updates == 0 {
            continue;
        }
        for imp in [Implementation::Faithful, Implementation::Fused] {
            let cfg = BcqlConfig {
                implementation: imp,
                ..base.clone()
            };
            let r = bench_updates(&cfg, s, a, updates);
            let mut v = serde_json::to_value(&r).expect("serializable");
            v["config"] = serde_json::Value::from(name);
            println!("{v}");
        }
    }
}
