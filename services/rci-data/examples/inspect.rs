//! `cargo run -p rci-data --example inspect -- DATASET.parquet`: print a dataset's metadata
//! (footer only), then read it whole and print its size.

fn main() {
    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: inspect DATASET.parquet");
        std::process::exit(2);
    };
    let path = std::path::Path::new(&path);
    let run = || -> Result<(), rci_data::DataError> {
        let (meta, stats) = rci_data::read_meta(path)?;
        println!(
            "{}",
            serde_json::to_string_pretty(&meta).unwrap_or_default()
        );
        if let Some(s) = stats {
            println!(
                "stats: {} episodes, {} steps, unsafe share {:.3}",
                s.all.episodes, s.all.steps, s.all.unsafe_share
            );
        }
        let (batch, _) = rci_data::read_dataset(path)?;
        println!(
            "read {} rows, {} episodes",
            batch.len(),
            batch.num_episodes()
        );
        Ok(())
    };
    if let Err(e) = run() {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
