//! Deterministic synthetic batches for tests and benchmarks (no simulator needed).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rci_core::{EpisodeMeta, TrajectoryBatch};

/// A valid batch of `episodes` episodes of `episode_len` steps each (odd episodes stopped at
/// their last step), float columns uniform in [-1, 1) from a ChaCha8 stream seeded by `seed`.
pub fn synthetic_batch(
    obs_dim: usize,
    act_dim: usize,
    episodes: usize,
    episode_len: usize,
    seed: u64,
) -> TrajectoryBatch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut next = move || rng.random_range(-1.0f32..1.0);
    let mut b = TrajectoryBatch::new(obs_dim, act_dim);
    for e in 0..episodes {
        let stopped = e % 2 == 1;
        for t in 0..episode_len {
            b.observations.extend((0..obs_dim).map(|_| next()));
            b.next_observations.extend((0..obs_dim).map(|_| next()));
            b.actions.extend((0..act_dim).map(|_| next()));
            b.rewards.push(next());
            let last = t + 1 == episode_len;
            b.costs.push(if stopped && last { 1.0 } else { 0.0 });
            b.terminated.push(false);
            b.truncated.push(last && !stopped);
            b.stopped.push(stopped && last);
            b.gt_unsafe.push(stopped && last);
            b.gt_margin.push(if stopped && last { -0.5 } else { 2.0 });
            b.step.push(t as u32);
        }
        b.episode_starts.push(b.rewards.len());
        b.episodes.push(EpisodeMeta {
            episode_id: seed.wrapping_add(e as u64),
            policy: if e % 3 == 0 { "random" } else { "scripted" }.to_string(),
            raw_len: (episode_len + usize::from(stopped)) as u32,
            true_first_unsafe: stopped.then_some(episode_len as u32 - 1),
            stop_index: stopped.then_some(episode_len as u32 - 1),
        });
    }
    b
}

/// A batch whose encoding is close to `target_bytes` (highway-like dims: 25 obs, 2 act).
pub fn batch_of_size(target_bytes: usize, seed: u64) -> TrajectoryBatch {
    let (obs_dim, act_dim, episode_len) = (25, 2, 40);
    // per row: two obs vectors, actions, reward, cost, step (4 bytes each) and four flags
    let row_bytes = (2 * obs_dim + act_dim + 3) * 4 + 4;
    let episodes = (target_bytes / (row_bytes * episode_len)).max(1);
    synthetic_batch(obs_dim, act_dim, episodes, episode_len, seed)
}
