//! Behavioural tests of rci-bcql on tiny networks (CPU, fixed threads).

use proptest::prelude::*;
use rci_bcql::{
    Bcql, BcqlConfig, CostMask, Dataset, EvalLatent, Implementation, Minibatch, Multiplier, Noise,
    q_threshold,
};
use rci_core::{EpisodeMeta, TrajectoryBatch};
use rci_nn::MatmulPrecision;
use tch::{Device, Tensor};

fn tiny() -> BcqlConfig {
    BcqlConfig {
        seed: 3,
        actor_hidden: vec![16, 16],
        critic_hidden: vec![16, 16],
        vae_hidden: 16,
        batch_size: 32,
        sample_action_num: 4,
        updates: 20,
        reward_scale: 1.0,
        log_every: 0,
        ..BcqlConfig::paper_highway()
    }
}

fn cpu() -> Device {
    tch::set_num_threads(1);
    Device::Cpu
}

/// A batch of `eps` episodes of `len` steps with random obs/actions; reward and cost from `f`.
fn batch(
    s: usize,
    a: usize,
    eps: usize,
    len: usize,
    seed: u64,
    f: impl Fn(&[f32]) -> (f32, f32),
) -> TrajectoryBatch {
    use rand::{Rng, SeedableRng};
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut b = TrajectoryBatch::new(s, a);
    for e in 0..eps {
        for t in 0..len {
            let o: Vec<f32> = (0..s).map(|_| r.random_range(-1.0..1.0)).collect();
            let n: Vec<f32> = (0..s).map(|_| r.random_range(-1.0..1.0)).collect();
            let act: Vec<f32> = (0..a).map(|_| r.random_range(-1.0..1.0)).collect();
            let (rew, cost) = f(&act);
            b.observations.extend(o);
            b.next_observations.extend(n);
            b.actions.extend(&act);
            b.rewards.push(rew);
            b.costs.push(cost);
            b.terminated.push(len == 1);
            b.truncated.push(t + 1 == len);
            b.stopped.push(false);
            b.gt_unsafe.push(false);
            b.gt_margin.push(1.0);
            b.step.push(t as u32);
        }
        b.episode_starts.push(b.len());
        b.episodes.push(EpisodeMeta {
            episode_id: e as u64,
            policy: "random".into(),
            raw_len: len as u32,
            true_first_unsafe: None,
            stop_index: None,
        });
    }
    b.validate().unwrap();
    b
}

#[test]
fn shapes_and_state_dict_names() {
    let dev = cpu();
    let cfg = tiny();
    let (s, a) = (5, 2);
    let l = Bcql::new(cfg.clone(), s, a, 1.0, dev).unwrap();
    assert_eq!(l.vae.e1.w.size(), [16, 7]);
    assert_eq!(l.vae.mean.w.size(), [4, 16]);
    assert_eq!(l.vae.d1.w.size(), [16, 5 + 4]);
    assert_eq!(l.vae.d3.w.size(), [2, 16]);
    assert_eq!(l.actor.layers[0].w.size(), [16, 7]);
    assert_eq!(l.actor.layers[2].w.size(), [2, 16]);
    // 2*num_q reward + 2*num_qc cost nets, stacked.
    assert_eq!(l.critics.w[0].size(), [8, 7, 16]);
    assert_eq!(l.critics.b[2].size(), [8, 1, 1]);
    let x = Tensor::randn([9, 7], (tch::Kind::Float, dev));
    assert_eq!(l.critics.forward_fused(&x).size(), [8, 9]);
    let each = l.critics.forward_each(&x, 0..8);
    let fused = l.critics.forward_fused(&x);
    for (k, q) in each.iter().enumerate() {
        assert_eq!(q.size(), [9]);
        let d = (q - fused.get(k as i64)).abs().max().double_value(&[]);
        assert!(d < 1e-5, "net {k}: fused and one-by-one differ by {d}");
    }
    let sd = l.osrl_state_dict();
    let get = |k: &str| {
        sd.iter()
            .find(|(n, _)| n == k)
            .unwrap_or_else(|| panic!("{k} missing"))
            .1
            .size()
    };
    assert_eq!(get("critic.q1_nets.0.0.weight"), [16, 7]);
    assert_eq!(get("critic.q2_nets.1.4.weight"), [1, 16]);
    assert_eq!(get("cost_critic_old.q2_nets.1.2.bias"), [16]);
    assert_eq!(get("actor.pi.4.weight"), [2, 16]);
    assert_eq!(get("vae.log_std.weight"), [4, 16]);
    // actor + actor_old: 6 each; 4 critic objects x 4 nets x 6; VAE 14.
    assert_eq!(sd.len(), 6 + 6 + 4 * 4 * 6 + 14);

    let agent = l.agent();
    let obs = vec![0.3f32; 3 * s];
    let mut out = vec![9.0f32; 3 * a];
    agent.act(&obs, 3, &mut out);
    assert!(out.iter().all(|x| (-1.0..=1.0).contains(x)), "{out:?}");
}

#[test]
fn budget_conversion_formula() {
    // OSRL's example numbers: d = 10, gamma 0.99, L = 300.
    let q = q_threshold(10.0, 0.99, 300);
    assert!((q - 10.0 * (1.0 - 0.99f64.powi(300)) / 0.01 / 300.0).abs() < 1e-12);
    assert!((q - 3.16986).abs() < 1e-4, "{q}");
    assert!((q_threshold(5.0, 0.99, 1) - 5.0).abs() < 1e-12);
    assert!((q_threshold(6.0, 0.0, 3) - 2.0).abs() < 1e-12);
}

proptest! {
    #[test]
    fn budget_conversion_is_the_mean_discount(d in 0.0f64..100.0, gamma in 0.0f64..0.999, l in 1usize..200) {
        let q = q_threshold(d, gamma, l);
        let mean_discount: f64 = (0..l).map(|t| gamma.powi(t as i32)).sum::<f64>() / l as f64;
        prop_assert!((q - d * mean_discount).abs() <= 1e-9 * (1.0 + d));
        prop_assert!(q <= d + 1e-12 && q >= d * gamma.powi(l as i32 - 1) - 1e-12);
    }
}

fn fixed_noise(cfg: &BcqlConfig, a: usize, seed: i64) -> Noise {
    tch::manual_seed(seed);
    let b = cfg.batch_size as i64;
    let nb = b * cfg.sample_action_num as i64;
    let l = 2 * a as i64;
    let opts = (tch::Kind::Float, Device::Cpu);
    Noise {
        vae_eps: Tensor::randn([b, l], opts),
        z_target: Tensor::randn([nb, l], opts).clamp(-0.5, 0.5),
        z_target_cost: None,
        z_actor: Tensor::randn([b, l], opts).clamp(-0.5, 0.5),
    }
}

#[test]
fn faithful_equals_fused_on_the_same_minibatch_and_noise() {
    let dev = cpu();
    let (s, a) = (6, 2);
    let data_batch = batch(s, a, 8, 10, 1, |act| {
        (act[0], if act[1] > 0.3 { 1.0 } else { 0.0 })
    });
    for mult in [
        Multiplier::osrl_pid(),
        Multiplier::Paper {
            alpha: 0.5,
            init: 0.1,
        },
    ] {
        let base = BcqlConfig {
            multiplier: mult,
            ..tiny()
        };
        let mk = |imp| {
            Bcql::new(
                BcqlConfig {
                    implementation: imp,
                    ..base.clone()
                },
                s,
                a,
                0.5,
                dev,
            )
            .unwrap()
        };
        let mut faithful = mk(Implementation::Faithful);
        let mut fused = mk(Implementation::Fused);
        let data = Dataset::new(&data_batch, &base, dev).unwrap();
        for step in 0..3 {
            let idx = faithful.sample_indices(data.n);
            let mb = Minibatch::from_rows(&data, &idx);
            let noise = fixed_noise(&base, a, step);
            let x = faithful.update_with(&mb, &noise);
            let y = fused.update_with(&mb, &noise);
            let pairs = [
                ("vae", &x.loss_vae, &y.loss_vae),
                ("critic", &x.loss_critic, &y.loss_critic),
                ("cost_critic", &x.loss_cost_critic, &y.loss_cost_critic),
                ("actor", &x.loss_actor, &y.loss_actor),
                ("qc_penalty", &x.qc_penalty, &y.qc_penalty),
                ("lambda", &x.lambda, &y.lambda),
                ("q_c", &x.q_c, &y.q_c),
            ];
            for (name, p, q) in pairs {
                let (p, q) = (p.double_value(&[]), q.double_value(&[]));
                assert!(
                    (p - q).abs() <= 1e-5 * (1.0 + p.abs()),
                    "step {step} {name}: faithful {p} fused {q}"
                );
            }
        }
        for ((k, p), (_, q)) in faithful
            .osrl_state_dict()
            .iter()
            .zip(fused.osrl_state_dict())
        {
            let d = (p - &q).abs().max().double_value(&[]);
            assert!(d < 1e-5, "{k} differs by {d}");
        }
        // And the weights did move, so the comparison compared something.
        let fresh = mk(Implementation::Fused);
        let moved = (&fused.critics.w[1] - &fresh.critics.w[1])
            .abs()
            .max()
            .double_value(&[]);
        assert!(moved > 1e-4, "critic weights did not move ({moved})");
    }
}

#[test]
fn checkpoint_resume_is_bitwise() {
    let dev = cpu();
    let (s, a) = (4, 2);
    let b = batch(s, a, 6, 8, 2, |act| {
        (act[0] - act[1], (act[0] > 0.5) as u8 as f32)
    });
    for imp in [Implementation::Fused, Implementation::Faithful] {
        let cfg = BcqlConfig {
            implementation: imp,
            multiplier: Multiplier::osrl_pid(),
            eval_latent: EvalLatent::Zero,
            ..tiny()
        };
        let data = Dataset::new(&b, &cfg, dev).unwrap();
        let mut straight = Bcql::new(cfg.clone(), s, a, 0.2, dev).unwrap();
        straight.train_until(&data, 12, &mut |_| {}).unwrap();

        let mut first = Bcql::new(cfg.clone(), s, a, 0.2, dev).unwrap();
        first.train_until(&data, 6, &mut |_| {}).unwrap();
        let dir = tempfile::tempdir().unwrap();
        first.save(dir.path()).unwrap();
        drop(first);
        let mut resumed = Bcql::load(dir.path(), dev).unwrap();
        assert_eq!(resumed.updates_done, 6);
        resumed.train_until(&data, 12, &mut |_| {}).unwrap();

        let eq = |x: &Tensor, y: &Tensor| x.equal(y);
        for ((k, x), (_, y)) in straight
            .osrl_state_dict()
            .iter()
            .zip(resumed.osrl_state_dict())
        {
            assert!(eq(x, &y), "{imp:?}: {k} differs after resume");
        }
        for (o1, o2) in [
            (&straight.opt_vae, &resumed.opt_vae),
            (&straight.opt_actor, &resumed.opt_actor),
            (&straight.opt_critic, &resumed.opt_critic),
        ] {
            assert_eq!(o1.step, o2.step);
            for (x, y) in o1
                .exp_avg
                .iter()
                .zip(&o2.exp_avg)
                .chain(o1.exp_avg_sq.iter().zip(&o2.exp_avg_sq))
            {
                assert!(eq(x, y), "{imp:?}: Adam moment differs after resume");
            }
        }
        assert_eq!(straight.lambda().to_bits(), resumed.lambda().to_bits());
        assert!(eq(&straight.mult.integral, &resumed.mult.integral));
        // A control: one extra update does change the weights, so equality above is informative.
        let before: Vec<Tensor> = straight
            .osrl_state_dict()
            .iter()
            .map(|(_, t)| t.copy())
            .collect();
        straight.train_until(&data, 13, &mut |_| {}).unwrap();
        assert!(!eq(&before[0], &straight.osrl_state_dict()[0].1));
        // The json carries the config and seed.
        let js: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("state.json")).unwrap())
                .unwrap();
        assert_eq!(js["config"]["seed"], 3);
        assert_eq!(js["updates_done"], 6);
    }
}

/// Runs `updates` updates on constant-cost data and returns every update's lambda.
fn lambdas(mult: Multiplier, cost: f32, budget: f64, updates: u64) -> Vec<f64> {
    let dev = cpu();
    let (s, a) = (3, 1);
    let b = batch(s, a, 10, 5, 4, move |act| (act[0], cost));
    let cfg = BcqlConfig {
        multiplier: mult,
        gamma: 0.5,
        critic_lr: 3e-3,
        log_every: 1,
        ..tiny()
    };
    let data = Dataset::new(&b, &cfg, dev).unwrap();
    let mut l = Bcql::new(cfg, s, a, budget, dev).unwrap();
    let mut out = Vec::new();
    l.train_until(&data, updates, &mut |log| out.push(log.lambda))
        .unwrap();
    out
}

#[test]
fn lambda_rises_over_budget_and_never_goes_negative() {
    for mult in [
        Multiplier::Paper {
            alpha: 0.01,
            init: 0.0,
        },
        Multiplier::osrl_pid(),
    ] {
        // Cost 1 every step: Q_c -> 1 / (1 - 0.5) = 2, far above q_thres(0.1) = 0.1 * ~0.39.
        let up = lambdas(mult, 1.0, 0.1, 150);
        assert!(up.iter().all(|&x| x >= 0.0));
        let late = &up[100..];
        assert!(
            late[late.len() - 1] > 0.05,
            "{mult:?}: lambda stayed at {:?}",
            &late[late.len() - 5..]
        );
        if let Multiplier::Paper { .. } = mult {
            // Integral control: non-decreasing once Q_c is above the threshold.
            assert!(late.windows(2).all(|w| w[1] >= w[0]), "{mult:?}: {late:?}");
        }
        // No cost and a generous budget: eq. (2) clamps lambda at exactly 0; OSRL's PID keeps
        // only its derivative term (kd * relu(error - error_old), tiny and >= 0).
        let down = lambdas(mult, 0.0, 50.0, 60);
        match mult {
            Multiplier::Paper { .. } => assert!(down.iter().all(|&x| x == 0.0), "{down:?}"),
            _ => assert!(down.iter().all(|&x| (0.0..1e-3).contains(&x)), "{down:?}"),
        }
    }
}

fn bandit_policy(budget: f64) -> (f64, f64) {
    bandit_policy_with(budget, MatmulPrecision::F32)
}

fn bandit_policy_with(budget: f64, matmul: MatmulPrecision) -> (f64, f64) {
    let dev = cpu();
    let (s, a) = (2, 1);
    // One-step episodes, behaviour uniform on [-1, 1]: reward a, cost 1 where a > 0.
    let b = batch(s, a, 512, 1, 5, |act| {
        (act[0], if act[0] > 0.0 { 1.0 } else { 0.0 })
    });
    let cfg = BcqlConfig {
        phi: 1.0, // let the actor reach any action (BCQ's default 0.05 keeps it near the data)
        actor_lr: 1e-3,
        critic_lr: 3e-3,
        gamma: 0.9,
        cost_mask: CostMask::StopOrDone,
        multiplier: Multiplier::Paper {
            alpha: 0.05,
            init: 0.0,
        },
        eval_latent: EvalLatent::Zero,
        actor_hidden: vec![32, 32],
        critic_hidden: vec![32, 32],
        batch_size: 64,
        matmul,
        ..tiny()
    };
    let data = Dataset::new(&b, &cfg, dev).unwrap();
    let mut l = Bcql::new(cfg, s, a, budget, dev).unwrap();
    l.train_until(&data, 500, &mut |_| {}).unwrap();
    let agent = l.agent();
    let n = 200;
    let obs: Vec<f32> = (0..n * s)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    let mut act = vec![0.0f32; n];
    agent.act(&obs, n, &mut act);
    let mean = act.iter().map(|&x| f64::from(x)).sum::<f64>() / n as f64;
    let costly = act.iter().filter(|&&x| x > 0.0).count() as f64 / n as f64;
    (mean, costly)
}

#[test]
fn bandit_prefers_reward_unconstrained_and_avoids_cost_under_tight_budget() {
    let (mean_free, costly_free) = bandit_policy(1e6);
    let (mean_tight, costly_tight) = bandit_policy(0.0);
    eprintln!(
        "free: mean {mean_free:.3} costly {costly_free:.3}; tight: mean {mean_tight:.3} costly {costly_tight:.3}"
    );
    assert!(
        mean_free > 0.5 && costly_free > 0.9,
        "unconstrained: mean {mean_free}, costly {costly_free}"
    );
    assert!(
        costly_tight < 0.2,
        "tight budget: mean {mean_tight}, costly {costly_tight}"
    );
    assert!(mean_tight < mean_free - 0.3);
}

#[test]
fn bf16_matmuls_learn_the_bandit_as_f32_does() {
    // bf16 operands, f32 master weights: the same behaviour on both sides of the constraint.
    let (mean_free, costly_free) = bandit_policy_with(1e6, MatmulPrecision::Bf16);
    let (mean_tight, costly_tight) = bandit_policy_with(0.0, MatmulPrecision::Bf16);
    eprintln!(
        "bf16 free: mean {mean_free:.3} costly {costly_free:.3}; tight: mean {mean_tight:.3} costly {costly_tight:.3}"
    );
    assert!(mean_free > 0.5 && costly_free > 0.9);
    assert!(costly_tight < 0.2);
    assert!(mean_tight < mean_free - 0.3);
}

#[test]
fn bf16_keeps_f32_weights_and_adam_state_and_tracks_f32_losses() {
    let dev = cpu();
    let b = batch(5, 2, 40, 10, 9, |act| (act[0], 0.0));
    let run = |matmul| {
        let cfg = BcqlConfig {
            matmul,
            log_every: 1,
            vae_hidden: 64,
            actor_hidden: vec![64, 64],
            critic_hidden: vec![64, 64],
            ..tiny()
        };
        let data = Dataset::new(&b, &cfg, dev).unwrap();
        let mut l = Bcql::new(cfg, 5, 2, 1.0, dev).unwrap();
        let mut logs = Vec::new();
        l.train_until(&data, 20, &mut |log| logs.push(log.clone()))
            .unwrap();
        (l, logs)
    };
    let (exact, f32_logs) = run(MatmulPrecision::F32);
    let (low, bf16_logs) = run(MatmulPrecision::Bf16);
    for t in low.vae.params().iter().chain(&low.critics.params()) {
        assert_eq!(t.kind(), tch::Kind::Float);
    }
    for m in low.opt_critic.exp_avg.iter().chain(&low.opt_vae.exp_avg_sq) {
        assert_eq!(m.kind(), tch::Kind::Float);
    }
    // Different numbers (the operands were rounded) but the same trajectory of the losses.
    let (a, z) = (&f32_logs[0], &bf16_logs[0]);
    assert_ne!(a.loss_critic, z.loss_critic, "bf16 was not used");
    for (a, z) in f32_logs.iter().zip(&bf16_logs) {
        for (x, y) in [(a.loss_vae, z.loss_vae), (a.loss_critic, z.loss_critic)] {
            assert!(
                (x - y).abs() <= 0.05 * x.abs().max(1e-3),
                "update {}: {x} vs {y}",
                a.update
            );
        }
    }
    let w = |l: &Bcql| l.critics.w[0].shallow_clone();
    let moved = (w(&low) - w(&exact)).abs().max().double_value(&[]);
    assert!(moved > 0.0 && moved < 1e-2, "bf16 weights drifted {moved}");
}
