//! PPO: shapes, persistence, GAE, determinism and a learning smoke test.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rci_envs::{EnvConfig, EnvKind};
use rci_ppo::{PpoConfig, PpoLog, PpoPolicy, bench_env_steps_per_s, compute_gae, train_on};
use rci_rollout::Policy;
use tch::Device;

/// A run small enough for a unit test: tiny nets, short rollouts.
fn tiny(seed: u64) -> PpoConfig {
    PpoConfig {
        policy_hidden: vec![32, 32],
        value_hidden: vec![32, 32],
        n_steps: 256,
        batch_size: 64,
        n_epochs: 2,
        total_timesteps: 512,
        num_envs: 4,
        ..PpoConfig::paper_reach().with_seed(seed)
    }
}

fn train_tiny(kind: EnvKind, seed: u64) -> (PpoPolicy, Vec<PpoLog>) {
    let mut logs = Vec::new();
    let p = train_on(
        &EnvConfig::default_for(kind),
        &tiny(seed),
        Device::Cpu,
        &mut |l| logs.push(l.clone()),
    )
    .expect("training runs");
    (p, logs)
}

fn rngs(n: usize, seed: u64) -> Vec<ChaCha8Rng> {
    (0..n as u64)
        .map(|i| ChaCha8Rng::seed_from_u64(seed * 1000 + i))
        .collect()
}

fn obs_batch(rows: usize, dim: usize) -> Vec<f32> {
    (0..rows * dim).map(|k| ((k as f32) * 0.37).sin()).collect()
}

#[test]
fn presets_match_table_2_and_validate() {
    let h = PpoConfig::paper_highway();
    assert_eq!(h.policy_hidden, vec![256, 256]);
    assert_eq!(h.value_hidden, vec![256, 256]);
    assert_eq!((h.learning_rate, h.gamma, h.gae_lambda), (5e-4, 0.80, 0.95));
    assert_eq!((h.clip_range, h.ent_coef, h.vf_coef), (0.2, 0.0, 0.5));
    assert_eq!((h.n_steps, h.batch_size, h.n_epochs), (1024, 256, 10));
    assert_eq!(h.total_timesteps, 500_000);
    assert_eq!(h.clip_range_vf, None);
    let r = PpoConfig::paper_reach();
    assert_eq!(
        (r.learning_rate, r.gamma, r.total_timesteps),
        (3e-4, 0.98, 300_000)
    );
    for kind in EnvKind::ALL {
        let q = PpoConfig::quick(kind);
        assert!((20_000..=50_000).contains(&q.total_timesteps));
        q.validate().unwrap();
        let json = serde_json::to_string(&q).unwrap();
        assert_eq!(serde_json::from_str::<PpoConfig>(&json).unwrap(), q);
    }
    let bad = PpoConfig {
        n_steps: 1000,
        num_envs: 3,
        ..PpoConfig::paper_highway()
    };
    assert!(bad.validate().is_err());
}

#[test]
fn gae_hand_computed() {
    // One env, gamma = lambda = 0.5. Step 0 continues, step 1 hits the time limit (bootstrap
    // from the final observation's value 4), step 2 terminates (no bootstrap; its
    // next_value 100 must be ignored).
    let (adv, ret) = compute_gae(
        &[1.0, 2.0, 3.0],
        &[0.5, 1.0, 2.0],
        &[1.0, 4.0, 100.0],
        &[false, false, true],
        &[false, true, false],
        1,
        0.5,
        0.5,
    );
    // delta2 = 3 - 2 = 1; A2 = 1.
    // delta1 = 2 + 0.5 * 4 - 1 = 3; the episode ended so A1 = 3.
    // delta0 = 1 + 0.5 * 1 - 0.5 = 1; A0 = 1 + 0.25 * A1 = 1.75.
    assert_eq!(adv, vec![1.75, 3.0, 1.0]);
    assert_eq!(ret, vec![2.25, 4.0, 3.0]);

    // Two envs interleaved time-major: slot 1 never ends, so it bootstraps at the end and
    // accumulates across steps; slot 0 repeats the example above.
    let (adv2, _) = compute_gae(
        &[1.0, 0.0, 2.0, 0.0, 3.0, 1.0],
        &[0.5, 0.0, 1.0, 0.0, 2.0, 0.0],
        &[1.0, 0.0, 4.0, 0.0, 100.0, 2.0],
        &[false, false, false, false, true, false],
        &[false, false, true, false, false, false],
        2,
        0.5,
        0.5,
    );
    // slot 1: delta = [0, 0, 1 + 0.5 * 2] = [0, 0, 2]; A = [0.125, 0.5, 2].
    assert_eq!(adv2, vec![1.75, 0.125, 3.0, 0.5, 1.0, 2.0]);
}

#[test]
fn policy_shapes_modes_and_save_load_round_trip() {
    let (mut p, logs) = train_tiny(EnvKind::Reach, 3);
    assert_eq!(logs.len(), 2);
    assert_eq!(logs[1].global_step, 512);
    assert!(
        logs.iter()
            .all(|l| l.policy_loss.is_finite() && l.value_loss.is_finite())
    );
    assert_eq!((p.obs_dim(), p.act_dim()), (16, 4));
    assert_eq!(p.name(), "ppo");

    let rows = 5;
    let obs = obs_batch(rows, 16);
    let mut a1 = vec![9.0f32; rows * 4];
    p.act(&obs, &mut rngs(rows, 1), &mut a1);
    assert!(a1.iter().all(|a| (-1.0..=1.0).contains(a)));
    // Same rngs, same actions; other rngs, other actions.
    let mut again = vec![0.0f32; rows * 4];
    p.act(&obs, &mut rngs(rows, 1), &mut again);
    assert_eq!(a1, again);
    p.act(&obs, &mut rngs(rows, 2), &mut again);
    assert_ne!(a1, again);
    // Row i depends only on row i's obs and rng: acting on a single row reproduces it.
    let mut one = vec![0.0f32; 4];
    p.act(&obs[16..32], &mut rngs(rows, 1)[1..2], &mut one);
    assert_eq!(one, a1[4..8]);

    // Deterministic mode: the clipped mean, whatever the rngs.
    p.set_deterministic(true);
    let mut d1 = vec![0.0f32; rows * 4];
    let mut d2 = vec![0.0f32; rows * 4];
    p.act(&obs, &mut rngs(rows, 1), &mut d1);
    p.act(&obs, &mut rngs(rows, 7), &mut d2);
    assert_eq!(d1, d2);
    let mean: Vec<f32> = p
        .mean_actions(&obs)
        .iter()
        .map(|m| m.clamp(-1.0, 1.0))
        .collect();
    assert_eq!(d1, mean);
    p.set_deterministic(false);

    let dir = tempfile::tempdir().unwrap();
    p.save(dir.path()).unwrap();
    assert!(dir.path().join(rci_ppo::WEIGHTS_FILE).exists());
    let mut q = PpoPolicy::load_on(dir.path(), Device::Cpu).unwrap();
    assert_eq!(q.meta(), p.meta());
    assert_eq!(q.action_std(), p.action_std());
    assert_eq!(q.values(&obs), p.values(&obs));
    let mut b1 = vec![0.0f32; rows * 4];
    q.act(&obs, &mut rngs(rows, 1), &mut b1);
    assert_eq!(a1, b1);
}

#[test]
fn highway_shapes() {
    let (mut p, logs) = train_tiny(EnvKind::Highway, 1);
    assert_eq!(
        (p.obs_dim(), p.act_dim(), p.env()),
        (35, 2, EnvKind::Highway)
    );
    // 40-step episodes: 4 envs x 64 steps finish at least 4 episodes per rollout.
    assert!(
        logs.iter()
            .all(|l| l.episodes >= 4 && l.mean_episode_return.is_some())
    );
    let obs = obs_batch(3, 35);
    let mut a = vec![0.0f32; 6];
    p.act(&obs, &mut rngs(3, 0), &mut a);
    assert!(a.iter().all(|x| x.is_finite() && (-1.0..=1.0).contains(x)));
}

#[test]
fn same_seed_same_weights_on_cpu() {
    let obs = obs_batch(4, 16);
    let (a, la) = train_tiny(EnvKind::Reach, 11);
    let (b, lb) = train_tiny(EnvKind::Reach, 11);
    let (c, _) = train_tiny(EnvKind::Reach, 12);
    let strip = |l: &[PpoLog]| -> Vec<(Option<f64>, f64, f64)> {
        l.iter()
            .map(|l| (l.mean_episode_return, l.policy_loss, l.value_loss))
            .collect()
    };
    assert_eq!(strip(&la), strip(&lb));
    assert_eq!(a.mean_actions(&obs), b.mean_actions(&obs));
    assert_eq!(a.values(&obs), b.values(&obs));
    assert_eq!(a.action_std(), b.action_std());
    assert_ne!(a.mean_actions(&obs), c.mean_actions(&obs));
}

/// Reach reward is minus the goal distance, so the episode return rises towards 0 as PPO
/// learns to reach. Smaller nets ([64, 64]) and a higher learning rate (1e-3) than Table 2
/// keep this to 10 rollouts; the update rule and the other hyper-parameters are the paper's.
/// Seeds 5, 6, 7 improved by 6.9, 5.1, 5.9 (first two vs last two rollouts) when written.
#[test]
fn learns_on_reach() {
    let cfg = PpoConfig {
        policy_hidden: vec![64, 64],
        value_hidden: vec![64, 64],
        learning_rate: 1e-3,
        total_timesteps: 10_240,
        ..PpoConfig::paper_reach().with_seed(5)
    };
    let mut returns = Vec::new();
    train_on(
        &EnvConfig::default_for(EnvKind::Reach),
        &cfg,
        Device::Cpu,
        &mut |l| {
            returns.push(
                l.mean_episode_return
                    .expect("reach episodes end every 50 steps"),
            )
        },
    )
    .unwrap();
    let first = (returns[0] + returns[1]) / 2.0;
    let last = (returns[returns.len() - 1] + returns[returns.len() - 2]) / 2.0;
    eprintln!("reach returns per rollout: {returns:.2?}");
    assert!(
        last > first + 2.5,
        "no clear improvement: first two {first:.2}, last two {last:.2} ({returns:.2?})"
    );
}

#[test]
fn bench_reports_positive_throughput() {
    let cfg = PpoConfig {
        n_epochs: 1,
        ..tiny(0)
    };
    let sps = bench_env_steps_per_s(&EnvConfig::default_for(EnvKind::Highway), &cfg, 256);
    assert!(sps.is_finite() && sps > 0.0, "{sps}");
}
