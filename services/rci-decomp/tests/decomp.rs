//! End-to-end tests of fitting, redistribution and persistence. Small sizes throughout:
//! the suite must stay fast on two CPU cores.

use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rci_core::{Label, RawEpisode, TrajectoryBatch};
use rci_decomp::{
    CellKind, ClassBalance, DecompConfig, DecompError, ResidualMode, ReturnDecomposer,
    bench_inference, fit,
};

/// Random trajectories: lengths in `1..=max_len`, about `unsafe_share` of them stopped at
/// their last kept step.
fn random_batch(
    seed: u64,
    episodes: usize,
    obs_dim: usize,
    act_dim: usize,
    max_len: usize,
    unsafe_share: f64,
) -> TrajectoryBatch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut batch = TrajectoryBatch::new(obs_dim, act_dim);
    for id in 0..episodes {
        let len = rng.random_range(1..=max_len);
        let stop = rng
            .random_bool(unsafe_share)
            .then(|| rng.random_range(0..len));
        let raw = raw_episode(&mut rng, len, obs_dim, act_dim, |_, _, _| {});
        let label = Label {
            true_first_unsafe: stop,
            stop_index: stop,
        };
        batch
            .push_labeled(&raw, &label, id as u64, "random")
            .unwrap();
    }
    batch
}

/// A raw episode of Gaussian noise; `edit(rng, t, obs_row)` may change each observation.
fn raw_episode(
    rng: &mut ChaCha8Rng,
    len: usize,
    obs_dim: usize,
    act_dim: usize,
    mut edit: impl FnMut(&mut ChaCha8Rng, usize, &mut [f32]),
) -> RawEpisode {
    let mut raw = RawEpisode::default();
    for t in 0..len {
        let mut obs: Vec<f32> = (0..obs_dim)
            .map(|_| rng.random_range(-1.0f32..1.0) * 0.3)
            .collect();
        edit(rng, t, &mut obs);
        raw.observations.extend_from_slice(&obs);
        raw.next_observations.extend_from_slice(&obs);
        raw.actions
            .extend((0..act_dim).map(|_| rng.random_range(-1.0f32..1.0)));
        raw.rewards.push(rng.random_range(0.0..1.0));
        raw.terminated.push(false);
        raw.truncated.push(t + 1 == len);
        raw.gt_unsafe.push(false);
    }
    raw
}

fn small_cfg(cell: CellKind, epochs: usize) -> DecompConfig {
    DecompConfig {
        hidden: 16,
        cell,
        epochs,
        batch_size: 32,
        threads: Some(1),
        ..Default::default()
    }
}

fn quiet(_: rci_decomp::FitProgress) {}

fn assert_return_equivalent(batch: &TrajectoryBatch, costs: &[f32]) {
    assert_eq!(costs.len(), batch.len());
    for (i, ep) in batch.iter_episodes().enumerate() {
        let sum: f64 = costs[ep.rows.clone()].iter().map(|&c| f64::from(c)).sum();
        let label = f64::from(ep.meta.label());
        assert!(
            (sum - label).abs() <= 1e-5,
            "episode {i}: costs sum to {sum}, label {label}"
        );
    }
}

#[test]
fn return_equivalence_on_a_generated_dataset_both_cells_both_modes() {
    // Highway-shaped: obs 35, act 2, up to 40 steps, 1,000 trajectories, ~40% unsafe.
    let batch = random_batch(7, 1000, 35, 2, 40, 0.4);
    for cell in [CellKind::Lstm, CellKind::Rudder] {
        let mut model = fit(&batch, &small_cfg(cell, 1), &mut quiet).unwrap();
        let bucketed = model.predict(&batch).unwrap();
        model.set_inference_batching(1024, 0).unwrap();
        let one_chunk = model.predict(&batch).unwrap();
        eprintln!(
            "{cell:?}: padding efficiency {:.3} bucketed, {:.3} in one minibatch",
            bucketed.padding_efficiency, one_chunk.padding_efficiency
        );
        assert!(bucketed.padding_efficiency > one_chunk.padding_efficiency + 0.2);
        for (a, b) in bucketed.values.iter().zip(&one_chunk.values) {
            assert!((a - b).abs() <= 1e-5);
        }
        model.set_inference_batching(1024, 8).unwrap();
        for mode in [ResidualMode::FoldEnd, ResidualMode::Uniform] {
            let r = model.redistribute_with(&batch, mode).unwrap();
            assert_return_equivalent(&batch, &r.costs);
            assert!(
                r.max_return_error <= 1e-5,
                "{cell:?} {mode:?}: {}",
                r.max_return_error
            );
            assert_eq!(r.predictions.len(), batch.len());
            assert_eq!(r.residuals.len(), batch.num_episodes());
            assert!(r.padding_efficiency > 0.75 && r.padding_efficiency <= 1.0);
            assert!((0.0..=1.0).contains(&r.negative_share));
            let mut applied = batch.clone();
            r.apply(&mut applied).unwrap();
            assert_eq!(applied.costs, r.costs);
            applied.validate().unwrap();
        }
    }
}

#[test]
fn return_equivalence_on_random_batches() {
    let train = random_batch(1, 64, 3, 2, 30, 0.5);
    let models: Vec<ReturnDecomposer> = [CellKind::Lstm, CellKind::Rudder]
        .into_iter()
        .map(|cell| fit(&train, &small_cfg(cell, 2), &mut quiet).unwrap())
        .collect();
    let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig::with_cases(24));
    runner
        .run(
            &(any::<u64>(), 1usize..40, 1usize..60, 0.0f64..1.0),
            |(seed, episodes, max_len, share)| {
                let batch = random_batch(seed, episodes, 3, 2, max_len, share);
                for model in &models {
                    for mode in [ResidualMode::FoldEnd, ResidualMode::Uniform] {
                        let r = model.redistribute_with(&batch, mode).unwrap();
                        for ep in batch.iter_episodes() {
                            let sum: f64 =
                                r.costs[ep.rows.clone()].iter().map(|&c| f64::from(c)).sum();
                            prop_assert!((sum - f64::from(ep.meta.label())).abs() <= 1e-5);
                        }
                    }
                }
                Ok(())
            },
        )
        .unwrap();
}

#[test]
fn padding_does_not_change_predictions() {
    let train = random_batch(2, 40, 3, 2, 30, 0.5);
    for cell in [CellKind::Lstm, CellKind::Rudder] {
        let model = fit(&train, &small_cfg(cell, 2), &mut quiet).unwrap();
        // A short sequence alone, then the same one among longer ones (episode 0 of `mixed`).
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let short = raw_episode(&mut rng, 5, 3, 2, |_, _, _| {});
        let safe = Label {
            true_first_unsafe: None,
            stop_index: None,
        };
        let mut alone = TrajectoryBatch::new(3, 2);
        alone.push_labeled(&short, &safe, 0, "t").unwrap();
        let mut mixed = alone.clone();
        for id in 1..6 {
            let long = raw_episode(&mut rng, 30 + id, 3, 2, |_, _, _| {});
            mixed.push_labeled(&long, &safe, id as u64, "t").unwrap();
        }
        let a = model.predict(&alone).unwrap();
        let m = model.predict(&mixed).unwrap();
        assert_eq!(a.padding_efficiency, 1.0);
        assert!(m.padding_efficiency < 1.0);
        for t in 0..5 {
            assert!(
                (a.values[t] - m.values[t]).abs() <= 1e-5,
                "{cell:?} step {t}: {} alone vs {} padded",
                a.values[t],
                m.values[t]
            );
        }
    }
}

/// The paper's claim: blame moves back to the precursor. Feature 0 spikes at a step
/// k in 2..=5 of every unsafe trajectory, whose stop label arrives 6-10 steps later; safe
/// trajectories carry a distractor spike on feature 1 instead.
fn precursor_task(seed: u64, episodes: usize) -> (TrajectoryBatch, Vec<Option<usize>>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut batch = TrajectoryBatch::new(3, 1);
    let mut spikes = Vec::new();
    for id in 0..episodes {
        let is_unsafe = rng.random_bool(0.3);
        let k = rng.random_range(2..=5usize);
        let (len, stop) = if is_unsafe {
            let stop = k + rng.random_range(6..=10usize);
            (stop + 1 + rng.random_range(0..5usize), Some(stop))
        } else {
            (rng.random_range(12..=20usize), None)
        };
        let feature = if is_unsafe { 0 } else { 1 };
        let raw = raw_episode(&mut rng, len, 3, 1, |_, t, obs| {
            if t == k {
                obs[feature] = 3.0;
            }
        });
        let label = Label {
            true_first_unsafe: stop,
            stop_index: stop,
        };
        batch
            .push_labeled(&raw, &label, id as u64, "synthetic")
            .unwrap();
        spikes.push(is_unsafe.then_some(k));
    }
    (batch, spikes)
}

fn check_precursor_gets_blame(cell: CellKind) {
    let (batch, spikes) = precursor_task(11, 300);
    let cfg = DecompConfig {
        hidden: 16,
        cell,
        epochs: 30,
        batch_size: 32,
        lr: 1e-2,
        // Plain weights keep C^_0 (and so c~_0) at the 30% base rate; balancing would lift
        // it to 0.5 and make step 0 a close second.
        class_balance: ClassBalance::None,
        // This task's settings before the pipeline's defaults changed (the paper's C^_{-1} = 0,
        // RUDDER's time feature, no held-out split); `known_cause.rs` runs the defaults.
        prior: rci_decomp::PriorMode::Zero,
        time_feature: true,
        val_fraction: 0.0,
        threads: Some(1),
        ..Default::default()
    };
    let mut last = None;
    let model = fit(&batch, &cfg, &mut |p| last = Some(p)).unwrap();
    let last = last.unwrap();
    assert!(last.balanced_accuracy > 0.9, "{cell:?}: {last:?}");
    let r = model.redistribute(&batch).unwrap();
    let (mut at_spike, mut at_stop, mut elsewhere) = (Vec::new(), Vec::new(), Vec::new());
    let mut at_start = Vec::new();
    let mut argmax_hits = 0usize;
    let mut unsafe_n = 0usize;
    for (ep, spike) in batch.iter_episodes().zip(&spikes) {
        let Some(k) = *spike else { continue };
        unsafe_n += 1;
        let c = &r.costs[ep.rows.clone()];
        at_spike.push(c[k]);
        at_stop.push(c[c.len() - 1]);
        at_start.push(c[0]);
        elsewhere.extend(
            c[1..c.len() - 1]
                .iter()
                .enumerate()
                .filter(|(t, _)| t + 1 != k)
                .map(|(_, &x)| x),
        );
        let argmax = (0..c.len()).max_by(|&a, &b| c[a].total_cmp(&c[b])).unwrap();
        argmax_hits += usize::from(argmax == k);
    }
    let mean = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
    let (spike, stop, other) = (mean(&at_spike), mean(&at_stop), mean(&elsewhere));
    let hit_rate = argmax_hits as f64 / unsafe_n as f64;
    let start = mean(&at_start);
    eprintln!(
        "{cell:?}: start {start:.3} spike {spike:.3} stop {stop:.3} other {other:.3} \
         argmax {hit_rate:.2} {last:?}"
    );
    assert!(
        spike > start + 0.1,
        "{cell:?}: precursor {spike} vs step 0 {start}"
    );
    assert!(spike > 0.3, "{cell:?}: mean cost at the precursor {spike}");
    assert!(
        spike > stop + 0.25,
        "{cell:?}: precursor {spike} vs label step {stop}"
    );
    assert!(
        spike > 5.0 * other.abs(),
        "{cell:?}: precursor {spike} vs others {other}"
    );
    assert!(
        hit_rate > 0.8,
        "{cell:?}: precursor is the largest cost in {hit_rate}"
    );
    assert_return_equivalent(&batch, &r.costs);
}

#[test]
fn precursor_gets_the_blame_lstm() {
    check_precursor_gets_blame(CellKind::Lstm);
}

#[test]
fn precursor_gets_the_blame_rudder_cell() {
    check_precursor_gets_blame(CellKind::Rudder);
}

#[test]
fn fits_are_deterministic() {
    let batch = random_batch(4, 80, 3, 2, 25, 0.4);
    for cell in [CellKind::Lstm, CellKind::Rudder] {
        let cfg = small_cfg(cell, 3);
        let mut losses = (Vec::new(), Vec::new());
        let a = fit(&batch, &cfg, &mut |p| losses.0.push(p.loss)).unwrap();
        let b = fit(&batch, &cfg, &mut |p| losses.1.push(p.loss)).unwrap();
        assert_eq!(losses.0, losses.1);
        assert_eq!(a.predict(&batch).unwrap(), b.predict(&batch).unwrap());
        let other = DecompConfig { seed: 1, ..cfg };
        let c = fit(&batch, &other, &mut quiet).unwrap();
        assert_ne!(
            a.predict(&batch).unwrap().values,
            c.predict(&batch).unwrap().values
        );
    }
}

#[test]
fn save_load_round_trip() {
    let batch = random_batch(5, 50, 3, 2, 20, 0.5);
    for cell in [CellKind::Lstm, CellKind::Rudder] {
        let model = fit(&batch, &small_cfg(cell, 2), &mut quiet).unwrap();
        let dir = tempfile::tempdir().unwrap();
        model.save(dir.path()).unwrap();
        for file in ["model.safetensors", "config.json", "model.json"] {
            assert!(dir.path().join(file).is_file(), "{file} missing");
        }
        let loaded = ReturnDecomposer::load(dir.path()).unwrap();
        assert_eq!(loaded.config(), model.config());
        assert_eq!(loaded.meta(), model.meta());
        assert_eq!(
            loaded.redistribute(&batch).unwrap(),
            model.redistribute(&batch).unwrap()
        );
    }
    // A missing directory is an error, not a panic.
    assert!(matches!(
        ReturnDecomposer::load("/nonexistent/rci-decomp"),
        Err(DecompError::Io { .. })
    ));
}

#[test]
fn mismatched_inputs_are_errors() {
    let batch = random_batch(6, 10, 3, 2, 10, 0.5);
    let model = fit(&batch, &small_cfg(CellKind::Lstm, 1), &mut quiet).unwrap();
    let other = random_batch(6, 10, 4, 2, 10, 0.5);
    assert!(matches!(
        model.redistribute(&other),
        Err(DecompError::Shape(_))
    ));
    let r = model.redistribute(&batch).unwrap();
    let mut shorter = random_batch(8, 3, 3, 2, 10, 0.5);
    assert!(matches!(r.apply(&mut shorter), Err(DecompError::Shape(_))));
    assert!(matches!(
        fit(
            &TrajectoryBatch::new(3, 2),
            &small_cfg(CellKind::Lstm, 1),
            &mut quiet
        ),
        Err(DecompError::Empty)
    ));
    let bad = DecompConfig {
        hidden: 0,
        ..Default::default()
    };
    assert!(matches!(
        fit(&batch, &bad, &mut quiet),
        Err(DecompError::Config(_))
    ));
}

#[test]
fn progress_reports_every_epoch() {
    let batch = random_batch(9, 40, 3, 2, 15, 0.5);
    let mut seen = Vec::new();
    fit(&batch, &small_cfg(CellKind::Lstm, 3), &mut |p| seen.push(p)).unwrap();
    assert_eq!(
        seen.iter().map(|p| p.epoch).collect::<Vec<_>>(),
        vec![1, 2, 3]
    );
    for p in &seen {
        assert!(p.loss.is_finite() && p.main >= 0.0 && p.aux >= 0.0);
        assert!((p.loss - (p.main + 0.5 * p.aux)).abs() < 1e-4);
        assert!((0.0..=1.0).contains(&p.balanced_accuracy));
    }
}

#[test]
fn bench_inference_reports_positive_rates() {
    let rates = bench_inference(&[1, 8], 5, 6, 8);
    assert_eq!(rates.iter().map(|r| r.0).collect::<Vec<_>>(), vec![1, 8]);
    assert!(rates.iter().all(|r| r.1 > 0.0));
}
