//! Small trained checkpoints for the policy-server tests.

use std::path::Path;

use rci_bcql::{Bcql, BcqlConfig, Dataset};
use tch::Device;

/// A BCQ-L run of `obs_dim -> act_dim` after a few updates on random data (so its weights are
/// not the initial ones), saved in `dir` with a learner-style `run.json` recording `env`.
pub fn trained_run(
    dir: &Path,
    obs_dim: usize,
    act_dim: usize,
    seed: u64,
    env: serde_json::Value,
) -> Bcql {
    let mut c = BcqlConfig::quick();
    (c.actor_hidden, c.critic_hidden, c.vae_hidden) = (vec![16, 16], vec![16], 24);
    c.batch_size = 32;
    c.seed = seed;
    // the presets' evaluation rule (rci_pipeline and the learner): best of 10 by the critics
    c.eval_latent = rci_bcql::EvalLatent::BEST_OF_10;
    let mut l = Bcql::new(c, obs_dim, act_dim, 1.0, Device::Cpu).unwrap();
    let data = Dataset::random(256, obs_dim, act_dim, seed, Device::Cpu);
    for _ in 0..10 {
        l.update(&data);
    }
    l.save(dir).unwrap();
    let record = serde_json::json!({ "env": env, "lambda": l.lambda() });
    std::fs::write(dir.join("run.json"), record.to_string()).unwrap();
    l
}

/// `n` states of `obs_dim` floats, deterministic.
pub fn states(n: usize, obs_dim: usize) -> Vec<f32> {
    (0..n * obs_dim)
        .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
        .collect()
}
