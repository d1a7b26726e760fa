//! Synthetic highway-shaped batches and a write/read throughput benchmark.

use std::path::Path;
use std::time::Instant;

use rand::{Rng as _, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rci_core::{EpisodeMeta, StopLabeler, TrajectoryBatch};

use crate::error::DataError;
use crate::meta::DatasetMeta;
use crate::read::read_dataset;
use crate::write::{WriteOptions, write_dataset_with};

/// The synthetic data's random stream (ChaCha8, as everywhere else in the workspace).
#[derive(Debug, Clone)]
struct Rng(ChaCha8Rng);

impl Rng {
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        self.0.random_range(lo..hi)
    }

    fn below(&mut self, n: usize) -> usize {
        self.0.random_range(0..n)
    }
}

/// A deterministic batch of exactly `steps` rows that looks like real rollouts: every
/// feature follows its own smooth curve plus small noise (obs feature `j % 7 == 0` is a
/// 0/1 "presence" flag as in highway's kinematics observation), actions are smooth in
/// [-1, 1], about 30% of the episodes are stopped at their first unsafe step (half of
/// those also `terminated`, i.e. a crash), the rest run `ep_len` steps and end
/// `truncated`. Policies cycle through `random`, `scripted`, `ppo`. The last episode is cut
/// short (safe, with `raw_len` equal to its length) so the row count is exact.
///
/// # Panics
/// If `obs_dim`, `act_dim` or `ep_len` is 0.
pub fn synthetic_batch(
    steps: usize,
    obs_dim: usize,
    act_dim: usize,
    ep_len: usize,
    seed: u64,
) -> TrajectoryBatch {
    assert!(
        obs_dim > 0 && act_dim > 0 && ep_len > 0,
        "dimensions and episode length must be positive"
    );
    const POLICIES: [&str; 3] = ["random", "scripted", "ppo"];
    let mut b = TrajectoryBatch::new(obs_dim, act_dim);
    b.observations.reserve(steps * obs_dim);
    b.next_observations.reserve(steps * obs_dim);
    b.actions.reserve(steps * act_dim);
    let mut states = Vec::with_capacity((ep_len + 1) * obs_dim);
    // per-feature curve parameters: base, amplitude, frequency, phase
    let mut params = Vec::with_capacity(obs_dim.max(act_dim));
    let mut id = 0u64;
    while b.len() < steps {
        let mut rng = Rng(ChaCha8Rng::seed_from_u64(
            seed ^ id.wrapping_mul(0xA076_1D64_78BD_642F),
        ));
        let remaining = steps - b.len();
        let unsafe_at =
            (rng.range(0.0, 1.0) < 0.3).then(|| ep_len / 4 + rng.below(ep_len - ep_len / 4));
        let (keep, raw_len, stop) = match unsafe_at {
            Some(t) if t < remaining => (t + 1, ep_len, Some(t)),
            _ if remaining < ep_len => (remaining, remaining, None),
            _ => (ep_len, ep_len, None),
        };
        let crash = stop.is_some() && rng.range(0.0, 1.0) < 0.5;
        let policy = POLICIES[(id % 3) as usize];

        params.clear();
        params.extend((0..obs_dim).map(|_| {
            (
                rng.range(-1.0, 1.0),
                rng.range(0.0, 0.5),
                rng.range(0.02, 0.3),
                rng.range(0.0, std::f32::consts::TAU),
            )
        }));
        states.clear();
        for t in 0..=keep {
            for (j, &(base, amp, freq, phase)) in params.iter().enumerate() {
                let v = if j % 7 == 0 {
                    if base > -0.6 { 1.0 } else { 0.0 }
                } else {
                    base + amp * (freq * t as f32 + phase).sin() + 0.01 * rng.range(-1.0, 1.0)
                };
                states.push(v);
            }
        }
        b.observations.extend_from_slice(&states[..keep * obs_dim]);
        b.next_observations
            .extend_from_slice(&states[obs_dim..(keep + 1) * obs_dim]);
        let act_phase: Vec<f32> = (0..act_dim)
            .map(|_| rng.range(0.0, std::f32::consts::TAU))
            .collect();
        for t in 0..keep {
            for &p in &act_phase {
                let a = 0.8 * (0.15 * t as f32 + p).sin() + 0.1 * rng.range(-1.0, 1.0);
                b.actions.push(a.clamp(-1.0, 1.0));
            }
            let r = 0.6 + 0.3 * (0.1 * t as f32).cos() + 0.05 * rng.range(-1.0, 1.0);
            b.rewards.push(r.clamp(0.0, 1.0));
            let last = t + 1 == keep;
            let stopped = last && stop.is_some();
            b.costs.push(if stopped { 1.0 } else { 0.0 });
            b.stopped.push(stopped);
            b.terminated.push(stopped && crash);
            b.truncated.push(last && stop.is_none() && keep == ep_len);
            b.gt_unsafe.push(stopped);
            b.gt_margin.push(if stopped { -0.5 } else { 1.5 });
            b.step.push(t as u32);
        }
        b.episode_starts.push(b.len());
        b.episodes.push(EpisodeMeta {
            episode_id: id,
            policy: policy.to_string(),
            raw_len: raw_len as u32,
            true_first_unsafe: stop.map(|s| s as u32),
            stop_index: stop.map(|s| s as u32),
        });
        id += 1;
    }
    b
}

/// Bytes the batch's columns occupy in memory (the per-step buffers plus episode facts):
/// the numerator of the benchmark's MB/s.
pub fn in_memory_bytes(batch: &TrajectoryBatch) -> usize {
    use std::mem::size_of;
    batch
        .columns()
        .iter()
        .map(|(spec, c)| c.len() * spec.ty.size())
        .sum::<usize>()
        + size_of::<usize>() * batch.episode_starts.len()
        + batch
            .episodes
            .iter()
            .map(|e| size_of::<EpisodeMeta>() + e.policy.len())
            .sum::<usize>()
}

/// Figures of one [`bench_roundtrip`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BenchReport {
    pub steps: usize,
    /// In-memory bytes written per second of `write_dataset`, in 10^6 bytes.
    pub write_mb_s: f64,
    /// In-memory bytes rebuilt per second of `read_dataset`, in 10^6 bytes.
    pub read_mb_s: f64,
    pub write_secs: f64,
    pub read_secs: f64,
    pub file_bytes: u64,
    pub in_memory_bytes: u64,
    /// The batch read back equals the one written.
    pub roundtrip_ok: bool,
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} steps: write {:.0} MB/s ({:.3} s), read {:.0} MB/s ({:.3} s), file {:.1} MB for {:.1} MB in memory (ratio {:.2}), roundtrip {}",
            self.steps,
            self.write_mb_s,
            self.write_secs,
            self.read_mb_s,
            self.read_secs,
            self.file_bytes as f64 / 1e6,
            self.in_memory_bytes as f64 / 1e6,
            self.file_bytes as f64 / self.in_memory_bytes.max(1) as f64,
            if self.roundtrip_ok { "ok" } else { "MISMATCH" }
        )
    }
}

/// Write then read a highway-shaped synthetic dataset (obs_dim 35, act_dim 2, 40-step
/// episodes) of `steps` rows in `dir`, and time both. The file is removed afterwards.
///
/// # Panics
/// If writing or reading fails (an unwritable `dir`, a full disk); use
/// [`try_bench_roundtrip`] to get the error instead.
pub fn bench_roundtrip(steps: usize, dir: &Path) -> BenchReport {
    try_bench_roundtrip(steps, dir, &WriteOptions::default())
        .unwrap_or_else(|e| panic!("bench_roundtrip failed: {e}"))
}

/// [`bench_roundtrip`] with explicit writer options, returning errors.
pub fn try_bench_roundtrip(
    steps: usize,
    dir: &Path,
    options: &WriteOptions,
) -> Result<BenchReport, DataError> {
    let batch = synthetic_batch(steps, 35, 2, 40, 7);
    let meta = DatasetMeta::new(
        "synthetic-highway",
        serde_json::json!({"ep_len": 40}),
        StopLabeler::default(),
        7,
        &batch,
    );
    let path = dir.join(format!("rci-bench-{}-{steps}.parquet", std::process::id()));
    let mem = in_memory_bytes(&batch) as f64;
    let t0 = Instant::now();
    let report = write_dataset_with(&path, &batch, &meta, options)?;
    let write_secs = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let read = read_dataset(&path);
    let read_secs = t1.elapsed().as_secs_f64();
    let _ = std::fs::remove_file(&path);
    let (back, back_meta) = read?;
    Ok(BenchReport {
        steps,
        write_mb_s: mem / write_secs / 1e6,
        read_mb_s: mem / read_secs / 1e6,
        write_secs,
        read_secs,
        file_bytes: report.bytes,
        in_memory_bytes: mem as u64,
        roundtrip_ok: back == batch && back_meta == meta,
    })
}
