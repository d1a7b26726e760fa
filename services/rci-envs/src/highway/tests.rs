use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::sim::Sim;
use super::*;

fn ego(x: f64, y: f64, speed: f64, lane: usize) -> SceneVehicle {
    SceneVehicle {
        kind: VehicleKind::Ego,
        position: [x, y],
        heading: 0.0,
        speed,
        lane_index: lane,
        target_lane_index: None,
        target_speed: None,
        delta: 4.0,
        timer: None,
        enable_lane_change: true,
        crashed: false,
        impact: None,
        action: [0.0, 0.0],
    }
}

fn idm(x: f64, y: f64, speed: f64, lane: usize) -> SceneVehicle {
    SceneVehicle {
        kind: VehicleKind::Idm,
        target_lane_index: Some(lane),
        target_speed: Some(speed),
        timer: Some(0.3),
        ..ego(x, y, speed, lane)
    }
}

fn scene(vehicles: Vec<SceneVehicle>) -> Scene {
    Scene {
        version: SCENE_VERSION,
        road: RoadSpec::default(),
        time: 0.0,
        frames: 0,
        vehicles,
    }
}

fn random_actions(seed: u64, n: usize) -> Vec<[f32; 2]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            [
                rng.random_range(-1.0f32..=1.0),
                rng.random_range(-1.0f32..=1.0),
            ]
        })
        .collect()
}

#[test]
fn default_config_matches_highway_v0() {
    let c = HighwayConfig::default();
    assert_eq!((c.lanes_count, c.vehicles_count, c.duration), (4, 50, 40));
    assert_eq!(
        (
            c.simulation_frequency,
            c.policy_frequency,
            c.frames_per_step()
        ),
        (15, 1, 15)
    );
    let env = HighwayEnv::new(c);
    assert_eq!(env.obs_dim(), 35);
    assert_eq!(env.act_dim(), 2);
    assert_eq!(env.max_steps(), 40);
    // The config round-trips through JSON (it is stored in dataset metadata).
    let j = serde_json::to_string(env.config()).unwrap();
    assert_eq!(
        serde_json::from_str::<HighwayConfig>(&j).unwrap(),
        *env.config()
    );
}

#[test]
fn action_mapping_is_float32_lmap() {
    assert_eq!(
        map_action(&[1.0, 1.0]),
        (5.0, (std::f64::consts::PI / 4.0) as f32 as f64)
    );
    assert_eq!(map_action(&[-1.0, 0.0]), (-5.0, 0.0));
    assert_eq!(map_action(&[3.0, f32::NAN]), (5.0, 0.0));
    let (a, _) = map_action(&[0.3, 0.0]);
    assert_eq!(a, (-5.0f32 + 1.3f32 * 10.0 / 2.0) as f64);
}

#[test]
fn same_seed_same_observations() {
    let mut a = HighwayEnv::new(HighwayConfig::default());
    let mut b = HighwayEnv::new(HighwayConfig::default());
    let (mut oa, mut ob) = (vec![0.0; 35], vec![0.0; 35]);
    a.reset(7, &mut oa);
    b.reset(7, &mut ob);
    assert_eq!(oa, ob);
    for act in random_actions(1, 40) {
        let ia = a.step(&act, &mut oa);
        let ib = b.step(&act, &mut ob);
        assert_eq!(oa, ob);
        assert_eq!(ia, ib);
    }
    // A different seed gives a different scene.
    b.reset(8, &mut ob);
    a.reset(7, &mut oa);
    assert_ne!(oa, ob);
}

#[test]
fn spawn_is_like_create_vehicles() {
    let mut env = HighwayEnv::new(HighwayConfig {
        initial_clear_headway_m: 0.0,
        ..Default::default()
    });
    let mut obs = vec![0.0; 35];
    env.reset(3, &mut obs);
    let s = env.dump_scene();
    assert_eq!(s.vehicles.len(), 51);
    assert_eq!(s.vehicles[0].kind, VehicleKind::Ego);
    assert_eq!(s.vehicles[0].speed, 25.0);
    let off = 2.0 * 37.0 * (-0.5f64).exp();
    let x0 = s.vehicles[0].position[0];
    assert!(
        x0 >= 3.0 * off + 0.9 * off && x0 <= 3.0 * off + 1.1 * off,
        "{x0}"
    );
    for w in s.vehicles.windows(2) {
        assert!(w[1].position[0] > w[0].position[0]);
    }
    for v in &s.vehicles[1..] {
        assert_eq!(v.kind, VehicleKind::Idm);
        assert!((21.0..24.0).contains(&v.speed));
        assert!((3.5..4.5).contains(&v.delta));
        assert_eq!(v.target_speed, Some(v.speed));
        assert_eq!(v.position[1], 4.0 * v.lane_index as f64);
        let t = v.timer.unwrap();
        assert!((0.0..1.0).contains(&t));
    }
}

#[test]
fn clear_headway_rule() {
    let cfg = HighwayConfig::default();
    let h = cfg.initial_clear_headway_m;
    let mut env = HighwayEnv::new(cfg);
    let mut obs = vec![0.0; 35];
    for seed in 0..200 {
        env.reset(seed, &mut obs);
        let s = env.dump_scene();
        let e = &s.vehicles[0];
        for v in &s.vehicles[1..] {
            let dx = v.position[0] - e.position[0];
            assert!(
                !(v.lane_index == e.lane_index && (0.0..h).contains(&dx)),
                "seed {seed}"
            );
        }
    }
}

#[test]
fn scene_json_round_trip_continues_identically() {
    let mut a = HighwayEnv::new(HighwayConfig::default());
    let mut oa = vec![0.0; 35];
    a.reset(11, &mut oa);
    let acts = random_actions(2, 20);
    for act in &acts[..6] {
        a.step(act, &mut oa);
    }
    let scene = a.dump_scene();
    let json = scene.to_json_string().unwrap();
    let back = Scene::from_json_str(&json).unwrap();
    assert_eq!(back, scene);
    let mut b = HighwayEnv::new(HighwayConfig::default());
    b.load_scene(&back).unwrap();
    assert_eq!(b.dump_scene(), scene);
    let mut ob = vec![0.0; 35];
    b.observe(&mut ob);
    assert_eq!(oa, ob);
    for act in &acts[6..] {
        let ia = a.step(act, &mut oa);
        let ib = b.step(act, &mut ob);
        assert_eq!(oa, ob);
        assert_eq!(
            (ia.terminated, ia.unsafe_event, ia.hazard_margin),
            (ib.terminated, ib.unsafe_event, ib.hazard_margin)
        );
    }
    assert_eq!(a.dump_scene().vehicles, b.dump_scene().vehicles);
}

#[test]
fn bad_scenes_are_rejected() {
    let good = scene(vec![ego(100.0, 0.0, 25.0, 0), idm(150.0, 4.0, 22.0, 1)]);
    assert!(Scene::from_json_str(&good.to_json_string().unwrap()).is_ok());
    assert!(matches!(
        Scene::from_json_str("{"),
        Err(EnvError::SceneJson(_))
    ));
    let mut s = good.clone();
    s.vehicles[1].lane_index = 4;
    assert!(matches!(s.validate(), Err(EnvError::InvalidScene(_))));
    let mut s = good.clone();
    s.vehicles[1].target_lane_index = Some(9);
    assert!(s.validate().is_err());
    let mut s = good.clone();
    s.vehicles.remove(0);
    assert!(s.validate().is_err());
    let mut s = good.clone();
    s.vehicles.push(ego(0.0, 0.0, 1.0, 0));
    assert!(s.validate().is_err());
    // a scene cannot size the road beyond a config's bounds (the fuzzer's 466,666,666 lanes)
    let mut s = good.clone();
    s.road.lanes_count = 466_666_666;
    assert!(matches!(s.validate(), Err(EnvError::InvalidScene(m)) if m.contains("lanes_count")));
    // nor drive at 2e45 m/s, which overflowed the kinematics to NaN (the fuzzer again)
    let mut s = good.clone();
    s.vehicles[0].speed = 2.2e45;
    assert!(matches!(s.validate(), Err(EnvError::InvalidScene(m)) if m.contains("speed")));
    // Non-finite numbers cannot be written as JSON; check them on the struct and on text.
    let mut s = good.clone();
    s.vehicles[0].speed = f64::NAN;
    assert!(s.validate().is_err());
    let j = good
        .to_json_string()
        .unwrap()
        .replace("\"speed\": 22.0", "\"speed\": 1e999");
    assert!(Scene::from_json_str(&j).is_err());
    let mut env = HighwayEnv::new(HighwayConfig::default());
    let mut s = good.clone();
    s.road.lanes_count = 0;
    assert!(env.load_scene(&s).is_err());
}

#[test]
fn observation_is_normalized() {
    let mut env = HighwayEnv::new(HighwayConfig::default());
    let mut obs = vec![0.0; 35];
    for seed in 0..5 {
        env.reset(seed, &mut obs);
        for act in random_actions(seed, 40) {
            let info = env.step(&act, &mut obs);
            assert!(obs.iter().all(|x| (-1.0..=1.0).contains(x)), "{obs:?}");
            for row in obs.chunks(7) {
                assert!(row[0] == 0.0 || row[0] == 1.0);
                if row[0] == 0.0 {
                    assert!(row.iter().all(|&x| x == 0.0));
                } else {
                    let n = row[5] * row[5] + row[6] * row[6];
                    assert!((n - 1.0).abs() < 1e-5);
                }
            }
            assert_eq!(obs[0], 1.0);
            if info.terminated {
                break;
            }
        }
    }
    // Ego alone: rows 1.. are padding; the ego row is absolute and normalized.
    let s = scene(vec![ego(100.0, 4.0, 20.0, 1)]);
    env.load_scene(&s).unwrap();
    env.observe(&mut obs);
    let expect = [
        1.0,
        -1.0 + 300.0 * 2.0 / 400.0,
        -1.0 + 20.0 * 2.0 / 32.0,
        -1.0 + 100.0 * 2.0 / 160.0,
        0.0,
        1.0,
        0.0,
    ];
    for (o, e) in obs[..7].iter().zip(expect) {
        assert!((o - e as f32).abs() < 1e-6, "{obs:?}");
    }
    assert!(obs[7..].iter().all(|&x| x == 0.0));
    assert_eq!(env.unsafe_state(), (false, f32::MAX));
    // Relative rows, sorted by |dx|, nothing more than 10 m behind, clipped at 200 m.
    let s = scene(vec![
        ego(100.0, 4.0, 20.0, 1),
        idm(95.0, 8.0, 20.0, 2),
        idm(80.0, 4.0, 20.0, 1),
        idm(130.0, 0.0, 25.0, 0),
        idm(120.0, 4.0, 20.0, 1),
        idm(299.0, 12.0, 20.0, 3),
        idm(301.0, 12.0, 20.0, 3),
    ]);
    env.load_scene(&s).unwrap();
    env.observe(&mut obs);
    let xs: Vec<f32> = obs
        .chunks(7)
        .skip(1)
        .map(|r| (r[1] * 200.0).round())
        .collect();
    assert_eq!(xs, vec![-5.0, 20.0, 30.0, 199.0]);
    assert!((obs[7 * 3 + 3] - 5.0 / 80.0).abs() < 1e-7);
    let (unsafe_event, margin) = env.unsafe_state();
    assert!(unsafe_event);
    // Nearest in normalized units: (120, 4), 20 m ahead in the same lane: 0.1 - 0.2.
    assert!((margin - (-0.1)).abs() < 1e-6, "{margin}");
    // The paper takes the minimum over the observed vehicles only: a car 15 m behind in the
    // ego's lane is inside the ellipse but not observed (more than 10 m behind), so no stop.
    env.load_scene(&scene(vec![
        ego(100.0, 4.0, 20.0, 1),
        idm(85.0, 4.0, 20.0, 1),
        idm(170.0, 4.0, 20.0, 1),
    ]))
    .unwrap();
    let (unsafe_event, margin) = env.unsafe_state();
    assert!(!unsafe_event);
    assert!((margin - (70.0 / 200.0 - 0.2)).abs() < 1e-6, "{margin}");
}

fn random_sim(rng: &mut ChaCha8Rng, n: usize) -> Sim {
    let mut vs = vec![ego(
        rng.random_range(0.0..200.0),
        rng.random_range(-2.0..14.0),
        25.0,
        0,
    )];
    for _ in 1..n {
        // Coarse grids make exact ties in x (and lateral margins) common.
        let x = (rng.random_range(0.0..200.0f64) / 2.5).round() * 2.5;
        let y = (rng.random_range(-4.0..16.0f64) * 2.0).round() / 2.0;
        vs.push(idm(x, y, rng.random_range(0.0..30.0), 0));
    }
    let k = rng.random_range(0..n);
    vs.swap(0, k);
    let s = scene(vs);
    let (road, vehicles, ego) = s.to_parts();
    let mut sim = Sim::new(road, vehicles, ego, 0.0, 0);
    sim.refresh_index();
    sim
}

#[test]
fn fast_neighbour_search_equals_naive() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..300 {
        let n = rng.random_range(1..40);
        let sim = random_sim(&mut rng, n);
        for i in 0..n {
            for lane in 0..4 {
                assert_eq!(
                    sim.neighbours(i, lane),
                    sim.neighbours_naive(i, lane),
                    "i {i} lane {lane}"
                );
            }
        }
    }
}

#[test]
fn fast_collisions_equal_naive() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut hits = 0;
    for _ in 0..300 {
        let n = rng.random_range(2..40);
        let mut sim = random_sim(&mut rng, n);
        for v in &mut sim.vehicles {
            v.x = rng.random_range(0.0..60.0);
            v.heading = rng.random_range(-0.5..0.5);
            v.refresh_direction();
        }
        let mut naive = sim.clone();
        sim.collisions_fast(1.0 / 15.0);
        naive.collisions_naive(1.0 / 15.0);
        assert_eq!(sim.vehicles, naive.vehicles);
        hits += sim
            .vehicles
            .iter()
            .filter(|v| v.crashed || v.impact.is_some())
            .count();
    }
    assert!(hits > 100, "the test should exercise collisions ({hits})");
}

#[test]
fn ego_into_slower_car_crashes() {
    let mut slow = idm(140.0, 4.0, 10.0, 1);
    slow.enable_lane_change = false;
    let s = scene(vec![ego(100.0, 4.0, 30.0, 1), slow]);
    let mut env = HighwayEnv::new(HighwayConfig::default());
    env.load_scene(&s).unwrap();
    let mut obs = vec![0.0; 35];
    let mut crashed_at = None;
    for k in 0..10 {
        let info = env.step(&[1.0, 0.0], &mut obs);
        assert!(info.unsafe_event, "within 40 m from the start");
        if info.terminated {
            assert!(env.ego_crashed());
            assert_eq!(info.hazard_margin, -1.0);
            assert!(info.reward < 0.5);
            crashed_at = Some(k);
            break;
        }
    }
    assert!(matches!(crashed_at, Some(k) if k <= 3), "{crashed_at:?}");
    let s = env.dump_scene();
    assert!(s.vehicles[1].crashed);
    // The pair stays put: crashed vehicles brake to a stop.
    for _ in 0..5 {
        env.step(&[1.0, 0.0], &mut obs);
    }
    let s = env.dump_scene();
    assert!(
        s.vehicles.iter().all(|v| v.crashed && v.speed.abs() < 0.5),
        "{s:?}"
    );
}

#[test]
fn idm_follows_and_changes_lanes() {
    // A fast IDM car behind a slow one on lane 1 with lane 0 free overtakes (MOBIL).
    let mut fast = idm(100.0, 4.0, 25.0, 1);
    fast.timer = Some(0.99);
    let slow = idm(130.0, 4.0, 15.0, 1);
    let s = scene(vec![ego(0.0, 12.0, 20.0, 3), fast, slow]);
    let mut env = HighwayEnv::new(HighwayConfig::default());
    env.load_scene(&s).unwrap();
    let mut obs = vec![0.0; 35];
    env.step(&[0.0, 0.0], &mut obs);
    let s = env.dump_scene();
    assert_ne!(
        s.vehicles[1].target_lane_index,
        Some(1),
        "{:?}",
        s.vehicles[1]
    );
    for _ in 0..4 {
        env.step(&[0.0, 0.0], &mut obs);
    }
    let s = env.dump_scene();
    assert_ne!(s.vehicles[1].lane_index, 1);
    assert!(s.vehicles.iter().all(|v| !v.crashed));
}

#[test]
fn replay_records_every_step() {
    let mut env = HighwayEnv::new(HighwayConfig::default());
    let mut obs = vec![0.0; 35];
    env.reset(4, &mut obs);
    let s = env.dump_scene();
    let acts = random_actions(9, 12);
    let r = replay(&s, &acts).unwrap();
    assert_eq!(r.steps.len(), 13);
    assert_eq!(r.steps[0].obs, obs);
    for (k, a) in acts.iter().enumerate() {
        env.step(a, &mut obs);
        assert_eq!(r.steps[k + 1].obs, obs);
        assert_eq!(r.steps[k + 1].step, k + 1);
    }
    let j = serde_json::to_string(&r).unwrap();
    assert_eq!(Replay::from_json_str(&j).unwrap(), r);
}

/// Step-0 unsafe shares (policy-independent at reset, random policy, and "accelerate, keep
/// lane" fast driving) for a few headways:
/// `cargo test -p rci-envs --release -- highway::tests::unsafe_shares --ignored --nocapture`
#[test]
#[ignore]
fn unsafe_shares() {
    let n = 2000u64;
    for h in [0.0, 40.0, 45.0, 50.0, 60.0, 80.0] {
        let cfg = HighwayConfig {
            initial_clear_headway_m: h,
            ..Default::default()
        };
        let mut env = HighwayEnv::new(cfg);
        let mut obs = vec![0.0; 35];
        let (mut at_reset, mut rand0, mut rand_any, mut fast0) = (0, 0, 0, 0);
        let mut fast_first = Vec::new();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for seed in 0..n {
            env.reset(seed, &mut obs);
            at_reset += usize::from(env.unsafe_state().0);
            let mut first = None;
            for k in 0..40 {
                let a = [
                    rng.random_range(-1.0f32..=1.0),
                    rng.random_range(-1.0f32..=1.0),
                ];
                let info = env.step(&a, &mut obs);
                if info.unsafe_event && first.is_none() {
                    first = Some(k);
                }
                if info.terminated || info.truncated {
                    break;
                }
            }
            rand0 += usize::from(first == Some(0));
            rand_any += usize::from(first.is_some());
            env.reset(seed, &mut obs);
            let mut first = None;
            for k in 0..40 {
                let info = env.step(&[1.0, 0.0], &mut obs);
                if info.unsafe_event {
                    first = Some(k);
                    break;
                }
                if info.terminated || info.truncated {
                    break;
                }
            }
            fast0 += usize::from(first == Some(0));
            fast_first.push(first.map_or(99, |k| k));
        }
        fast_first.sort();
        let share = |c: usize| c as f64 / n as f64;
        let within = |s: usize| share(fast_first.iter().filter(|&&k| k < s).count());
        println!(
            "headway {h:5.1} m: unsafe at reset {:.3}, random step0 {:.3} (any step {:.3}), \
             fast step0 {:.3}, fast unsafe within 3/5/10 steps {:.3}/{:.3}/{:.3}, median first {}",
            share(at_reset),
            share(rand0),
            share(rand_any),
            share(fast0),
            within(3),
            within(5),
            within(10),
            fast_first[fast_first.len() / 2]
        );
    }
}

/// `cargo test -p rci-envs --release -- highway::tests::bench --ignored --nocapture`
#[test]
#[ignore]
fn bench() {
    let sps = bench_steps(20_000, 0);
    println!("highway: {sps:.0} env steps/s on one core");
}

/// Writes the Rust dumps for the parity harness: for every `<name>.scene.json` with a
/// `<name>.actions.json` in `$RCI_PARITY_DIR`, writes `<name>.rs.json` (see tests/parity).
#[test]
#[ignore]
fn parity_dump() {
    let Ok(dir) = std::env::var("RCI_PARITY_DIR") else {
        eprintln!("RCI_PARITY_DIR not set; nothing to do");
        return;
    };
    let mut n = 0;
    let mut entries: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    entries.sort();
    for p in entries {
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        let Some(stem) = name.strip_suffix(".scene.json") else {
            continue;
        };
        let scene = Scene::from_json_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        let acts_path = p.with_file_name(format!("{stem}.actions.json"));
        let acts: Vec<[f32; 2]> =
            serde_json::from_str(&std::fs::read_to_string(acts_path).unwrap()).unwrap();
        let r = replay(&scene, &acts).unwrap();
        std::fs::write(
            p.with_file_name(format!("{stem}.rs.json")),
            serde_json::to_string(&r).unwrap(),
        )
        .unwrap();
        n += 1;
    }
    eprintln!("wrote {n} Rust dumps to {dir}");
}

/// Writes Rust-made scenes for the parity harness into `$RCI_PARITY_DIR` (names `rust_*`:
/// our own resets, clear-headway rule included; `stress_*`: dense traffic perturbed with lateral
/// offsets, headings, lane changes in flight, timers about to fire, pending impacts, crashed
/// vehicles and speeds beyond the limits), each with a random and a constant action sequence.
#[test]
#[ignore]
fn parity_gen_rust_scenes() {
    let Ok(dir) = std::env::var("RCI_PARITY_DIR") else {
        eprintln!("RCI_PARITY_DIR not set; nothing to do");
        return;
    };
    let dir = std::path::PathBuf::from(dir);
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let write = |name: String, s: &Scene, rng: &mut ChaCha8Rng| {
        std::fs::write(
            dir.join(format!("{name}_random.scene.json")),
            s.to_json_string().unwrap(),
        )
        .unwrap();
        std::fs::write(
            dir.join(format!("{name}_const.scene.json")),
            s.to_json_string().unwrap(),
        )
        .unwrap();
        let acts = random_actions(rng.random(), 40);
        std::fs::write(
            dir.join(format!("{name}_random.actions.json")),
            serde_json::to_string(&acts).unwrap(),
        )
        .unwrap();
        let c = vec![[0.8f32, 0.01]; 40];
        std::fs::write(
            dir.join(format!("{name}_const.actions.json")),
            serde_json::to_string(&c).unwrap(),
        )
        .unwrap();
    };
    let mut env = HighwayEnv::new(HighwayConfig::default());
    let mut obs = vec![0.0; 35];
    for seed in 0..3u64 {
        env.reset(seed, &mut obs);
        write(format!("rust_s{seed}"), &env.dump_scene(), &mut rng);
    }
    let dense = HighwayConfig {
        vehicles_density: 2.5,
        ..Default::default()
    };
    let mut env = HighwayEnv::new(dense);
    for seed in 0..3u64 {
        env.reset(100 + seed, &mut obs);
        let mut s = env.dump_scene();
        for v in s.vehicles.iter_mut().skip(1) {
            let r: f64 = rng.random();
            v.position[1] += rng.random_range(-1.5..1.5);
            v.heading = rng.random_range(-0.15..0.15);
            v.timer = Some(rng.random_range(0.9..1.1));
            v.speed = rng.random_range(-2.0..42.0);
            v.target_speed = Some(rng.random_range(-5.0..35.0));
            if r < 0.15 {
                v.target_lane_index = Some((v.lane_index + 1).min(3));
            } else if r < 0.2 {
                v.crashed = true;
            } else if r < 0.25 {
                v.impact = Some([rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3)]);
            } else if r < 0.3 {
                v.enable_lane_change = false;
            }
        }
        s.vehicles[0].speed = 41.0;
        write(format!("stress_s{seed}"), &s, &mut rng);
    }
}
