//! Valid inputs for each target, the fuzzer's starting corpus: mutations of well-formed
//! data reach far deeper than random bytes.

use prost::Message;
use rci_core::{StopLabeler, TrajectoryBatch};
use rci_envs::highway::{HighwayConfig, HighwayEnv};
use rci_envs::{Env, EnvConfig, EnvKind};
use rci_wire::BatchIds;
use rci_wire::testing::synthetic_batch;

fn batches() -> Vec<TrajectoryBatch> {
    vec![
        synthetic_batch(3, 2, 4, 5, 1),
        synthetic_batch(1, 1, 1, 1, 9),
    ]
}

/// The seeds of target `name`.
pub fn seeds(name: &str) -> Vec<Vec<u8>> {
    match name {
        "chunks" => batches()
            .iter()
            .map(|b| {
                let mut out = Vec::new();
                for c in rci_proto::chunk::batch_to_chunks(b) {
                    c.encode_length_delimited(&mut out).expect("a Vec grows");
                }
                out
            })
            .collect(),
        "wire" => batches()
            .iter()
            .flat_map(|b| {
                let ids = BatchIds {
                    job_id: 3,
                    shard: 1,
                    sequence: 2,
                };
                let (h, p) = rci_wire::encode_to_vec(b, ids).expect("valid batches encode");
                [0u8, 1].map(|mode| {
                    let mut v = vec![mode];
                    v.extend_from_slice(h.as_bytes());
                    v.extend_from_slice(&p);
                    v
                })
            })
            .collect(),
        "parquet" => batches()
            .iter()
            .map(|b| {
                let dir = tempfile::tempdir().expect("a temp dir");
                let path = dir.path().join("seed.parquet");
                let meta = rci_data::DatasetMeta::new(
                    "reach",
                    serde_json::json!({}),
                    StopLabeler::default(),
                    1,
                    b,
                );
                rci_data::write_dataset(&path, b, &meta).expect("a valid batch writes");
                std::fs::read(&path).expect("reading the seed back")
            })
            .collect(),
        "env_config" => {
            let mut v: Vec<Vec<u8>> = [EnvKind::Highway, EnvKind::Reach]
                .iter()
                .map(|&k| {
                    serde_json::to_vec(&EnvConfig::default_for(k)).expect("configs serialize")
                })
                .collect();
            v.push(br#"{"max_steps": 12, "hazard_radius": 0.2}"#.to_vec());
            v.push(br#"{"vehicles_count": 3, "duration": 4}"#.to_vec());
            v
        }
        "scene" => {
            let mut env = HighwayEnv::new(HighwayConfig {
                vehicles_count: 4,
                ..HighwayConfig::default()
            });
            let mut obs = vec![0.0; env.obs_dim()];
            env.reset(3, &mut obs);
            vec![
                env.dump_scene()
                    .to_json_string()
                    .expect("a scene serializes")
                    .into_bytes(),
            ]
        }
        other => panic!("no target `{other}`"),
    }
}
