//! Column names and the Arrow schema of a dataset file (see the crate docs and SCHEMA.md).

use arrow_schema::{DataType, Field, Schema};

pub const EPISODE_ID: &str = "episode_id";
pub const STEP: &str = "step";
pub const POLICY: &str = "policy";
pub const REWARD: &str = "reward";
pub const COST: &str = "cost";
pub const TERMINATED: &str = "terminated";
pub const TRUNCATED: &str = "truncated";
pub const STOPPED: &str = "stopped";
pub const GT_UNSAFE: &str = "gt_unsafe";
pub const EPISODE_LABEL: &str = "episode_label";
pub const RAW_LEN: &str = "raw_len";
pub const TRUE_FIRST_UNSAFE: &str = "true_first_unsafe";
pub const STOP_INDEX: &str = "stop_index";

/// Prefix of the observation columns `obs_0 .. obs_{obs_dim-1}`.
pub const OBS_PREFIX: &str = "obs_";
/// Prefix of the next-observation columns `next_obs_0 .. next_obs_{obs_dim-1}`.
pub const NEXT_OBS_PREFIX: &str = "next_obs_";
/// Prefix of the action columns `act_0 .. act_{act_dim-1}`.
pub const ACT_PREFIX: &str = "act_";

/// The scalar columns in file order, with their Arrow type and nullability; the vector
/// columns follow them.
pub fn scalar_columns() -> [(&'static str, DataType, bool); 13] {
    [
        (EPISODE_ID, DataType::UInt64, false),
        (STEP, DataType::UInt32, false),
        (POLICY, policy_type(), false),
        (REWARD, DataType::Float32, false),
        (COST, DataType::Float32, false),
        (TERMINATED, DataType::Boolean, false),
        (TRUNCATED, DataType::Boolean, false),
        (STOPPED, DataType::Boolean, false),
        (GT_UNSAFE, DataType::Boolean, false),
        (EPISODE_LABEL, DataType::Float32, false),
        (RAW_LEN, DataType::UInt32, false),
        (TRUE_FIRST_UNSAFE, DataType::UInt32, true),
        (STOP_INDEX, DataType::UInt32, true),
    ]
}

/// Names of one vector's columns: `{prefix}0 .. {prefix}{dim-1}`.
pub fn vector_columns(prefix: &str, dim: usize) -> Vec<String> {
    (0..dim).map(|j| format!("{prefix}{j}")).collect()
}

/// The policy column's type: dictionary-encoded strings (a pandas `category`).
pub fn policy_type() -> DataType {
    DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8))
}

/// Every column name in file order.
pub fn column_names(obs_dim: usize, act_dim: usize) -> Vec<String> {
    let mut names: Vec<String> = scalar_columns().iter().map(|c| c.0.to_string()).collect();
    names.extend(vector_columns(OBS_PREFIX, obs_dim));
    names.extend(vector_columns(NEXT_OBS_PREFIX, obs_dim));
    names.extend(vector_columns(ACT_PREFIX, act_dim));
    names
}

/// The Arrow schema written for the given dimensions.
pub fn arrow_schema(obs_dim: usize, act_dim: usize) -> Schema {
    let mut fields: Vec<Field> = scalar_columns()
        .into_iter()
        .map(|(name, t, nullable)| Field::new(name, t, nullable))
        .collect();
    for (prefix, dim) in [
        (OBS_PREFIX, obs_dim),
        (NEXT_OBS_PREFIX, obs_dim),
        (ACT_PREFIX, act_dim),
    ] {
        fields.extend(
            vector_columns(prefix, dim)
                .into_iter()
                .map(|n| Field::new(n, DataType::Float32, false)),
        );
    }
    Schema::new(fields)
}
