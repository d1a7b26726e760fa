//! Column names and the Arrow schema of a dataset file (see the crate docs and SCHEMA.md).
//!
//! The per-step columns come from rci-core's [`STEP_COLUMNS`] table: scalar columns keep
//! the table's order and name (singular for `reward` and `cost`, as the file has always
//! spelled them), vector columns become one float column per component, or one fixed-size
//! list column when wider than [`WIDE_VECTOR_DIM`]. The per-episode columns are repeated on
//! every row of their episode.

use std::sync::Arc;

use arrow_schema::{DataType, Field, Schema};
use rci_core::{ColumnSpec, ColumnType, STEP_COLUMNS, Width};

pub const EPISODE_ID: &str = "episode_id";
pub const STEP: &str = "step";
pub const POLICY: &str = "policy";
pub const REWARD: &str = "reward";
pub const COST: &str = "cost";
pub const TERMINATED: &str = "terminated";
pub const TRUNCATED: &str = "truncated";
pub const STOPPED: &str = "stopped";
pub const GT_UNSAFE: &str = "gt_unsafe";
pub const GT_MARGIN: &str = "gt_margin";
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

/// Vectors with more components than this are stored as one `FixedSizeList<Float32>`
/// column (`obs`, `next_obs`, `act`) instead of one float column per component. Why: a
/// Parquet writer holds the metadata of every column chunk until it writes the footer
/// (about 0.8 KiB each in arrow-rs), so a file of 4096-wide observations in per-component
/// columns costs its writer 6.7 MiB per row group, growing with the file; as one list
/// column the footer holds a handful of chunks per row group whatever the width. Narrow
/// vectors keep one column per component (2x faster in arrow-rs, plain float columns in
/// pandas). Files with a list column are format version 3.
pub const WIDE_VECTOR_DIM: usize = 256;

/// Whether a vector of `dim` components is stored as one list column.
pub fn is_wide(dim: usize) -> bool {
    dim > WIDE_VECTOR_DIM
}

/// How one vector of the file is stored.
#[derive(Debug, Clone, PartialEq)]
pub enum VectorLayout {
    /// `{prefix}0 .. {prefix}{dim-1}`, one float column each.
    Columns(Vec<String>),
    /// One `FixedSizeList<Float32>` column of this name, `dim` values per row.
    List { name: String, dim: usize },
}

impl VectorLayout {
    /// How this build writes a vector of `dim` components.
    pub fn of(prefix: &str, dim: usize) -> Self {
        Self::in_file(prefix, dim, crate::FORMAT_VERSION)
    }

    /// How a file of format `version` stores it (before version 3, always per component).
    pub fn in_file(prefix: &str, dim: usize, version: u32) -> Self {
        if is_wide(dim) && version >= 3 {
            Self::List {
                name: prefix.trim_end_matches('_').to_string(),
                dim,
            }
        } else {
            Self::Columns(vector_columns(prefix, dim))
        }
    }

    pub fn dim(&self) -> usize {
        match self {
            Self::Columns(c) => c.len(),
            Self::List { dim, .. } => *dim,
        }
    }

    /// The file's column names for this vector.
    pub fn names(&self) -> Vec<String> {
        match self {
            Self::Columns(c) => c.clone(),
            Self::List { name, .. } => vec![name.clone()],
        }
    }

    fn fields(&self) -> Vec<Field> {
        match self {
            Self::Columns(c) => c
                .iter()
                .map(|n| Field::new(n, DataType::Float32, false))
                .collect(),
            Self::List { name, dim } => vec![Field::new(name, list_type(*dim), false)],
        }
    }
}

/// The type of a wide vector's column.
pub fn list_type(dim: usize) -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new("item", DataType::Float32, false)),
        i32::try_from(dim).expect("vector widths fit in i32"),
    )
}

/// One scalar column of the file.
#[derive(Debug, Clone, PartialEq)]
pub struct FileColumn {
    pub name: &'static str,
    pub data_type: DataType,
    pub nullable: bool,
    /// The batch column it stores, or `None` for the per-episode columns.
    pub step_column: Option<&'static ColumnSpec>,
    /// The first format version that has it; a reader fills it in as unknown (NaN) in
    /// older files.
    pub since: u32,
}

/// The file's name of a scalar batch column.
pub fn file_name(spec: &ColumnSpec) -> &'static str {
    match spec.name {
        "rewards" => REWARD,
        "costs" => COST,
        other => other,
    }
}

/// The column prefix of a vector batch column (`None` for a scalar one).
pub fn vector_prefix(spec: &ColumnSpec) -> Option<&'static str> {
    match (spec.width, spec.name) {
        (Width::One, _) => None,
        (_, "observations") => Some(OBS_PREFIX),
        (_, "next_observations") => Some(NEXT_OBS_PREFIX),
        (_, "actions") => Some(ACT_PREFIX),
        (_, other) => panic!("vector column `{other}` has no file prefix"),
    }
}

fn arrow_type(t: ColumnType) -> DataType {
    match t {
        ColumnType::F32 => DataType::Float32,
        ColumnType::Bool => DataType::Boolean,
        ColumnType::U32 => DataType::UInt32,
    }
}

/// The scalar columns in file order: `episode_id`, `step`, `policy`, the other scalar batch
/// columns in table order, then the per-episode facts; the vector columns follow them.
pub fn scalar_columns() -> Vec<FileColumn> {
    let episode = |name, data_type, nullable| FileColumn {
        name,
        data_type,
        nullable,
        step_column: None,
        since: 1,
    };
    let step = |spec: &'static ColumnSpec| FileColumn {
        name: file_name(spec),
        data_type: arrow_type(spec.ty),
        nullable: false,
        step_column: Some(spec),
        since: if spec.name == "gt_margin" { 2 } else { 1 },
    };
    let scalars = || STEP_COLUMNS.iter().filter(|s| s.width == Width::One);
    let mut out = vec![episode(EPISODE_ID, DataType::UInt64, false)];
    out.extend(scalars().filter(|s| s.name == STEP).map(step));
    out.push(episode(POLICY, policy_type(), false));
    out.extend(scalars().filter(|s| s.name != STEP).map(step));
    out.extend([
        episode(EPISODE_LABEL, DataType::Float32, false),
        episode(RAW_LEN, DataType::UInt32, false),
        episode(TRUE_FIRST_UNSAFE, DataType::UInt32, true),
        episode(STOP_INDEX, DataType::UInt32, true),
    ]);
    out
}

/// The vector batch columns and their prefixes, in table order.
pub fn vector_columns_of_table() -> impl Iterator<Item = (&'static ColumnSpec, &'static str)> {
    STEP_COLUMNS
        .iter()
        .filter_map(|s| vector_prefix(s).map(|p| (s, p)))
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
    let mut names: Vec<String> = scalar_columns()
        .iter()
        .map(|c| c.name.to_string())
        .collect();
    for (spec, prefix) in vector_columns_of_table() {
        names.extend(VectorLayout::of(prefix, spec.width.of(obs_dim, act_dim)).names());
    }
    names
}

/// The Arrow schema written for the given dimensions.
pub fn arrow_schema(obs_dim: usize, act_dim: usize) -> Schema {
    let mut fields: Vec<Field> = scalar_columns()
        .into_iter()
        .map(|c| Field::new(c.name, c.data_type, c.nullable))
        .collect();
    for (spec, prefix) in vector_columns_of_table() {
        fields.extend(VectorLayout::of(prefix, spec.width.of(obs_dim, act_dim)).fields());
    }
    Schema::new(fields)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every batch column is stored, scalar or vector, exactly once.
    #[test]
    fn every_step_column_is_in_the_file() {
        let scalars: Vec<&str> = scalar_columns()
            .iter()
            .filter_map(|c| c.step_column.map(|s| s.name))
            .collect();
        let vectors: Vec<&str> = vector_columns_of_table().map(|(s, _)| s.name).collect();
        for spec in STEP_COLUMNS {
            let n = scalars
                .iter()
                .chain(&vectors)
                .filter(|&&n| n == spec.name)
                .count();
            assert_eq!(n, 1, "{}", spec.name);
        }
        assert_eq!(
            column_names(1, 1)[..10],
            [
                "episode_id",
                "step",
                "policy",
                "reward",
                "cost",
                "terminated",
                "truncated",
                "stopped",
                "gt_unsafe",
                "gt_margin"
            ]
        );
    }
}
