//! What a `DatasetWriter` holds between appends, at two widths with the same bytes per
//! append. A Parquet footer keeps one metadata record per column chunk until `finish`; with
//! every observation feature its own column, an append at obs_dim 4096 left 6.7 MiB behind
//! (+268 MiB over 40 appends, measured before wide vectors became one list column and small
//! appends were gathered into row groups). Now the writer's memory stays flat however many
//! appends: asserted between the 40th and the 120th append (about 0.9 GiB of temporary files,
//! 4 s here). Its own test binary, so that the RSS is this scenario's; figures with
//! `cargo test -p rci-data --test footer_memory -- --nocapture`. The label path's bound is
//! asserted end to end in tests/e2e/tests/label_memory.rs.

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
fn the_writer_holds_the_same_memory_however_many_appends() {
    let dir = tempfile::tempdir().unwrap();
    // the same bytes per append (about 4 MiB) at two widths
    for (obs, rows) in [(8usize, 40_000usize), (4096, 120)] {
        let path = dir.path().join(format!("w{obs}.parquet"));
        let mut w = DatasetWriter::create(&path, obs, 2, &WriteOptions::default()).unwrap();
        w.append(&window(obs, rows, 0)).unwrap();
        let base = rss_kb();
        let (first, last) = (40u64, 120u64);
        let mut at_first = 0;
        for id in 1..=last {
            w.append(&window(obs, rows, id)).unwrap();
            if id == first {
                at_first = rss_kb();
            }
        }
        let at_last = rss_kb();
        let mib = |kb: u64| kb as f64 / 1024.0;
        println!(
            "obs_dim {obs}: appends of {rows} rows ({:.1} MiB of steps each): RSS +{:.1} MiB after \
             {first}, +{:.1} MiB after {last} ({} columns in a per-component layout)",
            (rows * rci_core::row_bytes(obs, 2)) as f64 / 1048576.0,
            mib(at_first.saturating_sub(base)),
            mib(at_last.saturating_sub(base)),
            2 * obs + 12
        );
        // before: +536 MiB over these 80 appends at obs_dim 4096
        assert!(
            at_last.saturating_sub(at_first) < 24 * 1024,
            "obs_dim {obs}: RSS grew by {:.1} MiB over {} appends",
            mib(at_last.saturating_sub(at_first)),
            last - first
        );
        drop(w);
    }
}
