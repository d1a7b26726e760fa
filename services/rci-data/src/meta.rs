//! [`DatasetMeta`]: what a dataset is, stored as JSON under the Parquet key `rci.dataset`.

use std::collections::BTreeMap;

use rci_core::{StopLabeler, TrajectoryBatch};
use serde::{Deserialize, Serialize};

/// The newest on-disk format version this build writes and reads. Version 3 stores vectors
/// wider than [`crate::schema::WIDE_VECTOR_DIM`] as one list column; a file without one is
/// written as version 2, which it is byte for byte, so older readers keep reading it.
pub const FORMAT_VERSION: u32 = 3;

/// The version a file of these dimensions is written as (see [`FORMAT_VERSION`]).
pub fn format_version_for(obs_dim: usize, act_dim: usize) -> u32 {
    if crate::schema::is_wide(obs_dim) || crate::schema::is_wide(act_dim) {
        3
    } else {
        2
    }
}
/// The oldest version readers accept (version 1 has no `gt_margin`: it reads as unknown).
pub const OLDEST_READABLE_VERSION: u32 = 1;

/// Parquet key-value metadata key holding the JSON of [`DatasetMeta`].
pub const META_KEY: &str = "rci.dataset";

/// Parquet key-value metadata key holding the JSON of [`rci_core::DatasetStats`], computed on
/// write.
pub const STATS_KEY: &str = "rci.stats";

/// One behaviour policy's share of the mixture the dataset was generated with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyWeight {
    pub policy: String,
    pub weight: f64,
}

/// Facts about a dataset that travel with it, in the file's footer.
///
/// `episodes`, `obs_dim` and `act_dim` must agree with the batch written (checked on write
/// and on read); [`DatasetMeta::new`] fills them from the batch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    /// The file's format version ([`format_version_for`] its dimensions); readers refuse
    /// versions newer than theirs.
    pub format_version: u32,
    /// Environment name (`highway`, ...).
    pub env: String,
    /// The environment's configuration, as the caller serialised it.
    pub env_config: serde_json::Value,
    /// Behaviour-policy mixture (policy name and weight).
    pub policy_mix: Vec<PolicyWeight>,
    /// The stop labeler (and its noise) that produced the labels.
    pub labeler: StopLabeler,
    /// Run seed the dataset derives from.
    pub seed: u64,
    /// Number of episodes in the file.
    pub episodes: u64,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Writer crate and version, e.g. `rci-data 0.1.0`.
    pub created_by: String,
    /// Component -> version (`rci`, `arrow`, `parquet`, ...).
    pub versions: BTreeMap<String, String>,
    /// Free-form extra facts.
    #[serde(default)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

impl DatasetMeta {
    /// Metadata for `batch`: dimensions and episode count from the batch, `policy_mix` set
    /// to the share of episodes of each policy (replace it with the configured mixture if
    /// that is what you mean to record), `created_by` and `versions` from this build.
    pub fn new(
        env: impl Into<String>,
        env_config: serde_json::Value,
        labeler: StopLabeler,
        seed: u64,
        batch: &TrajectoryBatch,
    ) -> Self {
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        for e in &batch.episodes {
            *counts.entry(e.policy.as_str()).or_default() += 1;
        }
        let n = batch.num_episodes().max(1) as f64;
        Self {
            format_version: format_version_for(batch.obs_dim, batch.act_dim),
            env: env.into(),
            env_config,
            policy_mix: counts
                .into_iter()
                .map(|(p, c)| PolicyWeight {
                    policy: p.to_string(),
                    weight: c as f64 / n,
                })
                .collect(),
            labeler,
            seed,
            episodes: batch.num_episodes() as u64,
            obs_dim: batch.obs_dim,
            act_dim: batch.act_dim,
            created_by: created_by(),
            versions: versions(),
            extra: serde_json::Map::new(),
        }
    }
}

/// `rci-data <version>`.
pub fn created_by() -> String {
    concat!(env!("CARGO_PKG_NAME"), " ", env!("CARGO_PKG_VERSION")).to_string()
}

/// Versions of the components of this build: `rci` (the workspace version, shared by every
/// rci crate), `rci-data`, `parquet` and `arrow` (arrow-rs releases both in lockstep).
pub fn versions() -> BTreeMap<String, String> {
    let parquet = parquet::file::properties::DEFAULT_CREATED_BY
        .rsplit(' ')
        .next()
        .unwrap_or("unknown")
        .to_string();
    BTreeMap::from([
        ("rci".to_string(), env!("CARGO_PKG_VERSION").to_string()),
        (
            "rci-data".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
        ("arrow".to_string(), parquet.clone()),
        ("parquet".to_string(), parquet),
    ])
}
