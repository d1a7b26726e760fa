//! Update throughput and an analytic FLOP count.

use serde::Serialize;

use crate::config::{BcqlConfig, Implementation};
use crate::learner::{Bcql, Dataset};

#[derive(Debug, Clone, Serialize)]
pub struct BenchResult {
    pub implementation: Implementation,
    pub device: String,
    pub threads: i32,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub updates: usize,
    pub seconds: f64,
    pub updates_per_s: f64,
    /// Process CPU time (user + system, all threads) per update, from `/proc/self/stat`
    /// (Linux; `None` elsewhere). Less sensitive than wall time to other load on the machine.
    pub cpu_s_per_update: Option<f64>,
    pub flops_per_update: f64,
    pub achieved_gflops: f64,
}

/// This process's user + system CPU seconds (Linux).
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn macs(dims: &[(usize, usize)]) -> f64 {
    dims.iter().map(|&(i, o)| (i * o) as f64).sum()
}

fn mlp(inp: usize, hidden: &[usize], out: usize) -> f64 {
    let mut sizes = vec![inp];
    sizes.extend_from_slice(hidden);
    sizes.push(out);
    macs(&sizes.windows(2).map(|w| (w[0], w[1])).collect::<Vec<_>>())
}

/// Matmul FLOPs of one update, counted from the layer shapes: `2 * in * out` per row per
/// Linear forward; x3 (forward + the two backward matmuls) for nets whose parameters get
/// gradients (VAE, online critics, actor), x2 for nets only differentiated through (the frozen
/// critics of the actor step: forward + input-gradient matmul), x1 for no-grad passes (target
/// passes, the actor step's decode). Faithful counts two target passes (decode, target actor
/// and that critic's nets, for each critic); Fused one pass with all nets. Elementwise work,
/// the optimizers and soft updates are not counted.
pub fn flops_per_update(cfg: &BcqlConfig, s: usize, a: usize) -> f64 {
    let h = cfg.vae_hidden;
    let l = 2 * a;
    let enc = macs(&[(s + a, h), (h, h), (h, l), (h, l)]);
    let dec = macs(&[(s + l, h), (h, h), (h, a)]);
    let actor = mlp(s + a, &cfg.actor_hidden, a);
    let q = mlp(s + a, &cfg.critic_hidden, 1);
    let (er, ec) = (cfg.reward_nets() as f64, cfg.cost_nets() as f64);
    let b = cfg.batch_size as f64;
    let nb = b * cfg.sample_action_num as f64;
    let mut f = 3.0 * b * (enc + dec);
    f += match cfg.implementation {
        Implementation::Faithful => nb * (2.0 * (dec + actor) + (er + ec) * q),
        Implementation::Fused => nb * (dec + actor + (er + ec) * q),
    };
    f += 3.0 * b * (er + ec) * q;
    f += b * (dec + 3.0 * actor + 2.0 * (er + ec) * q);
    2.0 * f
}

/// Matmul FLOPs of one update of a [`crate::StackedBcql`] run (the Fused update with the
/// target pass's first layers factored: the next state's part of the decoder's, the target
/// actor's and every target critic's first product once per state, not once per candidate).
pub fn stacked_flops_per_update(cfg: &BcqlConfig, s: usize, a: usize) -> f64 {
    let fused = BcqlConfig {
        implementation: Implementation::Fused,
        ..cfg.clone()
    };
    let first = |hidden: &[usize]| hidden.first().copied().unwrap_or(a) as f64;
    let nets = (cfg.reward_nets() + cfg.cost_nets()) as f64;
    let per_state = s as f64
        * (cfg.vae_hidden as f64 + first(&cfg.actor_hidden) + nets * first(&cfg.critic_hidden));
    let b = cfg.batch_size as f64;
    let saved_rows = b * (cfg.sample_action_num as f64 - 1.0);
    flops_per_update(&fused, s, a) - 2.0 * saved_rows * per_state
}

/// Time `updates` updates of `cfg` (its `implementation`) on random data of the given shape,
/// on [`rci_nn::default_device`], after 3 warm-up updates.
pub fn bench_updates(
    cfg: &BcqlConfig,
    obs_dim: usize,
    act_dim: usize,
    updates: usize,
) -> BenchResult {
    let device = rci_nn::default_device();
    let data = Dataset::random(20_000, obs_dim, act_dim, cfg.seed, device);
    let mut l = Bcql::new(cfg.clone(), obs_dim, act_dim, 10.0, device).expect("valid config");
    for _ in 0..3 {
        let _ = l.update(&data);
    }
    let _ = l.lambda();
    let cpu0 = process_cpu_seconds();
    let start = std::time::Instant::now();
    let mut last = None;
    for _ in 0..updates {
        last = Some(l.update(&data));
    }
    if let Some(s) = last {
        let _ = s.loss_actor.double_value(&[]);
    }
    let seconds = start.elapsed().as_secs_f64();
    let cpu = match (cpu0, process_cpu_seconds()) {
        (Some(a), Some(b)) => Some((b - a) / updates.max(1) as f64),
        _ => None,
    };
    let flops = flops_per_update(cfg, obs_dim, act_dim);
    let ups = updates as f64 / seconds;
    BenchResult {
        implementation: cfg.implementation,
        device: format!("{device:?}"),
        threads: tch::get_num_threads(),
        obs_dim,
        act_dim,
        updates,
        seconds,
        updates_per_s: ups,
        cpu_s_per_update: cpu,
        flops_per_update: flops,
        achieved_gflops: ups * flops / 1e9,
    }
}

/// Stacked throughput: `k` runs of `cfg` (seeds `0..k`, one random dataset) trained as one
/// [`crate::StackedBcql`], in run·updates/s (K times the stacked updates per second), after 2
/// warm-up updates. Compare with [`bench_updates`]' updates/s of one run alone.
pub fn bench_stacked(
    cfg: &BcqlConfig,
    obs_dim: usize,
    act_dim: usize,
    k: usize,
    updates: usize,
) -> f64 {
    let device = rci_nn::default_device();
    let data = Dataset::random(20_000, obs_dim, act_dim, cfg.seed, device);
    let runs = (0..k as u64)
        .map(|seed| {
            let c = BcqlConfig {
                seed,
                implementation: Implementation::Fused,
                ..cfg.clone()
            };
            Bcql::new(c, obs_dim, act_dim, 10.0, device).expect("valid config")
        })
        .collect();
    let mut st =
        crate::StackedBcql::new(runs, &[&data], &vec![0; k]).expect("runs of one config stack");
    for _ in 0..2 {
        let _ = st.update();
    }
    let start = std::time::Instant::now();
    let mut last = None;
    for _ in 0..updates {
        last = Some(st.update());
    }
    if let Some(s) = last {
        let _ = s.loss_actor.sum(tch::Kind::Float).double_value(&[]);
    }
    (k * updates) as f64 / start.elapsed().as_secs_f64()
}

/// `runs` runs of `cfg` side by side on their own threads, one libtorch thread each (how the
/// pipeline trained runs before stacking): the sum of their updates/s.
pub fn bench_side_by_side(
    cfg: &BcqlConfig,
    obs_dim: usize,
    act_dim: usize,
    runs: usize,
    updates: usize,
) -> f64 {
    one_thread_each(runs, || {
        bench_updates(cfg, obs_dim, act_dim, updates).updates_per_s
    })
}

/// `stacks` stacks of `k` runs each, side by side on their own threads, one libtorch thread
/// each (how a sweep trains on a multi-core CPU): the sum of their run·updates/s.
pub fn bench_stacks_side_by_side(
    cfg: &BcqlConfig,
    obs_dim: usize,
    act_dim: usize,
    k: usize,
    stacks: usize,
    updates: usize,
) -> f64 {
    one_thread_each(stacks, || bench_stacked(cfg, obs_dim, act_dim, k, updates))
}

/// `f` on `n` threads at once, one libtorch thread each: the sum of what they return.
fn one_thread_each(n: usize, f: impl Fn() -> f64 + Sync) -> f64 {
    let threads = tch::get_num_threads();
    tch::set_num_threads(1);
    let total = std::thread::scope(|s| {
        let handles: Vec<_> = (0..n).map(|_| s.spawn(&f)).collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a bench thread"))
            .sum()
    });
    tch::set_num_threads(threads);
    total
}
