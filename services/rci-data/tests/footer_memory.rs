//! What a `DatasetWriter` holds between appends: the Parquet footer keeps one metadata
//! record per column per row group until `finish`, and every observation feature is its
//! own column, so the memory an append leaves behind grows with the width. Measured, not
//! asserted (an RSS figure is the process's, allocator included):
//! `cargo test -p rci-data --test footer_memory -- --ignored --nocapture`.

use rci_core::{RawEpisode, StopLabeler, TrajectoryBatch};
use rci_data::{DatasetWriter, WriteOptions};

fn rss_kb() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = s.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

fn window(obs: usize, rows: usize, id: u64) -> TrajectoryBatch {
    let raw = RawEpisode {
        observations: (0..rows * obs).map(|i| (i % 89) as f32 * 0.1).collect(),
        next_observations: (0..rows * obs).map(|i| (i % 83) as f32 * 0.1).collect(),
        actions: vec![0.5; rows * 2],
        rewards: vec![1.0; rows],
        terminated: vec![false; rows],
        truncated: (0..rows).map(|t| t + 1 == rows).collect(),
        gt_unsafe: vec![false; rows],
        gt_margin: vec![1.0; rows],
    };
    let mut b = TrajectoryBatch::new(obs, 2);
    let l = StopLabeler::new(0).label(&raw.gt_unsafe, id);
    b.push_labeled(&raw, &l, id, "user").unwrap();
    b
}

#[test]
#[ignore = "a measurement: run with --ignored --nocapture"]
fn footer_memory_per_appended_window() {
    let dir = tempfile::tempdir().unwrap();
    // the same bytes per window (about 4 MiB) at two widths
    for (obs, rows) in [(8usize, 40_000usize), (4096, 120)] {
        let path = dir.path().join(format!("w{obs}.parquet"));
        let mut w = DatasetWriter::create(&path, obs, 2, &WriteOptions::default()).unwrap();
        w.append(&window(obs, rows, 0)).unwrap();
        let base = rss_kb();
        let appends = 40u64;
        for id in 1..=appends {
            w.append(&window(obs, rows, id)).unwrap();
        }
        let grew = rss_kb().saturating_sub(base);
        let bytes = rows as u64 * rci_core::row_bytes(obs, 2) as u64 * appends;
        println!(
            "obs_dim {obs}: {appends} appends of {rows} rows ({:.1} MiB of steps each): RSS +{:.1} MiB \
             while the writer is open, {:.0} KiB per append ({} columns)",
            bytes as f64 / appends as f64 / 1048576.0,
            grew as f64 / 1024.0,
            grew as f64 / appends as f64,
            2 * obs + 12
        );
        drop(w);
    }
}
