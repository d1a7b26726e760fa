//! `cargo run -p rci-data --example write_sample -- OUT.parquet [steps]`: write a synthetic
//! highway-shaped dataset (for trying readers such as tests/interop/read_with_pyarrow.py).

use rci_core::StopLabeler;
use rci_data::{DatasetMeta, synthetic_batch, write_dataset};

fn main() {
    let mut args = std::env::args().skip(1);
    let Some(out) = args.next() else {
        eprintln!("usage: write_sample OUT.parquet [steps]");
        std::process::exit(2);
    };
    let steps: usize = args
        .next()
        .map(|s| s.parse().expect("steps must be a number"))
        .unwrap_or(10_000);
    let batch = synthetic_batch(steps, 35, 2, 40, 1);
    let meta = DatasetMeta::new(
        "synthetic-highway",
        serde_json::json!({"ep_len": 40}),
        StopLabeler::default(),
        1,
        &batch,
    );
    match write_dataset(std::path::Path::new(&out), &batch, &meta) {
        Ok(r) => println!(
            "wrote {out}: {} rows, {} episodes, {} bytes",
            r.rows, r.episodes, r.bytes
        ),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}
