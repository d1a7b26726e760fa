//! Tables printed for people.

use comfy_table::{Cell, ContentArrangement, Table, presets::UTF8_FULL_CONDENSED};
use rci_core::DatasetStats;
use rci_core::stats::GroupStats;

fn new_table(header: &[&str]) -> Table {
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED)
        .set_content_arrangement(ContentArrangement::Dynamic);
    t.set_header(header.iter().map(Cell::new));
    t
}

fn row(name: &str, g: &GroupStats) -> Vec<String> {
    vec![
        name.to_string(),
        g.episodes.to_string(),
        g.steps.to_string(),
        format!("{:.1}%", 100.0 * g.unsafe_share),
        format!("{:.1}%", 100.0 * g.true_unsafe_share),
        format!("{:.1}%", 100.0 * g.terminated_share),
        format!("{:.1}%", 100.0 * g.stop_at_step0_share),
        if g.stop_index.count > 0 {
            format!(
                "{:.0} / {:.0} / {:.0}",
                g.stop_index.p10, g.stop_index.p50, g.stop_index.p90
            )
        } else {
            "-".into()
        },
        format!("{:.2} ± {:.2}", g.returns.mean, g.returns.std),
        format!("{:.2} / {:.2}", g.returns.min, g.returns.max),
        format!("{:.1}", g.lengths.mean),
    ]
}

/// The statistics table of one dataset: all episodes, then one row per behaviour policy.
pub fn stats_table(s: &DatasetStats) -> Table {
    let mut t = new_table(&[
        "policy",
        "episodes",
        "steps",
        "unsafe (C=1)",
        "true unsafe",
        "crashed",
        "stop at t=0",
        "t* p10/p50/p90",
        "return mean ± sd",
        "return min/max",
        "mean len",
    ]);
    t.add_row(row("all", &s.all));
    for (p, g) in &s.by_policy {
        t.add_row(row(p, g));
    }
    t
}

/// A compact text histogram of t*, `bins` buckets wide.
pub fn stop_histogram(s: &DatasetStats, bins: usize) -> String {
    let h = &s.stop_histogram;
    if h.iter().all(|&c| c == 0) {
        return "no stopped episodes".into();
    }
    let width = h.len().div_ceil(bins.max(1)).max(1);
    let buckets: Vec<(usize, usize)> = h
        .chunks(width)
        .enumerate()
        .map(|(i, c)| (i * width, c.iter().sum()))
        .collect();
    let max = buckets.iter().map(|b| b.1).max().unwrap_or(1).max(1);
    let mut out = String::from("t* distribution (stopped episodes per step range)\n");
    for (start, count) in buckets {
        let bar = "#".repeat((40 * count).div_ceil(max));
        out.push_str(&format!(
            "  t={:>3}..{:<3} {:>6} {bar}\n",
            start,
            start + width - 1,
            count
        ));
    }
    out
}
