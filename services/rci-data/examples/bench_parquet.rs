//! `cargo run --release -p rci-data --example bench_parquet -- [steps] [compression] [dir]`
//!
//! compression: `snappy` (default, as `write_dataset`), `zstd1`, `zstd3`, `none`.
//! Five runs; prints each and the best write and read figures.

use rci_data::{Compression, WriteOptions, ZstdLevel, try_bench_roundtrip};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let steps: usize = args
        .get(1)
        .map(|s| s.parse().expect("steps must be a number"))
        .unwrap_or(1_000_000);
    let compression = match args.get(2).map(String::as_str).unwrap_or("snappy") {
        "zstd1" => Compression::ZSTD(ZstdLevel::try_new(1).expect("valid level")),
        "zstd3" => Compression::ZSTD(ZstdLevel::try_new(3).expect("valid level")),
        "snappy" => Compression::SNAPPY,
        "none" => Compression::UNCOMPRESSED,
        other => panic!("unknown compression {other}"),
    };
    let dir = args
        .get(3)
        .map(std::path::PathBuf::from)
        .unwrap_or_else(std::env::temp_dir);
    let options = WriteOptions {
        compression,
        ..WriteOptions::default()
    };
    // the machine may be shared: report every run and the best of them
    let mut best: Option<rci_data::BenchReport> = None;
    for _ in 0..5 {
        match try_bench_roundtrip(steps, &dir, &options) {
            Ok(r) => {
                println!("run  {compression:?}: {r}");
                let b = best.get_or_insert(r);
                b.write_mb_s = b.write_mb_s.max(r.write_mb_s);
                b.read_mb_s = b.read_mb_s.max(r.read_mb_s);
                b.write_secs = b.write_secs.min(r.write_secs);
                b.read_secs = b.read_secs.min(r.read_secs);
                b.roundtrip_ok &= r.roundtrip_ok;
            }
            Err(e) => {
                eprintln!("error: {e}");
                std::process::exit(1);
            }
        }
    }
    if let Some(b) = best {
        println!("best {compression:?}: {b}");
    }
}
