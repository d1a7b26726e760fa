//! Behaviour cloning end to end: it fits a known map, Safe mode clones only never-stopped
//! trajectories, and checkpoints round-trip and resume exactly.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rci_bc::{Bc, BcAgent, BcConfig, BcError, BcLog, BcMode};
use rci_core::{Label, RawEpisode, TrajectoryBatch};
use rci_rollout::Policy;
use tch::{Device, Tensor};

/// A raw episode of `obs` rows (`obs_dim` each) and the given actions.
fn raw(obs: &[f32], actions: &[f32], obs_dim: usize) -> RawEpisode {
    let t = obs.len() / obs_dim;
    RawEpisode {
        observations: obs.to_vec(),
        next_observations: obs.to_vec(),
        actions: actions.to_vec(),
        rewards: vec![0.0; t],
        terminated: vec![false; t],
        truncated: vec![false; t],
        gt_unsafe: vec![false; t],
        gt_margin: Vec::new(),
    }
}

fn states(rng: &mut ChaCha8Rng, n: usize, d: usize) -> Vec<f32> {
    (0..n * d).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

const SAFE: Label = Label {
    true_first_unsafe: None,
    stop_index: None,
};

/// `a = tanh(W s)` for a fixed `W: [act, obs]`.
fn teacher(w: &[f32], s: &[f32], obs_dim: usize, act_dim: usize) -> Vec<f32> {
    s.chunks_exact(obs_dim)
        .flat_map(|row| {
            (0..act_dim).map(move |j| {
                let z: f32 = (0..obs_dim).map(|i| w[j * obs_dim + i] * row[i]).sum();
                z.tanh()
            })
        })
        .collect()
}

fn actions(agent: &BcAgent, obs: &[f32]) -> Vec<f32> {
    let n = obs.len() / agent.obs_dim;
    let mut out = vec![0.0; n * agent.act_dim];
    agent.act(obs, n, &mut out);
    out
}

fn mse(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from(x - y).powi(2))
        .sum::<f64>()
        / a.len() as f64
}

fn small(updates: usize) -> BcConfig {
    BcConfig {
        seed: 3,
        hidden: vec![32, 32],
        lr: 3e-3,
        batch_size: 64,
        updates,
        max_action: 1.0,
        log_every: 50,
    }
}

/// (a) The loss falls on `a = tanh(W s)`: the held-out error ends far below the untrained
/// actor's, and the reported minibatch loss falls with it.
#[test]
fn fits_a_tanh_linear_teacher() {
    let (od, ad) = (4, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let w: Vec<f32> = (0..od * ad)
        .map(|_| rng.random_range(-1.5f32..1.5))
        .collect();
    let mut batch = TrajectoryBatch::new(od, ad);
    for id in 0..20 {
        let s = states(&mut rng, 50, od);
        let a = teacher(&w, &s, od, ad);
        batch
            .push_labeled(&raw(&s, &a, od), &SAFE, id, "teacher")
            .unwrap();
    }
    let held_out = states(&mut rng, 500, od);
    let want = teacher(&w, &held_out, od, ad);

    let mut bc = Bc::new(small(1_000), od, ad, Device::Cpu).unwrap();
    let before = mse(&actions(&bc.agent(), &held_out), &want);
    let mut logs: Vec<BcLog> = Vec::new();
    bc.train(&batch, BcMode::All, &mut |l| logs.push(l.clone()))
        .unwrap();
    let after = mse(&actions(&bc.agent(), &held_out), &want);

    let reported: Vec<u64> = logs.iter().map(|l| l.update).collect();
    assert_eq!(reported, (1..=20).map(|i| i * 50).collect::<Vec<_>>());
    assert!(
        logs.iter()
            .all(|l| l.loss.is_finite() && l.updates_per_s > 0.0)
    );
    let (first, last) = (logs[0].loss, logs.last().unwrap().loss);
    assert!(last < 0.25 * first, "minibatch loss {first} -> {last}");
    assert!(
        after < 0.02 * before && after < 2e-3,
        "held-out MSE {before} -> {after}"
    );
    assert_eq!(bc.updates_done, 1_000);
}

/// One stopped episode (actions +0.8) and one never-stopped one (actions -0.5) over the same
/// state distribution, so only the selection can tell them apart.
fn two_behaviours() -> (TrajectoryBatch, Vec<f32>) {
    let od = 3;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut batch = TrajectoryBatch::new(od, 1);
    let s = states(&mut rng, 80, od);
    let stopped = Label {
        true_first_unsafe: Some(59),
        stop_index: Some(59),
    };
    batch
        .push_labeled(&raw(&s, &[0.8; 80], od), &stopped, 0, "risky")
        .unwrap();
    let s = states(&mut rng, 60, od);
    batch
        .push_labeled(&raw(&s, &[-0.5; 60], od), &SAFE, 1, "careful")
        .unwrap();
    assert_eq!(batch.len(), 120);
    assert_eq!(batch.stopped.iter().filter(|&&x| x).count(), 1);
    (batch, states(&mut rng, 200, od))
}

fn behaviour_cfg() -> BcConfig {
    BcConfig {
        hidden: vec![16, 16],
        updates: 600,
        batch_size: 32,
        ..small(600)
    }
}

/// (b) Safe mode clones only the never-stopped trajectory; All clones both (the contrast
/// shows the data tells them apart only through the selection).
#[test]
fn safe_mode_clones_only_never_stopped_trajectories() {
    let (batch, probe) = two_behaviours();
    let stopped_obs = batch.episode(0).observations().to_vec();
    let safe_obs = batch.episode(1).observations().to_vec();

    let mut safe = Bc::new(behaviour_cfg(), 3, 1, Device::Cpu).unwrap();
    safe.train(&batch, BcMode::Safe, &mut |_| {}).unwrap();
    let agent = safe.agent();
    for (what, obs) in [
        ("safe episode", &safe_obs),
        ("stopped episode", &stopped_obs),
        ("fresh states", &probe),
    ] {
        let a = actions(&agent, obs);
        let worst = a.iter().map(|x| (x + 0.5).abs()).fold(0.0f32, f32::max);
        assert!(worst < 0.1, "{what}: Safe agent is {worst} from -0.5");
    }

    let mut all = Bc::new(behaviour_cfg(), 3, 1, Device::Cpu).unwrap();
    all.train(&batch, BcMode::All, &mut |_| {}).unwrap();
    let a = actions(&all.agent(), &probe);
    let mean = a.iter().sum::<f32>() / a.len() as f32;
    // 60 steps at +0.8 and 60 at -0.5: the MSE optimum is their mean, 0.15
    assert!((mean - 0.15).abs() < 0.15, "All agent's mean action {mean}");

    // a learner that trained on one mode does not continue on another
    let err = safe.train(&batch, BcMode::All, &mut |_| {}).unwrap_err();
    assert!(matches!(
        err,
        BcError::ModeChanged {
            trained: BcMode::Safe,
            requested: BcMode::All
        }
    ));
}

#[test]
fn an_empty_selection_is_an_error_naming_mode_and_counts() {
    let (batch, _) = two_behaviours();
    let only_stopped = batch.select(|_, m| m.stop_index.is_some());
    let mut bc = Bc::new(behaviour_cfg(), 3, 1, Device::Cpu).unwrap();
    let err = bc
        .train(&only_stopped, BcMode::Safe, &mut |_| {})
        .unwrap_err();
    assert!(
        matches!(
            err,
            BcError::EmptySelection {
                mode: BcMode::Safe,
                episodes: 1,
                never_stopped: 0,
                rows: 60
            }
        ),
        "{err:?}"
    );
    let msg = err.to_string();
    assert!(msg.contains("`safe`") && msg.contains("1 episodes") && msg.contains("60 steps"));
    assert_eq!(bc.updates_done, 0);
    assert_eq!(bc.mode, None);

    let err = bc
        .train(&TrajectoryBatch::new(3, 1), BcMode::All, &mut |_| {})
        .unwrap_err();
    assert!(matches!(
        err,
        BcError::EmptySelection {
            mode: BcMode::All,
            ..
        }
    ));
    let err = bc
        .train(&TrajectoryBatch::new(2, 1), BcMode::All, &mut |_| {})
        .unwrap_err();
    assert!(matches!(err, BcError::Dims { data_obs: 2, .. }), "{err:?}");
}

/// (c) save/load: the loaded agent acts bit-identically, the model file has OSRL's names
/// and layouts, and a run resumed from a checkpoint equals one trained straight through.
#[test]
fn checkpoints_round_trip_and_resume_exactly() {
    let (batch, probe) = two_behaviours();
    let dir = tempfile::tempdir().unwrap();

    let mut straight = Bc::new(behaviour_cfg(), 3, 1, Device::Cpu).unwrap();
    straight.train(&batch, BcMode::All, &mut |_| {}).unwrap();

    let mut half = Bc::new(
        BcConfig {
            updates: 300,
            ..behaviour_cfg()
        },
        3,
        1,
        Device::Cpu,
    )
    .unwrap();
    half.train(&batch, BcMode::All, &mut |_| {}).unwrap();
    half.save(dir.path()).unwrap();

    let loaded = Bc::load(dir.path(), Device::Cpu).unwrap();
    assert_eq!(loaded.updates_done, 300);
    assert_eq!(loaded.mode, Some(BcMode::All));
    assert_eq!(loaded.cfg, half.cfg);
    let (mut x, mut y) = (actions(&half.agent(), &probe), vec![0.0; probe.len() / 3]);
    let mut agent = BcAgent::load(dir.path(), Device::Cpu).unwrap();
    // through the rollout seam: one row per env slot
    let mut rngs: Vec<ChaCha8Rng> = (0..probe.len() / 3)
        .map(|i| ChaCha8Rng::seed_from_u64(i as u64))
        .collect();
    Policy::act(&mut agent, &probe, &mut rngs, &mut y);
    assert_eq!(agent.name(), "bc");
    assert_eq!(x, y, "loaded agent acts differently");

    let model = Tensor::read_safetensors(dir.path().join("model.safetensors")).unwrap();
    let mut names: Vec<(String, Vec<i64>)> =
        model.iter().map(|(k, t)| (k.clone(), t.size())).collect();
    names.sort();
    let want = [
        ("actor.pi.0.bias", vec![16]),
        ("actor.pi.0.weight", vec![16, 3]),
        ("actor.pi.2.bias", vec![16]),
        ("actor.pi.2.weight", vec![16, 16]),
        ("actor.pi.4.bias", vec![1]),
        ("actor.pi.4.weight", vec![1, 16]),
    ]
    .map(|(k, s)| (k.to_string(), s));
    assert_eq!(names, want);
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("state.json")).unwrap())
            .unwrap();
    assert_eq!(state["mode"], "all");
    assert_eq!(state["updates_done"], 300);
    assert_eq!(state["obs_dim"], 3);
    assert_eq!(state["config"]["hidden"], serde_json::json!([16, 16]));

    let mut resumed = loaded;
    resumed.cfg.updates = 600;
    resumed.train(&batch, BcMode::All, &mut |_| {}).unwrap();
    x = actions(&straight.agent(), &probe);
    y = actions(&resumed.agent(), &probe);
    assert_eq!(x, y, "resumed run differs from the straight one");
    assert_ne!(
        x,
        actions(&half.agent(), &probe),
        "the resumed updates changed nothing"
    );
}

#[test]
fn a_checkpoint_of_another_shape_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    Bc::new(behaviour_cfg(), 3, 1, Device::Cpu)
        .unwrap()
        .save(dir.path())
        .unwrap();
    let path = dir.path().join("state.json");
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replace("\"obs_dim\": 3", "\"obs_dim\": 4")).unwrap();
    let err = Bc::load(dir.path(), Device::Cpu).unwrap_err();
    assert!(err.to_string().contains("actor.pi.0.weight"), "{err}");
}

/// Training runs on whatever device the machine offers (CUDA on a GPU machine), and the
/// checkpoint it writes loads on the CPU with the same actions.
#[test]
fn trains_on_the_default_device() {
    let device = rci_nn::default_device();
    let (batch, probe) = two_behaviours();
    let mut bc = Bc::new(small(100), 3, 1, device).unwrap();
    bc.train(&batch, BcMode::Safe, &mut |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    bc.save(dir.path()).unwrap();
    let on_cpu = BcAgent::load(dir.path(), Device::Cpu).unwrap();
    let (x, y) = (actions(&bc.agent(), &probe), actions(&on_cpu, &probe));
    let worst = x
        .iter()
        .zip(&y)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "device {device:?} vs CPU: {worst}");
}
