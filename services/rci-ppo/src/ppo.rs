//! The PPO algorithm, CleanRL `ppo_continuous_action` style: rollout, GAE, clipped update.

use std::time::Instant;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rci_core::seed::{Stream, derive, mix64};
use rci_envs::{Env, EnvConfig, StepInfo, VecEnv};
use serde::Serialize;
use tch::{Device, Kind, Tensor, nn, nn::OptimizerConfig};

use crate::policy::{ActorCritic, sample_actions};
use crate::{PpoConfig, PpoError, PpoPolicy};

/// Seed-stream salts for the trainer's own RNGs (the env and per-slot action streams use
/// `rci_core::seed::derive`).
const INIT_SALT: u64 = 0x5050_4f5f_494e_4954; // "PPO_INIT"
const SHUFFLE_SALT: u64 = 0x5050_4f5f_5348_5546; // "PPO_SHUF"

/// ln(sqrt(2 pi)).
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// One line of training progress, reported after every update.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PpoLog {
    /// 1-based index of the update.
    pub update: usize,
    /// Env steps taken so far (all envs together).
    pub global_step: usize,
    /// Mean undiscounted return of the episodes that finished during the last rollout
    /// (`None` if none did).
    pub mean_episode_return: Option<f64>,
    /// Episodes that finished during the last rollout.
    pub episodes: usize,
    /// Clipped surrogate loss, mean over the update's minibatches.
    pub policy_loss: f64,
    /// Value MSE, mean over the update's minibatches.
    pub value_loss: f64,
    /// `mean((ratio - 1) - ln ratio)`, mean over the update's minibatches.
    pub approx_kl: f64,
    /// Fraction of samples whose ratio left the clip range, mean over minibatches.
    pub clip_fraction: f64,
    /// Mean action std (exp of the log-std parameter) after the update.
    pub action_std: f64,
    /// Env steps per wall-clock second since training started, updates included.
    pub env_steps_per_s: f64,
    /// Wall-clock seconds of this update's rollout (env steps plus policy inference).
    pub rollout_s: f64,
    /// Wall-clock seconds of this update's gradient epochs.
    pub update_s: f64,
}

/// Generalized advantage estimation over a time-major `[T, N]` rollout (index `t * N + i`).
///
/// `next_values[t*N+i]` is the value of the observation reached by step `t` of slot `i`: the
/// next row's value normally, the final observation's value when the episode was truncated
/// (so a time limit bootstraps), anything when it terminated (ignored). The advantage
/// recursion stops at every episode end (terminated or truncated). Returns
/// `(advantages, returns)` with `returns = advantages + values`.
#[allow(clippy::too_many_arguments)]
pub fn compute_gae(
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    terminated: &[bool],
    truncated: &[bool],
    num_envs: usize,
    gamma: f64,
    lambda: f64,
) -> (Vec<f32>, Vec<f32>) {
    let len = rewards.len();
    for s in [
        values.len(),
        next_values.len(),
        terminated.len(),
        truncated.len(),
    ] {
        assert_eq!(s, len, "GAE inputs differ in length");
    }
    assert!(
        num_envs > 0 && len.is_multiple_of(num_envs),
        "GAE: len not a multiple of num_envs"
    );
    let steps = len / num_envs;
    let mut adv = vec![0.0f32; len];
    for i in 0..num_envs {
        let mut next_adv = 0.0f64;
        for t in (0..steps).rev() {
            let k = t * num_envs + i;
            let bootstrap = if terminated[k] {
                0.0
            } else {
                gamma * next_values[k] as f64
            };
            let delta = rewards[k] as f64 + bootstrap - values[k] as f64;
            let carry = if terminated[k] || truncated[k] {
                0.0
            } else {
                gamma * lambda * next_adv
            };
            next_adv = delta + carry;
            adv[k] = next_adv as f32;
        }
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// The rollout buffer, time-major `[T, N]`.
#[derive(Debug)]
struct Rollout {
    obs: Vec<f32>,
    raw_actions: Vec<f32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    next_values: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

/// Train a safety-unaware PPO policy on `env` on [`rci_nn::default_device`].
///
/// `progress` is called after every update.
pub fn train(
    env: &EnvConfig,
    cfg: &PpoConfig,
    progress: &mut dyn FnMut(&PpoLog),
) -> Result<PpoPolicy, PpoError> {
    train_on(env, cfg, rci_nn::default_device(), progress)
}

/// [`train`] on an explicit device (the CPU gives bit-reproducible runs for one seed).
pub fn train_on(
    env: &EnvConfig,
    cfg: &PpoConfig,
    device: Device,
    progress: &mut dyn FnMut(&PpoLog),
) -> Result<PpoPolicy, PpoError> {
    cfg.validate()?;
    let n = cfg.num_envs;
    let steps = cfg.steps_per_env();
    let envs: Vec<Box<dyn Env>> = (0..n).map(|_| env.build()).collect();
    let mut venv = VecEnv::new(envs);
    let (od, ad) = (venv.obs_dim(), venv.act_dim());

    let net = ActorCritic::new(od, ad, cfg, device, mix64(cfg.seed ^ INIT_SALT));
    let mut opt = nn::Adam::default()
        .eps(cfg.adam_eps)
        .build(&net.vs, cfg.learning_rate)?;
    let mut shuffle_rng = ChaCha8Rng::seed_from_u64(mix64(cfg.seed ^ SHUFFLE_SALT));
    let mut act_rngs: Vec<ChaCha8Rng> = (0..n as u64)
        .map(|i| ChaCha8Rng::seed_from_u64(derive(cfg.seed, Stream::Policy, i)))
        .collect();

    let mut episode = 0u64;
    for i in 0..n {
        venv.reset_one(i, derive(cfg.seed, Stream::Env, episode));
        episode += 1;
    }
    let mut ep_return = vec![0.0f64; n];
    let mut infos = vec![StepInfo::default(); n];
    let active = vec![true; n];
    let mut actions = vec![0.0f32; n * ad];
    let len = steps * n;
    let mut ro = Rollout {
        obs: vec![0.0; len * od],
        raw_actions: vec![0.0; len * ad],
        logp: vec![0.0; len],
        values: vec![0.0; len],
        next_values: vec![0.0; len],
        rewards: vec![0.0; len],
        terminated: vec![false; len],
        truncated: vec![false; len],
    };

    let start = Instant::now();
    let mut global_step = 0usize;
    for update in 1..=cfg.num_updates() {
        // ---- rollout ----
        let t_rollout = Instant::now();
        let std = net.std_vec();
        let log_std_sum: f64 = std.iter().map(|s| (*s as f64).ln()).sum();
        let mut finished: Vec<f64> = Vec::new();
        // (rollout index, final observation) of truncated episodes, bootstrapped below.
        let mut trunc_idx: Vec<usize> = Vec::new();
        let mut trunc_obs: Vec<f32> = Vec::new();
        for t in 0..steps {
            let rows = t * n..(t + 1) * n;
            ro.obs[rows.start * od..rows.end * od].copy_from_slice(venv.observations());
            let obs = &ro.obs[rows.start * od..rows.end * od];
            let mean = net.mean_vec(obs);
            ro.values[rows.clone()].copy_from_slice(&net.value_vec(obs));
            let raw = &mut ro.raw_actions[rows.start * ad..rows.end * ad];
            sample_actions(&mean, &std, &mut act_rngs, Some(&mut *raw), &mut actions);
            for i in 0..n {
                let k = rows.start + i;
                let sq: f64 = (0..ad)
                    .map(|j| {
                        let z = (raw[i * ad + j] - mean[i * ad + j]) as f64 / std[j] as f64;
                        z * z
                    })
                    .sum();
                ro.logp[k] = (-0.5 * sq - log_std_sum - ad as f64 * HALF_LN_2PI) as f32;
            }
            venv.step_active(&actions, &active, &mut infos);
            for (i, info) in infos.iter().enumerate() {
                let k = rows.start + i;
                ro.rewards[k] = info.reward;
                ro.terminated[k] = info.terminated;
                ro.truncated[k] = info.truncated && !info.terminated;
                ep_return[i] += info.reward as f64;
                if info.terminated || info.truncated {
                    finished.push(ep_return[i]);
                    ep_return[i] = 0.0;
                    if ro.truncated[k] {
                        trunc_idx.push(k);
                        trunc_obs.extend_from_slice(venv.observation(i));
                    }
                    venv.reset_one(i, derive(cfg.seed, Stream::Env, episode));
                    episode += 1;
                }
            }
        }
        global_step += len;
        ro.next_values[..len - n].copy_from_slice(&ro.values[n..]);
        ro.next_values[len - n..].copy_from_slice(&net.value_vec(venv.observations()));
        for (&k, v) in trunc_idx.iter().zip(net.value_vec(&trunc_obs)) {
            ro.next_values[k] = v;
        }
        let (adv, ret) = compute_gae(
            &ro.rewards,
            &ro.values,
            &ro.next_values,
            &ro.terminated,
            &ro.truncated,
            n,
            cfg.gamma,
            cfg.gae_lambda,
        );

        // ---- update ----
        let rollout_s = t_rollout.elapsed().as_secs_f64();
        let t_update = Instant::now();
        let b_obs = net.obs_tensor(&ro.obs);
        let b_act = Tensor::from_slice(&ro.raw_actions)
            .reshape([len as i64, ad as i64])
            .to_device(device);
        let b_logp = Tensor::from_slice(&ro.logp).to_device(device);
        let b_val = Tensor::from_slice(&ro.values).to_device(device);
        let b_adv = Tensor::from_slice(&adv).to_device(device);
        let b_ret = Tensor::from_slice(&ret).to_device(device);
        let mut perm: Vec<i64> = (0..len as i64).collect();
        let (mut pl_sum, mut vl_sum, mut kl_sum, mut cf_sum, mut count) = (0.0, 0.0, 0.0, 0.0, 0);
        for _ in 0..cfg.n_epochs {
            perm.shuffle(&mut shuffle_rng);
            for mb in perm.chunks(cfg.batch_size) {
                let idx = Tensor::from_slice(mb).to_device(device);
                let obs = b_obs.index_select(0, &idx);
                let act = b_act.index_select(0, &idx);
                let old_logp = b_logp.index_select(0, &idx);
                let old_val = b_val.index_select(0, &idx);
                let ret = b_ret.index_select(0, &idx);
                let mut adv = b_adv.index_select(0, &idx);
                if cfg.normalize_advantage && mb.len() > 1 {
                    adv = (&adv - adv.mean(Kind::Float)) / (adv.std(true) + 1e-8);
                }

                let mean = net.mean(&obs);
                let z = (&act - &mean) / net.log_std.exp();
                let logp = (z.square() * -0.5 - &net.log_std - HALF_LN_2PI).sum_dim_intlist(
                    -1,
                    false,
                    Kind::Float,
                );
                let log_ratio = &logp - &old_logp;
                let ratio = log_ratio.exp();
                let pg1 = -&adv * &ratio;
                let pg2 = -&adv * ratio.clamp(1.0 - cfg.clip_range, 1.0 + cfg.clip_range);
                let policy_loss = pg1.maximum(&pg2).mean(Kind::Float);

                let mut value = net.value(&obs);
                if let Some(c) = cfg.clip_range_vf {
                    value = &old_val + (&value - &old_val).clamp(-c, c);
                }
                let value_loss = (&value - &ret).square().mean(Kind::Float);
                let entropy = (&net.log_std + 0.5 + HALF_LN_2PI).sum(Kind::Float);
                let loss = &policy_loss + value_loss.shallow_clone() * cfg.vf_coef
                    - entropy * cfg.ent_coef;
                opt.backward_step_clip_norm(&loss, cfg.max_grad_norm);

                tch::no_grad(|| {
                    kl_sum += ((&ratio - 1.0) - &log_ratio)
                        .mean(Kind::Float)
                        .double_value(&[]);
                    cf_sum += (&ratio - 1.0)
                        .abs()
                        .gt(cfg.clip_range)
                        .to_kind(Kind::Float)
                        .mean(Kind::Float)
                        .double_value(&[]);
                });
                pl_sum += policy_loss.double_value(&[]);
                vl_sum += value_loss.double_value(&[]);
                count += 1;
            }
        }
        let c = count as f64;
        let log = PpoLog {
            update,
            global_step,
            mean_episode_return: (!finished.is_empty())
                .then(|| finished.iter().sum::<f64>() / finished.len() as f64),
            episodes: finished.len(),
            policy_loss: pl_sum / c,
            value_loss: vl_sum / c,
            approx_kl: kl_sum / c,
            clip_fraction: cf_sum / c,
            action_std: net.std_vec().iter().map(|s| *s as f64).sum::<f64>() / ad as f64,
            env_steps_per_s: global_step as f64 / start.elapsed().as_secs_f64().max(1e-9),
            rollout_s,
            update_s: t_update.elapsed().as_secs_f64(),
        };
        tracing::debug!(?log, "ppo update");
        progress(&log);
    }
    Ok(PpoPolicy::from_net(net, env.kind(), cfg.clone()))
}

/// Env steps per second of a `steps`-step training run of `cfg` on `env` (updates included,
/// i.e. the throughput a real run sees), on [`rci_nn::default_device`].
///
/// # Panics
/// If `cfg` (with `total_timesteps = steps`) is invalid or training fails.
pub fn bench_env_steps_per_s(env: &EnvConfig, cfg: &PpoConfig, steps: usize) -> f64 {
    let cfg = PpoConfig {
        total_timesteps: steps,
        ..cfg.clone()
    };
    let mut last = 0.0;
    train(env, &cfg, &mut |log| last = log.env_steps_per_s).expect("PPO benchmark run failed");
    last
}
