//! Fuzz targets: one function per parser of untrusted input, each taking arbitrary bytes.
//! A target returns normally on every input; a panic, an abort or a broken invariant
//! (an accepted input that is not valid) is the bug. Targets check more than "no panic":
//! whatever a parser accepts must validate and survive a round trip.
//!
//! cargo-fuzz drives them on nightly (`fuzz/`, `scripts/fuzz.sh`); the stable test suite
//! replays the seeds and deterministic mutations of them (`tests/replay.rs`), so every
//! target runs in every CI run, and any input the fuzzer once found is kept in
//! `fuzz/regressions/<target>/` and replayed too.

use rci_core::TrajectoryBatch;
use rci_envs::{EnvConfig, EnvKind};
use rci_proto::chunk::{Assembler, batch_to_chunks, chunks_to_batch};
use rci_proto::v1;
use rci_wire::{BatchHeader, HEADER_LEN};

pub mod seeds;

/// A fuzz target: any bytes in, a panic on a bug.
pub type Target = fn(&[u8]);

/// The targets by name (the names of `fuzz/fuzz_targets/*.rs` and the corpus folders).
pub const TARGETS: &[(&str, Target)] = &[
    ("chunks", chunks),
    ("wire", wire),
    ("parquet", parquet),
    ("env_config", env_config),
    ("scene", scene),
];

/// A valid batch must equal itself after `batch_to_chunks` and back.
fn round_trips(batch: &TrajectoryBatch) {
    batch.validate().expect("an accepted batch is valid");
    let again = chunks_to_batch(batch_to_chunks(batch)).expect("a valid batch re-chunks");
    assert!(again == *batch, "chunk round trip changed the batch");
}

/// Proto chunk reassembly (what PutShard, Redistribute and LabelTrajectories receive): the
/// input is a sequence of length-delimited `TrajectoryChunk` messages.
pub fn chunks(data: &[u8]) {
    use prost::Message;
    let mut rest = data;
    let mut asm = Assembler::new();
    while !rest.is_empty() {
        let Ok(c) = v1::TrajectoryChunk::decode_length_delimited(&mut rest) else {
            return;
        };
        if asm.push(c).is_err() {
            return;
        }
    }
    if let Ok(Some(batch)) = asm.finish() {
        round_trips(&batch);
    }
}

/// The rci-wire decoder (what arrives through shared memory). Input byte 0 picks the
/// mode: even = as sent, odd = with both checksums recomputed first, so that mutations
/// reach the layout and record checks behind them instead of all failing the checksum.
pub fn wire(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    if rest.len() < HEADER_LEN {
        return;
    }
    let (head, payload) = rest.split_at(HEADER_LEN);
    let header = if mode % 2 == 1 {
        let mut h: BatchHeader = bytemuck_read(head);
        h.payload_checksum = rci_wire::payload_checksum(payload);
        h.sealed()
    } else {
        bytemuck_read(head)
    };
    if header.check().is_err() {
        return;
    }
    let Ok(batch) = rci_wire::decode(&header, payload) else {
        return;
    };
    round_trips(&batch);
    let (h2, p2) = rci_wire::encode_to_vec(&batch, header.ids()).expect("a valid batch encodes");
    let back = rci_wire::decode(&h2, &p2).expect("an encoded batch decodes");
    assert!(back == batch, "wire round trip changed the batch");
}

/// Any bytes are a header (it is `Pod`); `check` says whether a good one.
fn bytemuck_read(bytes: &[u8]) -> BatchHeader {
    bytemuck::pod_read_unaligned(bytes)
}

/// The Parquet dataset reader, on the input as a file.
pub fn parquet(data: &[u8]) {
    let dir = tempfile::tempdir().expect("a temp dir");
    let path = dir.path().join("input.parquet");
    std::fs::write(&path, data).expect("writing the input");
    let _ = rci_data::read_meta(&path);
    if let Ok((batch, meta)) = rci_data::read_dataset(&path) {
        batch.validate().expect("a dataset read is valid");
        assert_eq!(
            meta.episodes,
            batch.num_episodes() as u64,
            "meta and batch disagree"
        );
    }
}

/// Env config JSON (a job's `env_config_json`): a config accepted for either env must build
/// an env whose first steps give finite observations and rewards.
pub fn env_config(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    for kind in [EnvKind::Highway, EnvKind::Reach] {
        if let Ok(cfg) = EnvConfig::from_patch(kind, text) {
            step_a_little(&cfg);
        }
    }
}

fn step_a_little(cfg: &EnvConfig) {
    let mut env = cfg.build();
    let mut obs = vec![0.0f32; env.obs_dim()];
    env.reset(7, &mut obs);
    assert!(obs.iter().all(|x| x.is_finite()), "reset gave {obs:?}");
    let action: Vec<f32> = (0..env.act_dim()).map(|i| 0.5 - i as f32 * 0.3).collect();
    for _ in 0..env.max_steps().min(30) {
        let info = env.step(&action, &mut obs);
        assert!(obs.iter().all(|x| x.is_finite()), "a step gave {obs:?}");
        assert!(
            info.reward.is_finite(),
            "a step gave reward {}",
            info.reward
        );
        if info.terminated || info.truncated {
            break;
        }
    }
}

/// A highway scene file (the parity scenes): one that loads must replay with finite
/// observations.
pub fn scene(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(scene) = rci_envs::highway::Scene::from_json_str(text) else {
        return;
    };
    if scene.validate().is_err() {
        return;
    }
    if let Ok(replay) = rci_envs::highway::replay(&scene, &[[0.3, -0.2]; 5]) {
        for s in &replay.steps {
            assert!(
                s.obs.iter().all(|x| x.is_finite()),
                "replay gave {:?}",
                s.obs
            );
        }
    }
}
