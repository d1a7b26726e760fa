//! A stacked run equals the same run trained alone: every logged figure (losses, lambda,
//! Q estimates) over the first 200 updates within 1e-4 relative, for runs that differ in
//! seed, budget, multiplier rule and dataset; and the state written back continues alone
//! exactly as the run alone continues.

use rci_bcql::{Bcql, BcqlConfig, Dataset, Implementation, Multiplier, StackedBcql, TrainLog};
use rci_nn::MatmulPrecision;
use tch::Device;

const S: usize = 7;
const A: usize = 2;
const UPDATES: u64 = 200;

fn base() -> BcqlConfig {
    BcqlConfig {
        actor_hidden: vec![32, 32],
        critic_hidden: vec![32, 32],
        vae_hidden: 48,
        batch_size: 64,
        log_every: 1,
        updates: UPDATES as usize,
        episode_len: 40,
        ..BcqlConfig::quick()
    }
}

/// (seed, multiplier, budget d, dataset) of the stacked runs: the budgets are tight enough
/// that every constrained multiplier moves within the test's updates.
fn runs() -> Vec<(u64, Multiplier, f64, usize)> {
    vec![
        (
            1,
            Multiplier::Paper {
                alpha: 0.05,
                init: 0.0,
            },
            0.0,
            0,
        ),
        (2, Multiplier::Off, 0.0, 1),
        (
            3,
            Multiplier::Pid {
                kp: 0.5,
                ki: 0.05,
                kd: 0.1,
            },
            0.01,
            0,
        ),
        (
            4,
            Multiplier::Paper {
                alpha: 0.02,
                init: 0.5,
            },
            0.0,
            1,
        ),
    ]
}

fn config(seed: u64, m: Multiplier) -> BcqlConfig {
    BcqlConfig {
        seed,
        multiplier: m,
        matmul: MATMUL.with(|c| c.get()),
        ..base()
    }
}

thread_local! {
    /// The matmul precision of the runs `config` makes (each test runs on its own thread).
    static MATMUL: std::cell::Cell<MatmulPrecision> = const { std::cell::Cell::new(MatmulPrecision::F32) };
}

fn datasets() -> [Dataset; 2] {
    [
        Dataset::random(3_000, S, A, 11, Device::Cpu),
        Dataset::random(3_000, S, A, 12, Device::Cpu),
    ]
}

fn figures(l: &TrainLog) -> [(&'static str, f64); 8] {
    [
        ("loss_vae", l.loss_vae),
        ("loss_critic", l.loss_critic),
        ("loss_cost_critic", l.loss_cost_critic),
        ("loss_actor", l.loss_actor),
        ("qc_penalty", l.qc_penalty),
        ("lambda", l.lambda),
        ("q_r", l.q_r),
        ("q_c", l.q_c),
    ]
}

/// Largest difference over every logged figure, relative to that figure's largest magnitude
/// over both logs. Relative to the value itself, a figure crossing zero (`qc_penalty` while
/// lambda is ~0, `q_c` at ~1e-5) turned rounding into 100% "errors" on CPUs whose kernels
/// round in another order (found on an AMD EPYC without AVX-512 or AMX).
fn max_rel(alone: &[TrainLog], stacked: &[TrainLog]) -> (f64, String) {
    assert_eq!(alone.len(), stacked.len());
    let n = figures(&alone[0]).len();
    let mut scale = vec![0.0f64; n];
    for l in alone.iter().chain(stacked) {
        for (i, (_, v)) in figures(l).into_iter().enumerate() {
            scale[i] = scale[i].max(v.abs());
        }
    }
    let mut worst = (0.0f64, String::new());
    for (x, y) in alone.iter().zip(stacked) {
        assert_eq!(x.update, y.update);
        for (i, ((name, a), (_, b))) in figures(x).into_iter().zip(figures(y)).enumerate() {
            let rel = if scale[i] == 0.0 {
                0.0
            } else {
                (a - b).abs() / scale[i]
            };
            if rel > worst.0 {
                worst = (rel, format!("{name} at update {}: {a} vs {b}", x.update));
            }
        }
    }
    worst
}

fn alone(data: &[Dataset; 2], until: u64) -> Vec<(Bcql, Vec<TrainLog>)> {
    runs()
        .into_iter()
        .map(|(seed, m, d, w)| {
            let mut l = Bcql::new(config(seed, m), S, A, d, Device::Cpu).unwrap();
            let mut logs = Vec::new();
            l.train_until(&data[w], until, &mut |log| logs.push(log.clone()))
                .unwrap();
            (l, logs)
        })
        .collect()
}

fn stacked(data: &[Dataset; 2]) -> (Vec<Bcql>, Vec<Vec<TrainLog>>) {
    let spec = runs();
    let learners = spec
        .iter()
        .map(|&(seed, m, d, _)| Bcql::new(config(seed, m), S, A, d, Device::Cpu).unwrap())
        .collect();
    let which: Vec<usize> = spec.iter().map(|r| r.3).collect();
    let mut st = StackedBcql::new(learners, &[&data[0], &data[1]], &which).unwrap();
    let mut logs = vec![Vec::new(); spec.len()];
    st.train_until(UPDATES, &mut |k, log| logs[k].push(log.clone()))
        .unwrap();
    (st.into_runs(), logs)
}

#[test]
fn a_stacked_run_equals_the_same_run_alone() {
    let data = datasets();
    let solo = alone(&data, UPDATES);
    let (_, logs) = stacked(&data);
    for (k, ((_, a), s)) in solo.iter().zip(&logs).enumerate() {
        assert_eq!(a.len(), UPDATES as usize);
        let (rel, at) = max_rel(a, s);
        eprintln!("run {k}: max relative difference {rel:.2e} ({at})");
        assert!(rel <= 1e-4, "run {k}: {rel:.2e} at {at}");
    }
    // The multipliers did move, by their own rules: the test compares constrained runs.
    let most = |k: usize| logs[k].iter().map(|l| l.lambda).fold(0.0, f64::max);
    let all: Vec<f64> = (0..4).map(most).collect();
    assert!(all[0] > 0.0 && all[2] > 0.0, "largest lambdas {all:?}");
    let last3 = logs[3].last().unwrap().lambda;
    assert!(
        last3 > 0.0 && last3 != 0.5,
        "run 3 starts at 0.5 and moves: {last3}"
    );
    assert_eq!(all[1], 0.0, "the Off run keeps lambda 0");
}

#[test]
fn a_stacked_bf16_run_equals_the_same_bf16_run_alone() {
    MATMUL.with(|c| c.set(MatmulPrecision::Bf16));
    let data = datasets();
    let solo = alone(&data, UPDATES);
    let (_, logs) = stacked(&data);
    // Where the CPU has bf16 units the kernels sum a stacked and a lone product in the same
    // order. Without them libtorch emulates bf16 and rounds each product's f32 sum to bf16:
    // a different summation order then moves a value by up to 2^-8, and those steps compound
    // from update to update (2e-2 of a figure's scale after 200 updates on an AMD EPYC with
    // neither AVX-512 nor AMX, 1e-4 over 200 with AMX). There the test compares the first 50
    // updates (7e-4 measured there) at 5e-3: enough to catch runs that mix, whose figures differ
    // at the first update.
    let (upto, tol) = if rci_nn::bf16_units().is_some() {
        (UPDATES as usize, 1e-4)
    } else {
        (50, 5e-3)
    };
    for (k, ((_, a), s)) in solo.iter().zip(&logs).enumerate() {
        let (rel, at) = max_rel(&a[..upto], &s[..upto]);
        eprintln!("bf16 run {k}: max relative difference {rel:.2e} over {upto} updates ({at})");
        assert!(rel <= tol, "bf16 run {k}: {rel:.2e} at {at}");
    }
}

#[test]
fn the_runs_written_back_continue_alone_as_the_runs_alone() {
    let data = datasets();
    let solo = alone(&data, UPDATES + 50);
    let (runs_back, _) = stacked(&data);
    for (k, (mut r, (reference, ref_logs))) in runs_back.into_iter().zip(solo).enumerate() {
        assert_eq!(r.updates_done, UPDATES);
        let w = runs()[k].3;
        let mut logs = Vec::new();
        r.train_until(&data[w], UPDATES + 50, &mut |log| logs.push(log.clone()))
            .unwrap();
        // Rounding differences compound with updates: 50 more updates after 200 reached
        // 3e-4 of a figure's scale on an AMD EPYC (AVX2 only); a run resumed with another
        // run's state would differ at its first update.
        let (rel, at) = max_rel(&ref_logs[UPDATES as usize..], &logs);
        eprintln!("run {k} resumed: max relative difference {rel:.2e} ({at})");
        assert!(rel <= 2e-3, "run {k} resumed: {rel:.2e} at {at}");
        assert!(
            (r.lambda() - reference.lambda()).abs() <= 1e-4 * reference.lambda().abs().max(1e-6)
        );
        // The written-back run saves and loads as any run.
        let dir = tempfile::tempdir().unwrap();
        r.save(dir.path()).unwrap();
        let back = Bcql::load(dir.path(), Device::Cpu).unwrap();
        assert_eq!(back.updates_done, UPDATES + 50);
    }
}

#[test]
fn a_stack_refuses_what_it_cannot_train() {
    let data = datasets();
    let make = |cfg: BcqlConfig| Bcql::new(cfg, S, A, 0.1, Device::Cpu).unwrap();
    let err = |runs: Vec<Bcql>, which: &[usize]| {
        StackedBcql::new(runs, &[&data[0], &data[1]], which)
            .unwrap_err()
            .to_string()
    };
    let faithful = BcqlConfig {
        implementation: Implementation::Faithful,
        ..base()
    };
    assert!(err(vec![make(faithful)], &[0]).contains("Fused"));
    let other_lr = BcqlConfig {
        critic_lr: 1e-2,
        ..base()
    };
    assert!(err(vec![make(base()), make(other_lr)], &[0, 0]).contains("run 1"));
    assert!(err(vec![make(base())], &[2]).contains("dataset index 2"));
    assert!(err(vec![make(base())], &[0, 1]).contains("1 runs but 2"));
    assert!(err(Vec::new(), &[]).contains("no runs"));
    let short = Dataset::random(100, S, A, 1, Device::Cpu);
    let e = StackedBcql::new(vec![make(base())], &[&data[0], &short], &[0])
        .unwrap_err()
        .to_string();
    assert!(e.contains("dataset 1 has 100 rows"), "{e}");
}
